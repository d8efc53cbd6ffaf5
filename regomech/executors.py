"""Running the cases of a sweep: directory layout, status records, a local pool and Slurm.

Layout of a study directory (``STUDYDIR``, the ``--out`` of ``regomech sweep``)::

    STUDYDIR/
      sweep.json                 the plan: cases (id, index, parameters, fill key), shared beds
      .lock                      held by the runner working on this directory
      beds/<fill_key>/           one fill shared by every case with these fill inputs
        study.json  state.json  runner.log  .lock
        fill/                    bed.json, bed.restart, fill.in, log.liggghts, provenance.json
      cases/<case_id>/
        study.json               the resolved study of this case
        case.json                status: state, reason, excerpt, timestamps, host, run time
        summaries.json           what each step returned (written before state 'done')
        runner.log  .lock
        wheel/ triaxial/ ...     the steps after the fill (decks, provenance.json, outputs)
      slurm/<NNN>/               batch scripts, task lists, logs/ and submission.json
      results.parquet  results.csv

States: ``pending`` -> ``running`` -> ``done`` | ``failed``. A case is complete only when
``case.json`` says done *and* every output it lists exists; ``running`` with nobody holding the
case's lock means its runner died (partial), and it is always run again; failed cases run
again only with ``retry_failed``. Every record is written atomically (temp file + rename)
and changed only by the holder of the directory's ``.lock`` (``fcntl.flock``: released by
the kernel when a holder dies, even by SIGKILL).

Each case or bed runs in its own process (``python -m regomech.cli case|bed DIR``), both in the
local pool and as a Slurm array task, so one crashing case never takes others down.
"""
from __future__ import annotations

import fcntl
import json
import os
import shlex
import socket
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, TextIO

from regomech import experiments
from regomech.config import Study, study_from_dict
from regomech.engine import (  # noqa: F401 - re-exported: the stale-engine helpers lived here
    ENGINE_PROCESS_NAMES,
    Engine,
    engine_processes_in,
    failure_excerpt,
    process_alive,
    stop_engines_in,
)
from regomech.engine import _ancestors as _engine_ancestors
from regomech.errors import ConfigError, EngineError, ExecutorError, RegomechError
from regomech.fill import RESTART_NAME, fill_key, run_fill
from regomech.sweep import Case, SweepPlan
from regomech.util import write_json_atomic

SWEEP_JSON = "sweep.json"
CASE_JSON = "case.json"
BED_STATE_JSON = "state.json"
SUMMARIES_JSON = "summaries.json"
RUNNER_LOG = "runner.log"
LOCK_NAME = ".lock"
#: Where each step leaves its summary, relative to the run directory (from the experiment registry).
STEP_OUTPUTS = experiments.SUMMARY_FILES
STATES = ("pending", "running", "done", "failed")
EventCallback = Callable[["Event"], None]


@dataclass(frozen=True)
class Event:
    """Something a runner did: a bed or case started, finished or was skipped."""

    kind: str  # "bed" | "case" | "slurm"
    ident: str
    state: str
    detail: str = ""


# ---------------------------------------------------------------- small helpers
def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def available_cores() -> int:
    """Cores this process may run on (CPU affinity, else os.cpu_count())."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def case_dir(out_dir: Path, case_id: str) -> Path:
    return Path(out_dir) / "cases" / case_id


def bed_root(out_dir: Path, key: str) -> Path:
    return Path(out_dir) / "beds" / key


def read_record(path: Path) -> dict[str, Any] | None:
    """A JSON status record, or None if it is missing or unreadable."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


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


def _tail(path: Path, lines: int = 30) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


