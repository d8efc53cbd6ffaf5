"""The study runner: the steps of one study, in order, each in its own directory."""
from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from regomech.experiments import registry as experiments
from regomech.study.models import Study
from regomech.engine.liggghts import Engine, ProgressCallback
from regomech.errors import EngineError
from regomech.experiments.geometry_checks import check_study_geometry
from regomech.study.timestep import warn_overlaps
from regomech.experiments.fill import fill_key, load_bed, plan_fill, run_fill, write_fill_inputs
from regomech.util import write_json_atomic

ProgressFactory = Callable[[str], ProgressCallback | None]


def render_study(study: Study, out_dir: Path, ranks: int | None = None) -> list[Path]:
    """Write every step's deck (and the files it reads) without running anything."""
    check_study_geometry(study)
    warn_overlaps(study)
    ranks = ranks or study.engine.ranks
    written = [write_fill_inputs(plan_fill(study, ranks), study, Path(out_dir) / "fill")]
    for name in study.steps:
        if name == "fill":
            continue
        written.extend(experiments.get(name).render(study, Path(out_dir), ranks, Path(out_dir) / "fill"))
    return written


DONE_MARKER = "step_done.json"


@contextmanager
def _outputs_expected(step_dir: Path) -> Iterator[None]:
    """An output the engine should have written but did not is an EngineError, not a traceback."""
    try:
        yield
    except FileNotFoundError as err:
        missing = err.filename
        if not missing or step_dir.resolve().parent not in Path(missing).resolve().parents:
            raise
        raise EngineError(
            f"LIGGGHTS run in {step_dir} ended without writing {missing}",
            run_dir=str(step_dir),
        ) from None


def _done(out_dir: Path, step: str, study: Study) -> dict[str, Any] | None:
    """The summary of a step finished earlier for this same study, else None.

    The fill is kept for any study with the same fill inputs (its fill key, as sweeps share beds):
    adding a step to a study, or changing the wheel, does not pour the bed again."""
    marker = out_dir / step / DONE_MARKER
    if not marker.is_file():
        return None
    try:
        record = json.loads(marker.read_text())
    except (OSError, ValueError):
        return None
    if step == "fill" and record.get("fill_key") is not None:
        same = record["fill_key"] == fill_key(study)
    else:
        same = record.get("study_hash") == study.param_hash()
    return record.get("summary") if same else None


def _mark_done(out_dir: Path, step: str, study: Study, summary: dict[str, Any]) -> None:
    write_json_atomic(
        out_dir / step / DONE_MARKER,
        {"step": step, "study_hash": study.param_hash(), **({"fill_key": fill_key(study)} if step == "fill" else {}),
         "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
         "summary": summary},
    )


def run_study(
    study: Study,
    out_dir: Path,
    engine: Engine,
    progress_factory: ProgressFactory | None = None,
    bed_dir: Path | None = None,
    resume: bool = False,
    plots: bool = True,
) -> dict[str, Any]:
    """Run the study's steps in order; return each step's summary by name.

    With ``bed_dir`` (a finished fill of the same fill inputs, e.g. shared by the cases of
    a sweep) the fill is not run again and the other steps start from its restart. With
    ``resume``, steps that finished earlier in ``out_dir`` for this same study are kept
    (each finished step leaves ``<step>/step_done.json``), so a killed run continues.
    ``plots=False`` skips the steps' plots (the results are the same).
    """
    out_dir = Path(out_dir)
    check_study_geometry(study)  # a bad STL or a wheel too large for the bed fails before the fill
    warn_overlaps(study)
    out_dir.mkdir(parents=True, exist_ok=True)

    def progress(name: str) -> ProgressCallback | None:
        return progress_factory(name) if progress_factory else None

    if bed_dir is None:
        earlier = _done(out_dir, "fill", study) if resume else None
        if earlier is not None:
            results: dict[str, Any] = {"fill": earlier}
        else:
            with _outputs_expected(out_dir / "fill"):
                results = {"fill": run_fill(study, out_dir, engine, progress("fill"))}
            _mark_done(out_dir, "fill", study, results["fill"])
        bed_dir = out_dir / "fill"
    else:
        bed = load_bed(bed_dir)
        if bed.get("fill_key") != fill_key(study):
            raise EngineError(f"bed in {bed_dir} was filled with other inputs than this study's (fill key differs)")
        results = {"fill": bed}
    for name in study.steps:
        if name == "fill":
            continue
        earlier = _done(out_dir, name, study) if resume else None
        if earlier is not None:
            results[name] = earlier
            continue
        with _outputs_expected(out_dir / name):
            results[name] = experiments.get(name).run(study, out_dir, engine, progress(name), Path(bed_dir), plots=plots)
        _mark_done(out_dir, name, study, results[name])
    return results


def run_study_exclusive(
    study: Study,
    out_dir: Path,
    engine: Engine,
    progress_factory: ProgressFactory | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """:func:`run_study` holding ``out_dir/.lock``, the lock a sweep runner takes.

    A second runner on the same directory (``run`` or ``sweep``) is refused with an
    ExecutorError naming the holder (pid, host, start time). The lock is an ``flock``, so a
    holder that died (even by SIGKILL) leaves no stale lock. Engines a killed runner left
    working in ``out_dir`` are stopped before anything runs.
    """
    from regomech.execution.locks import stop_stale_engines, study_lock

    out_dir = Path(out_dir)
    engine.version()  # the executable is LIGGGHTS before anything is written or locked
    with study_lock(out_dir):
        stop_stale_engines(out_dir, [engine.executable])
        return run_study(study, out_dir, engine, progress_factory, resume=resume)

