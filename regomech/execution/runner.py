"""Running one case or one shared bed in its directory, and keeping its record.

:func:`run_case` and :func:`run_bed` are what ``python -m regomech.cli.main case|bed DIR`` runs,
in the local pool and as Slurm array tasks. Each takes its directory's lock, records
``running``, then ``done`` or ``failed`` (reason and LIGGGHTS excerpt; a failure is recorded,
not raised) or, when interrupted, ``pending`` again. :func:`prepare` writes the study
directory a sweep runs in.
"""
from __future__ import annotations

import json
import os
import socket
import time
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from regomech.study.models import Study
from regomech.study.load import study_from_dict
from regomech.engine.liggghts import Engine, failure_excerpt
from regomech.errors import ConfigError, EngineError, ExecutorError, RegomechError
from regomech.execution.layout import (
    BED_STATE_JSON,
    CASE_JSON,
    STEP_OUTPUTS,
    SUMMARIES_JSON,
    SWEEP_JSON,
    bed_root,
    case_dir,
    now_iso,
    read_record,
)
from regomech.execution.locks import LOCK_NAME, FileLock, _try_lock, stop_stale_engines
from regomech.execution.status import bed_done, case_complete, fill_done
from regomech.experiments.fill import fill_key, run_fill
from regomech.study.sweep import Case, SweepPlan
from regomech.util import write_json_atomic


def _short_reason(err: BaseException) -> str:
    text = str(err).split("\n--- LIGGGHTS output ---", 1)[0].strip()
    return text or type(err).__name__


def _engine_excerpt(err: EngineError) -> str:
    if err.excerpt:
        return err.excerpt
    if err.run_dir:
        run_dir = Path(err.run_dir)
        return failure_excerpt(run_dir / "log.liggghts", run_dir / "screen.txt")
    return ""


# ---------------------------------------------------------------- one case / one bed
def _read_study(path: Path) -> Study:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise ConfigError(f"{path}: cannot read the resolved study ({err})") from None
    return study_from_dict(data, source=str(path))


def _base_record(kind: str, ident: str) -> dict[str, Any]:
    return {
        "kind": kind, "id": ident, "state": "pending", "reason": None, "excerpt": None, "attempts": 0,
        "created_at": now_iso(), "started_at": None, "finished_at": None, "run_s": None,
        "host": None, "pid": None, "slurm_job": None, "outputs": {},
    }


def _start(record: dict[str, Any]) -> dict[str, Any]:
    record.update(
        state="running", reason=None, excerpt=None, attempts=int(record.get("attempts") or 0) + 1,
        started_at=now_iso(), finished_at=None, run_s=None, host=socket.gethostname(), pid=os.getpid(),
        slurm_job=_slurm_task_id() or record.get("slurm_job"), outputs={},
    )
    return record


def _slurm_task_id() -> str | None:
    job, task = os.environ.get("SLURM_ARRAY_JOB_ID"), os.environ.get("SLURM_ARRAY_TASK_ID")
    if job and task:
        return f"{job}_{task}"
    return os.environ.get("SLURM_JOB_ID")


@contextmanager
def _recording_end(rec: dict[str, Any], path: Path, t0: float) -> Iterator[None]:
    """Record how the work inside ends, unless it ends well (the caller records that).

    Interrupted (SIGINT, or SIGTERM as SystemExit): 'pending', written at once, re-raised, so
    a resumed sweep runs it again. Any other failure: 'failed' with its reason and LIGGGHTS
    excerpt, not raised: one failure never stops a sweep.
    """
    try:
        yield
    except (KeyboardInterrupt, SystemExit) as err:
        what = "SIGTERM" if isinstance(err, SystemExit) else "SIGINT"
        _finish(rec, "pending", t0, reason=f"interrupted ({what}) after {time.monotonic() - t0:.1f} s; will run again")
        write_json_atomic(path, rec)
        raise
    except Exception as err:  # noqa: BLE001 - every failure is recorded, none stops the sweep
        reason, excerpt = _failure(err)
        _finish(rec, "failed", t0, reason=reason, excerpt=excerpt)


def _finish(record: dict[str, Any], state: str, t0: float, reason: str | None = None, excerpt: str | None = None) -> None:
    record.update(state=state, reason=reason, excerpt=excerpt, finished_at=now_iso(), run_s=round(time.monotonic() - t0, 3))


def _failure(err: BaseException) -> tuple[str, str]:
    if isinstance(err, EngineError):
        return _short_reason(err), _engine_excerpt(err)
    if isinstance(err, RegomechError):
        return f"{type(err).__name__}: {_short_reason(err)}", ""
    tb = "".join(traceback.format_exception(type(err), err, err.__traceback__))
    return f"{type(err).__name__}: {err}", "\n".join(tb.splitlines()[-25:])


def new_case_record(case: Case, cdir: Path, broot: Path | None) -> dict[str, Any]:
    rec = _base_record("case", case.case_id)
    rec.update(
        case_id=case.case_id, index=case.index, params=case.params, fill_key=case.fill_key,
        steps=list(case.study.steps),
        bed_dir=os.path.relpath(broot / "fill", cdir) if broot is not None else None,
    )
    return rec