# ---------------------------------------------------------------- locks
class FileLock:
    """An exclusive ``flock`` on a file; released on :meth:`release` or when the process dies."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._fd: int | None = None

    def acquire(self, blocking: bool = False, timeout_s: float | None = None) -> bool:
        """Take the lock; False when another process holds it (after ``timeout_s`` if given)."""
        if self._fd is not None:
            return True
        if timeout_s is not None and not blocking:
            t_end = time.monotonic() + timeout_s
            while not self.acquire():
                if time.monotonic() >= t_end:
                    return False
                time.sleep(0.05)
            return True
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            os.close(fd)
            return False
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        try:  # who holds it, for humans; the lock itself is the flock
            os.ftruncate(fd, 0)
            os.write(fd, f"{socket.gethostname()} {os.getpid()} {now_iso()}\n".encode())
        except OSError:
            pass
        return True

    def release(self) -> None:
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

    def holder(self) -> str:
        """Who holds the lock, as written by the holder: ``"HOST PID START"`` (or ``"?"``)."""
        try:
            return self.path.read_text().strip() or "?"
        except OSError:
            return "?"

    def holder_text(self) -> str:
        """The holder in words: ``pid 123 on host vm, started 2026-...``."""
        parts = self.holder().split()
        if len(parts) == 3:
            host, pid, start = parts
            return f"pid {pid} on host {host}, started {start}"
        return f"an unknown process ({self.holder()})"

    def __enter__(self) -> "FileLock":
        if not self.acquire():
            raise ExecutorError(
                f"{self.path.parent} is in use by another runner: {self.holder_text()} (lock {self.path})"
            )
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def lock_is_held(path: Path) -> bool:
    """Whether some process (this one included) holds the flock on ``path``."""
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # closing drops a lock taken here
    return False


@contextmanager
def _try_lock(path: Path) -> Iterator[bool]:
    lock = FileLock(path)
    got = lock.acquire()
    try:
        yield got
    finally:
        if got:
            lock.release()


def study_lock(out_dir: Path) -> FileLock:
    """The lock a sweep runner holds on its study directory (use as a context manager)."""
    return FileLock(Path(out_dir) / LOCK_NAME)


# ---------------------------------------------------------------- stale engines
_ancestors = _engine_ancestors
_alive = process_alive


def stop_stale_engines(directory: Path, extra_names: Sequence[str] = (), timeout_s: float = 10.0) -> list[int]:
    """Stop engine processes still working in ``directory``: :func:`regomech.engine.stop_engines_in`."""
    return stop_engines_in(directory, extra_names, timeout_s)


# ---------------------------------------------------------------- verification
def bed_done(root: Path, key: str | None = None) -> bool:
    """A finished fill in ``root/fill``: bed.json (of this fill key) and its restart."""
    return fill_done(Path(root) / "fill", key)


def fill_done(fill_dir: Path, key: str | None = None) -> bool:
    """``fill_dir`` holds a finished fill: bed.json (of this fill key) and its restart."""
    fill_dir = Path(fill_dir)
    bed = read_record(fill_dir / "bed.json")
    if bed is None or not (fill_dir / RESTART_NAME).is_file():
        return False
    return key is None or bed.get("fill_key") == key


def case_outputs_present(cdir: Path, record: dict[str, Any]) -> bool:
    """Every output a done record lists exists (paths relative to the case directory)."""
    outputs = record.get("outputs") or {}
    if not outputs:
        return False
    return all((Path(cdir) / rel).is_file() for rel in outputs.values())


def case_complete(cdir: Path, record: dict[str, Any] | None = None) -> bool:
    rec = record if record is not None else read_record(Path(cdir) / CASE_JSON)
    return rec is not None and rec.get("state") == "done" and case_outputs_present(cdir, rec)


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


def run_case(cdir: Path, bed_dir: Path | None = None, engine: Engine | None = None, force: bool = False) -> dict[str, Any]:
    """Run the case in ``cdir`` (its ``study.json``) and return its final ``case.json`` record.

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
            from regomech.study import run_study

            results = run_study(study, cdir, engine or Engine.from_config(study.engine), bed_dir=bed)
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


def _mark(
    record_path: Path, lock_path: Path, when: Callable[[dict[str, Any]], bool] | None = None, **updates: Any
) -> bool:
    """Update a record under its lock; skipped (False) while someone runs it or unless ``when(record)``."""
    with _try_lock(lock_path) as got:
        if not got:
            return False
        rec = read_record(record_path) or {}
        if when is not None and not when(rec):
            return False
        rec.update(updates)
        write_json_atomic(record_path, rec)
        return True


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


# ---------------------------------------------------------------- status
@dataclass(frozen=True)
class CaseStatus:
    """Where one case stands. ``state`` is one of pending/running/done/failed; ``detail`` says
    more (e.g. 'runner died: will run again', 'queued in Slurm (PENDING)')."""

    case_id: str
    index: int
    params: dict[str, Any]
    fill_key: str
    state: str
    detail: str = ""
    record: dict[str, Any] | None = None

    @property
    def run_s(self) -> float | None:
        return (self.record or {}).get("run_s")


def _slurm_states(job_ids: Sequence[str]) -> dict[str, str]:
    if not job_ids:
        return {}
    from regomech import slurm

    if not slurm.slurm_available():
        return {}
    try:
        return slurm.job_states(list(job_ids))
    except ExecutorError:
        return {}


def _queued(rec: dict[str, Any] | None, states: dict[str, str]) -> str | None:
    """The Slurm state of a record's job when it is still queued or running there."""
    from regomech.slurm import ACTIVE_STATES

    job = (rec or {}).get("slurm_job")
    st = states.get(job) if job else None
    return st if st in ACTIVE_STATES else None


def case_status(out_dir: Path, entry: dict[str, Any], slurm_states: dict[str, str] | None = None) -> CaseStatus:
    """Classify one case of ``sweep.json`` from its record, its outputs and its lock."""
    cid = entry["case_id"]
    cdir = case_dir(out_dir, cid)
    rec = read_record(cdir / CASE_JSON)
    args = (cid, entry.get("index", 0), entry.get("params", {}), entry.get("fill_key", ""))
    if rec is None:
        return CaseStatus(*args, "pending", "not started")
    state = rec.get("state", "pending")
    queued = _queued(rec, slurm_states or {})
    if state == "done":
        if case_outputs_present(cdir, rec):
            return CaseStatus(*args, "done", "", rec)
        return CaseStatus(*args, "pending", "outputs missing: will run again", rec)
    if state == "running":
        if lock_is_held(cdir / LOCK_NAME) or queued == "RUNNING":
            return CaseStatus(*args, "running", f"on {rec.get('host')}", rec)
        return CaseStatus(*args, "pending", "runner died: will run again", rec)
    if state == "failed":
        return CaseStatus(*args, "failed", rec.get("reason") or "", rec)
    if queued:
        return CaseStatus(*args, "pending" if queued == "PENDING" else "running", f"Slurm {rec['slurm_job']} {queued}", rec)
    return CaseStatus(*args, "pending", rec.get("reason") or "", rec)


def sweep_entries(out_dir: Path) -> list[dict[str, Any]]:
    """The cases listed in ``STUDYDIR/sweep.json``; ExecutorError when it is missing."""
    plan = read_record(Path(out_dir) / SWEEP_JSON)
    if plan is None:
        raise ExecutorError(f"{out_dir} holds no sweep ({SWEEP_JSON} is missing): run `regomech sweep` first")
    return list(plan.get("cases") or [])


def study_status(out_dir: Path, entries: list[dict[str, Any]] | None = None, query_slurm: bool = True) -> list[CaseStatus]:
    """Status of every case (from ``sweep.json`` unless ``entries`` are given)."""
    out_dir = Path(out_dir)
    entries = sweep_entries(out_dir) if entries is None else entries
    records = [read_record(case_dir(out_dir, e["case_id"]) / CASE_JSON) for e in entries]
    jobs = sorted({r["slurm_job"] for r in records if r and r.get("slurm_job") and r.get("state") in ("pending", "running")})
    states = _slurm_states(jobs) if query_slurm else {}
    return [case_status(out_dir, e, states) for e in entries]


def status_counts(statuses: Sequence[CaseStatus]) -> dict[str, int]:
    counts = {s: 0 for s in ("done", "running", "failed", "pending")}
    for st in statuses:
        counts[st.state] = counts.get(st.state, 0) + 1
    return counts


# ---------------------------------------------------------------- choosing the work
@dataclass
class Work:
    """What a runner will do: beds to fill, cases to run, and what it leaves alone."""

    fill: list[str] = field(default_factory=list)  # fill keys
    cases: list[Case] = field(default_factory=list)
    bed_jobs: dict[str, str] = field(default_factory=dict)  # fill key -> active Slurm job filling it
    blocked: dict[str, list[Case]] = field(default_factory=dict)  # fill key (failed bed) -> cases
    skipped: dict[str, str] = field(default_factory=dict)  # case id -> why