def run_case(cdir: Path, bed_dir: Path | None = None, engine: Engine | None = None, force: bool = False,
             plots: bool = True) -> dict[str, Any]:
    """Run the case in ``cdir`` (its ``study.json``) and return its final ``case.json`` record
    (``plots=False``: without the steps' plots, as the loop's cached runs are made).

    With ``bed_dir`` (a finished shared fill) the fill is reused, otherwise it runs in
    ``cdir/fill``. A complete case is returned as it is unless ``force``. Engine and other
    failures are recorded (reason, LIGGGHTS excerpt), not raised; ExecutorError is raised only
    when another process is running this case.
    """
    cdir = Path(cdir).absolute()
    study = _read_study(cdir / "study.json")
    lock = FileLock(cdir / LOCK_NAME)
    if not lock.acquire(timeout_s=10.0):
        raise ExecutorError(f"case {cdir.name} is being run by another process ({lock.holder()})")
    try:
        path = cdir / CASE_JSON
        rec = read_record(path)
        if rec is None:
            rec = _base_record("case", cdir.name)
            rec.update(case_id=cdir.name, index=None, params={}, fill_key=fill_key(study), steps=list(study.steps))
        if not force and case_complete(cdir, rec):
            return rec
        bed = Path(bed_dir).absolute() if bed_dir is not None else None
        rec["bed_dir"] = os.path.relpath(bed, cdir) if bed is not None else None
        stop_stale_engines(cdir, [study.engine.executable])
        write_json_atomic(path, _start(rec))
        t0 = time.monotonic()
        with _recording_end(rec, path, t0):
            if bed is not None and not fill_done(bed, fill_key(study)):
                state = read_record(bed.parent / BED_STATE_JSON) or {}
                why = f": {state['reason']}" if state.get("reason") else ""
                raise EngineError(f"shared bed {bed} is not filled{why}", excerpt=state.get("excerpt") or "")
            from regomech.experiments.pipeline import run_study

            results = run_study(study, cdir, engine or Engine.from_config(study.engine), bed_dir=bed, plots=plots)
            write_json_atomic(cdir / SUMMARIES_JSON, results)
            outputs = {}
            for step in study.steps:
                if step == "fill":
                    outputs["fill"] = (
                        os.path.relpath(bed / "bed.json", cdir) if bed is not None else STEP_OUTPUTS["fill"]
                    )
                elif (cdir / STEP_OUTPUTS[step]).is_file():
                    outputs[step] = STEP_OUTPUTS[step]
                else:
                    outputs[step] = SUMMARIES_JSON
            rec["outputs"] = outputs
            _finish(rec, "done", t0)
        write_json_atomic(path, rec)
        return rec
    finally:
        lock.release()


def run_bed(root: Path, engine: Engine | None = None, force: bool = False) -> dict[str, Any]:
    """Fill the shared bed in ``root`` (``root/study.json``) into ``root/fill``; return ``state.json``.

    Waits while another process fills the same bed, then returns its result. Failures are
    recorded (reason, LIGGGHTS excerpt), not raised.
    """
    root = Path(root).absolute()
    study = _read_study(root / "study.json")
    key = fill_key(study)
    lock = FileLock(root / LOCK_NAME)
    lock.acquire(blocking=True)
    try:
        path = root / BED_STATE_JSON
        rec = read_record(path) or _base_record("bed", key)
        rec["fill_key"] = key
        if not force and bed_done(root, key):
            if rec.get("state") != "done":
                rec.update(state="done", reason=None, excerpt=None, outputs={"fill": STEP_OUTPUTS["fill"]})
                rec["finished_at"] = rec.get("finished_at") or now_iso()
                write_json_atomic(path, rec)
            return rec
        stop_stale_engines(root, [study.engine.executable])
        write_json_atomic(path, _start(rec))
        t0 = time.monotonic()
        with _recording_end(rec, path, t0):
            report = run_fill(study, root, engine or Engine.from_config(study.engine))
            rec["outputs"] = {"fill": STEP_OUTPUTS["fill"]}
            rec["n_grains"] = report.get("n_grains")
            _finish(rec, "done", t0)
        write_json_atomic(path, rec)
        return rec
    finally:
        lock.release()


# ---------------------------------------------------------------- preparing a study directory
def prepare(plan: SweepPlan, out_dir: Path) -> None:
    """Write ``sweep.json`` and each case's and bed's directory, study and pending record.

    Existing records are left as they are (a done case keeps its timestamps and results).
    """
    out_dir = Path(out_dir).absolute()
    out_dir.mkdir(parents=True, exist_ok=True)
    plan_json = plan.to_json()
    old = read_record(out_dir / SWEEP_JSON) or {}
    plan_json["created_at"] = old.get("created_at") or now_iso()
    plan_json["base_study"] = plan.base.model_dump(mode="json")
    if {k: v for k, v in old.items() if k != "updated_at"} != plan_json:
        plan_json["updated_at"] = now_iso()
        write_json_atomic(out_dir / SWEEP_JSON, plan_json)
    for key, cases in plan.beds().items():
        broot = bed_root(out_dir, key)
        broot.mkdir(parents=True, exist_ok=True)
        if not (broot / "study.json").is_file():
            write_json_atomic(broot / "study.json", cases[0].study.model_dump(mode="json"))
    for case in plan.cases:
        cdir = case_dir(out_dir, case.case_id)
        cdir.mkdir(parents=True, exist_ok=True)
        if not (cdir / "study.json").is_file():
            write_json_atomic(cdir / "study.json", case.study.model_dump(mode="json"))
        if not (cdir / CASE_JSON).is_file():
            with _try_lock(cdir / LOCK_NAME) as got:
                if got and not (cdir / CASE_JSON).is_file():
                    write_json_atomic(cdir / CASE_JSON, new_case_record(case, cdir, bed_root(out_dir, case.fill_key)))