def select_work(plan: SweepPlan, out_dir: Path, retry_failed: bool = False) -> Work:
    """Decide which cases run: not done, not running elsewhere, failed only with ``retry_failed``."""
    out_dir = Path(out_dir)
    entries = plan.to_json()["cases"]
    records = {e["case_id"]: read_record(case_dir(out_dir, e["case_id"]) / CASE_JSON) for e in entries}
    bed_records = {k: read_record(bed_root(out_dir, k) / BED_STATE_JSON) for k in plan.beds()}
    jobs = [r["slurm_job"] for r in [*records.values(), *bed_records.values()]
            if r and r.get("slurm_job") and r.get("state") in ("pending", "running")]
    states = _slurm_states(sorted(set(jobs)))
    work = Work()
    for case, entry in zip(plan.cases, entries):
        st = case_status(out_dir, entry, states)
        if st.state == "done":
            work.skipped[case.case_id] = "done"
        elif st.state == "running" or _queued(st.record, states):
            work.skipped[case.case_id] = f"running elsewhere ({st.detail})"
        elif st.state == "failed" and not retry_failed:
            work.skipped[case.case_id] = "failed (use --retry-failed to run it again)"
        else:
            work.cases.append(case)
    for key in dict.fromkeys(c.fill_key for c in work.cases):
        broot = bed_root(out_dir, key)
        if bed_done(broot, key):
            continue
        rec = bed_records.get(key)
        queued = _queued(rec, states)
        if queued and rec:
            work.bed_jobs[key] = rec["slurm_job"]
            continue
        if rec and rec.get("state") == "failed" and not retry_failed:
            work.blocked[key] = [c for c in work.cases if c.fill_key == key]
            continue
        work.fill.append(key)
    blocked = {c.case_id for cs in work.blocked.values() for c in cs}
    work.cases = [c for c in work.cases if c.case_id not in blocked]
    return work


def _fail_dependants(out_dir: Path, key: str, cases: Sequence[Case], on_event: EventCallback | None, earlier: bool = False) -> None:
    """Record the failure of a shared bed in each case that needed it."""
    bed = read_record(bed_root(out_dir, key) / BED_STATE_JSON) or {}
    reason = f"shared bed {key} failed: {bed.get('reason') or 'unknown reason'}"
    if earlier:
        reason += " (in an earlier run; use --retry-failed to fill it again)"
    for case in cases:
        cdir = case_dir(out_dir, case.case_id)
        stamp = now_iso()
        if _mark(cdir / CASE_JSON, cdir / LOCK_NAME, state="failed", reason=reason, excerpt=bed.get("excerpt"),
                 finished_at=stamp, started_at=None, run_s=None, outputs={}, host=socket.gethostname()):
            if on_event:
                on_event(Event("case", case.case_id, "failed", reason))


# ---------------------------------------------------------------- outcome
@dataclass
class SweepOutcome:
    """The end of a run: each case's state and what this runner did."""

    out_dir: Path
    states: dict[str, str]
    ran: list[str] = field(default_factory=list)
    filled: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    job_ids: list[str] = field(default_factory=list)
    submission_dir: Path | None = None

    def counts(self) -> dict[str, int]:
        counts = {s: 0 for s in ("done", "running", "failed", "pending")}
        for s in self.states.values():
            counts[s] = counts.get(s, 0) + 1
        return counts

    @property
    def ok(self) -> bool:
        return all(s == "done" for s in self.states.values())


def _final_states(plan: SweepPlan, out_dir: Path, query_slurm: bool = False) -> dict[str, str]:
    return {s.case_id: s.state for s in study_status(out_dir, plan.to_json()["cases"], query_slurm=query_slurm)}


# ---------------------------------------------------------------- commands run by executors
def _package_root() -> str:
    import regomech

    return str(Path(regomech.__file__).resolve().parent.parent)


def cli_command(python: str, *args: str) -> list[str]:
    """``python -m regomech.cli ARGS`` as an argument list."""
    return [python, "-m", "regomech.cli", *args]


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    root = _package_root()
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def _shell_line(python: str, *args: str) -> str:
    """A task-list line: the same interpreter and regomech code as the submitting process."""
    root = shlex.quote(_package_root())
    cmd = shlex.join(cli_command(python, *args))
    return f"PYTHONPATH={root}${{PYTHONPATH:+:$PYTHONPATH}} {cmd}"


# ---------------------------------------------------------------- local executor
@dataclass
class _Job:
    kind: str  # bed | case
    ident: str
    cost: int
    proc: subprocess.Popen[bytes]
    log: TextIO
    t0: float


def run_local(
    plan: SweepPlan,
    out_dir: Path,
    *,
    jobs: int | None = None,
    retry_failed: bool = False,
    on_event: EventCallback | None = None,
    python: str | None = None,
    poll_s: float = 0.1,
) -> SweepOutcome:
    """Run the sweep on this machine: shared fills first, then their cases, in parallel.

    ``jobs`` is the number of core slots (default: the cores this process may use); a case
    with ``engine.ranks = n`` takes n slots (a case needing more than all of them runs alone).
    Each bed and case runs as ``python -m regomech.cli bed|case DIR`` in this process group.
    """
    out_dir = Path(out_dir).absolute()
    slots = jobs if jobs is not None else available_cores()
    if slots < 1:
        raise ExecutorError(f"jobs must be at least 1, got {slots}")
    python = python or sys.executable
    with study_lock(out_dir):
        prepare(plan, out_dir)
        work = select_work(plan, out_dir, retry_failed)
        outcome = SweepOutcome(out_dir, {}, skipped=dict(work.skipped))
        for key, cases in work.blocked.items():
            _fail_dependants(out_dir, key, cases, on_event, earlier=True)
        ranks_of = {c.fill_key: c.ranks for c in plan.cases}
        beds_todo = list(work.fill)
        waiting: dict[str, list[Case]] = {}
        ready: list[Case] = []
        filling = set(beds_todo) | set(work.bed_jobs)
        for case in work.cases:
            if case.fill_key in filling:
                waiting.setdefault(case.fill_key, []).append(case)
            else:
                ready.append(case)
        running: list[_Job] = []
        env = _child_env()

        def launch(kind: str, ident: str, ranks: int, args: list[str], log_path: Path) -> None:
            log = open(log_path, "a", encoding="utf-8")  # noqa: SIM115 - closed when the job ends
            log.write(f"==== {now_iso()} {shlex.join(args)}\n")
            log.flush()
            # cwd: the study directory (the engine's `liggghts -h` probe leaves a log.liggghts there)
            proc = subprocess.Popen(
                args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, cwd=out_dir
            )
            running.append(_Job(kind, ident, min(ranks, slots), proc, log, time.monotonic()))
            if on_event:
                on_event(Event(kind, ident, "running"))

        def used() -> int:
            return sum(j.cost for j in running)

        def fits(ranks: int) -> bool:
            return not running or used() + min(ranks, slots) <= slots

        def finish(job: _Job) -> None:
            rc = job.proc.returncode
            job.log.close()
            if job.kind == "bed":
                broot = bed_root(out_dir, job.ident)
                outcome.filled.append(job.ident)
                if bed_done(broot, job.ident):
                    ready.extend(waiting.pop(job.ident, []))
                    if on_event:
                        on_event(Event("bed", job.ident, "done", f"{time.monotonic() - job.t0:.1f} s"))
                    return
                rec = read_record(broot / BED_STATE_JSON) or {}
                if rec.get("state") != "failed":
                    _mark(broot / BED_STATE_JSON, broot / LOCK_NAME, state="failed", finished_at=now_iso(),
                          reason=f"bed runner exited with code {rc}", excerpt=_tail(broot / RUNNER_LOG))
                    rec = read_record(broot / BED_STATE_JSON) or {}
                if on_event:
                    on_event(Event("bed", job.ident, "failed", rec.get("reason") or ""))
                _fail_dependants(out_dir, job.ident, waiting.pop(job.ident, []), on_event)
                return
            cdir = case_dir(out_dir, job.ident)
            outcome.ran.append(job.ident)
            rec = read_record(cdir / CASE_JSON) or {}
            if rec.get("state") not in ("done", "failed"):
                _mark(cdir / CASE_JSON, cdir / LOCK_NAME, state="failed", finished_at=now_iso(),
                      reason=f"case runner exited with code {rc}", excerpt=_tail(cdir / RUNNER_LOG))
                rec = read_record(cdir / CASE_JSON) or {}
            if on_event:
                detail = f"{rec.get('run_s') or 0:.1f} s" if rec.get("state") == "done" else (rec.get("reason") or "")
                on_event(Event("case", job.ident, rec.get("state", "failed"), detail))

        try:
            while beds_todo or ready or running:
                launched = True
                while launched:
                    launched = False
                    # cases whose bed is ready first (results come early), then fills
                    if ready and fits(ready[0].ranks):
                        case = ready.pop(0)
                        cdir = case_dir(out_dir, case.case_id)
                        args = cli_command(python, "case", str(cdir), "--bed-dir", str(bed_root(out_dir, case.fill_key) / "fill"))
                        launch("case", case.case_id, case.ranks, args, cdir / RUNNER_LOG)
                        launched = True
                    elif beds_todo and fits(ranks_of[beds_todo[0]]):
                        key = beds_todo.pop(0)
                        broot = bed_root(out_dir, key)
                        launch("bed", key, ranks_of[key], cli_command(python, "bed", str(broot)), broot / RUNNER_LOG)
                        launched = True
                for job in [j for j in running if j.proc.poll() is not None]:
                    running.remove(job)
                    finish(job)
                if running:
                    time.sleep(poll_s)
                elif not ready and not beds_todo:
                    break
        finally:
            _stop_jobs(running)
        for key, cases in waiting.items():  # beds filled elsewhere (Slurm) that we did not wait for
            for case in cases:
                outcome.skipped[case.case_id] = f"waits for bed {key}, filled by Slurm job {work.bed_jobs.get(key)}"
        outcome.states = _final_states(plan, out_dir)
        return outcome


def _stop_jobs(jobs: list[_Job], timeout_s: float = 15.0) -> None:
    """SIGTERM the children still running (they record 'interrupted'), then SIGKILL."""
    for job in jobs:
        if job.proc.poll() is None:
            job.proc.terminate()
    t_end = time.monotonic() + timeout_s
    for job in jobs:
        try:
            job.proc.wait(timeout=max(0.1, t_end - time.monotonic()))
        except subprocess.TimeoutExpired:
            job.proc.kill()
            job.proc.wait()
        job.log.close()


# ---------------------------------------------------------------- Slurm executor
@dataclass(frozen=True)
class SlurmSettings:
    """sbatch settings of a sweep (see :class:`regomech.slurm.SlurmOptions`); ``ntasks`` of each
    array is the MPI ranks of its cases, ``mem_per_task`` is per rank."""

    partition: str | None = None
    time_limit: str = "01:00:00"
    mem_per_task: str | None = None
    account: str | None = None
    extra_sbatch_lines: tuple[str, ...] = ()
    max_parallel: int | None = None

    def options(self, ntasks: int, job_name: str) -> Any:
        from regomech.slurm import SlurmOptions

        return SlurmOptions(
            partition=self.partition, time_limit=self.time_limit, mem_per_task=self.mem_per_task,
            account=self.account, ntasks=ntasks, extra_sbatch_lines=tuple(self.extra_sbatch_lines),
            job_name=job_name, max_parallel=self.max_parallel,
        )


def _next_submission_dir(out_dir: Path) -> Path:
    base = Path(out_dir) / "slurm"
    base.mkdir(parents=True, exist_ok=True)
    n = 1 + max((int(p.name) for p in base.iterdir() if p.is_dir() and p.name.isdigit()), default=0)
    d = base / f"{n:03d}"
    d.mkdir()
    return d


def _attempts(record_path: Path) -> int:
    return int((read_record(record_path) or {}).get("attempts") or 0)


def _unchanged(attempts: int) -> Callable[[dict[str, Any]], bool]:
    """A ``when`` for :func:`_mark`: the record was not started since ``attempts`` was read."""
    return lambda rec: int(rec.get("attempts") or 0) == attempts


def _job_name(study: Study, what: str) -> str:
    name = f"rm-{study.name}-{what}"
    return name[:128]


def submit_slurm(
    plan: SweepPlan,
    out_dir: Path,
    settings: SlurmSettings,
    *,
    retry_failed: bool = False,
    python: str | None = None,
    on_event: EventCallback | None = None,
) -> SweepOutcome:
    """Submit the work of a sweep as Slurm job arrays and return without waiting.

    Fills go first: one array task per bed (one array per rank count). The cases of each bed
    filled now form an array that depends on its fill task (``afterok``); cases whose bed is
    already filled form arrays without dependencies. Scripts, task lists, logs and
    ``submission.json`` are kept in ``STUDYDIR/slurm/<NNN>/``; each task runs
    ``python -m regomech.cli bed|case DIR`` with this interpreter (absolute paths).
    """
    out_dir = Path(out_dir).absolute()
    with study_lock(out_dir):
        return _submit(plan, out_dir, settings, retry_failed, python, on_event)


def _submit(
    plan: SweepPlan, out_dir: Path, settings: SlurmSettings, retry_failed: bool, python: str | None,
    on_event: EventCallback | None,
) -> SweepOutcome:
    """:func:`submit_slurm` for a caller holding the study lock."""
    from regomech import slurm

    python = os.path.abspath(python or sys.executable)
    prepare(plan, out_dir)
    work = select_work(plan, out_dir, retry_failed)
    outcome = SweepOutcome(out_dir, {}, skipped=dict(work.skipped))
    for key, cases in work.blocked.items():
        _fail_dependants(out_dir, key, cases, on_event, earlier=True)
    if not work.fill and not work.cases:
        outcome.states = _final_states(plan, out_dir)
        return outcome
    sub = _next_submission_dir(out_dir)
    logs = sub / "logs"
    record: dict[str, Any] = {"submitted_at": now_iso(), "python": python, "fills": [], "cases": []}
    ranks_of = {c.fill_key: c.ranks for c in plan.cases}
    bed_task: dict[str, str] = dict(work.bed_jobs)

    def submit_array(name: str, lines: list[str], ntasks: int, what: str, dependency: list[str]) -> str:
        tasks = slurm.write_task_list(lines, sub / f"{name}.txt")
        script = sub / f"{name}.sbatch"
        text = slurm.render_array_script(tasks, settings.options(ntasks, _job_name(plan.base, what)), logs, sub)
        script.write_text(text)
        job = slurm.submit(script, dependency=dependency, dependency_type="afterok")
        outcome.job_ids.append(job)
        if on_event:
            dep = f" after {','.join(dependency)}" if dependency else ""
            on_event(Event("slurm", job, "submitted", f"{script.relative_to(out_dir)}: {len(lines)} task(s){dep}"))
        return job

    by_ranks: dict[int, list[str]] = {}
    for key in work.fill:
        by_ranks.setdefault(ranks_of[key], []).append(key)
    for ranks, keys in sorted(by_ranks.items()):
        name = f"fills-r{ranks}"
        lines = [_shell_line(python, "bed", str(bed_root(out_dir, k))) for k in keys]
        before = {k: _attempts(bed_root(out_dir, k) / BED_STATE_JSON) for k in keys}
        job = submit_array(name, lines, ranks, "fill", [])
        record["fills"].append({"job": job, "script": f"{name}.sbatch", "tasks": keys})
        for i, key in enumerate(keys):
            bed_task[key] = f"{job}_{i}"
            broot = bed_root(out_dir, key)
            # a task that already started records its own job id: never overwrite it
            _mark(broot / BED_STATE_JSON, broot / LOCK_NAME, _unchanged(before[key]), kind="bed", id=key,
                  fill_key=key, state="pending", reason=None, excerpt=None, slurm_job=f"{job}_{i}",
                  submitted_at=now_iso())
    groups: dict[tuple[str | None, int], list[Case]] = {}
    for case in work.cases:
        groups.setdefault((bed_task.get(case.fill_key), case.ranks), []).append(case)
    for n, ((dep, ranks), cases) in enumerate(groups.items(), start=1):
        name = f"cases-{n:03d}-r{ranks}"
        lines = [
            _shell_line(python, "case", str(case_dir(out_dir, c.case_id)), "--bed-dir",
                        str(bed_root(out_dir, c.fill_key) / "fill"))
            for c in cases
        ]
        before = {c.case_id: _attempts(case_dir(out_dir, c.case_id) / CASE_JSON) for c in cases}
        job = submit_array(name, lines, ranks, "cases", [dep] if dep else [])
        record["cases"].append({"job": job, "script": f"{name}.sbatch", "dependency": dep, "tasks": [c.case_id for c in cases]})
        for i, c in enumerate(cases):
            cdir = case_dir(out_dir, c.case_id)
            _mark(cdir / CASE_JSON, cdir / LOCK_NAME, _unchanged(before[c.case_id]), state="pending", reason=None,
                  excerpt=None, slurm_job=f"{job}_{i}", submitted_at=now_iso())
            outcome.ran.append(c.case_id)
    outcome.filled = list(work.fill)
    write_json_atomic(sub / "submission.json", record)
    outcome.submission_dir = sub
    outcome.states = _final_states(plan, out_dir)
    return outcome


def reconcile_slurm(plan: SweepPlan, out_dir: Path, task_states: dict[str, str], submission_dir: Path | None = None) -> None:
    """After the jobs ended: record tasks Slurm ended without the case recording it (time
    limit, out of memory, cancelled because its bed's fill failed)."""
    from regomech.slurm import TERMINAL_STATES

    out_dir = Path(out_dir)
    logs = submission_dir / "logs" if submission_dir else None

    def log_tail(job: str) -> str:
        return _tail(logs / f"{job}.err") if logs else ""

    for key in plan.beds():
        broot = bed_root(out_dir, key)
        rec = read_record(broot / BED_STATE_JSON) or {}
        job = rec.get("slurm_job")
        st = task_states.get(job or "")
        if st in TERMINAL_STATES and not bed_done(broot, key) and rec.get("state") != "failed":
            _mark(broot / BED_STATE_JSON, broot / LOCK_NAME, state="failed", finished_at=now_iso(),
                  reason=f"Slurm task {job} ended {st}", excerpt=log_tail(job or ""))
    for case in plan.cases:
        cdir = case_dir(out_dir, case.case_id)
        rec = read_record(cdir / CASE_JSON) or {}
        job = rec.get("slurm_job")
        st = task_states.get(job or "")
        if st not in TERMINAL_STATES or rec.get("state") in ("done", "failed"):
            continue
        broot = bed_root(out_dir, case.fill_key)
        bed = read_record(broot / BED_STATE_JSON) or {}
        if st == "CANCELLED" and bed.get("state") == "failed":
            _fail_dependants(out_dir, case.fill_key, [case], None)
        else:
            _mark(cdir / CASE_JSON, cdir / LOCK_NAME, state="failed", finished_at=now_iso(),
                  reason=f"Slurm task {job} ended {st}", excerpt=log_tail(job or ""))


def run_slurm(
    plan: SweepPlan,
    out_dir: Path,
    settings: SlurmSettings,
    *,
    retry_failed: bool = False,
    wait: bool = True,
    poll_s: float = 2.0,
    timeout_s: float | None = None,
    python: str | None = None,
    on_event: EventCallback | None = None,
) -> SweepOutcome:
    """Submit the sweep to Slurm and, with ``wait``, poll until every task ended."""
    from regomech import slurm

    if not slurm.slurm_available():
        raise ExecutorError("Slurm is not available here: sinfo is missing or shows no node that can take jobs")
    out_dir = Path(out_dir).absolute()
    with study_lock(out_dir):
        outcome = _submit(plan, out_dir, settings, retry_failed, python, on_event)
        if not wait or not outcome.job_ids:
            return outcome
        states = slurm.wait(outcome.job_ids, poll_s=poll_s, timeout_s=timeout_s)
        reconcile_slurm(plan, out_dir, states, outcome.submission_dir)
    outcome.states = _final_states(plan, out_dir)
    if on_event:
        for cid in outcome.ran:
            rec = read_record(case_dir(out_dir, cid) / CASE_JSON) or {}
            st = rec.get("state", "?")
            on_event(Event("case", cid, st, f"{rec.get('run_s') or 0:.1f} s" if st == "done" else (rec.get("reason") or "")))
    return outcome
