"""Running a sweep on Slurm: job arrays of fills and cases, and reconciling what Slurm ended.

Fills go first, one array task per bed; the cases of a bed filled now depend on its task
(``afterok``). Each task runs ``python -m regomech.cli.main bed|case DIR``, as the local pool does.
The typed sbatch/squeue/sacct wrapper is :mod:`regomech.execution.slurm`, imported when used.
"""
from __future__ import annotations

import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from regomech.study.models import Study
from regomech.errors import ExecutorError
from regomech.execution.layout import (
    BED_STATE_JSON,
    CASE_JSON,
    Event,
    EventCallback,
    _tail,
    bed_root,
    case_dir,
    now_iso,
    read_record,
)
from regomech.execution.local import (
    SweepOutcome, _fail_dependants, _final_states, _shell_line, case_arguments, select_work,
)
from regomech.execution.locks import LOCK_NAME, _mark, study_lock
from regomech.execution.runner import prepare
from regomech.execution.status import bed_done
from regomech.study.sweep import Case, SweepPlan
from regomech.util import write_json_atomic, write_text_atomic


# ---------------------------------------------------------------- Slurm executor
@dataclass(frozen=True)
class SlurmSettings:
    """sbatch settings of a sweep (see :class:`regomech.execution.slurm.SlurmOptions`); ``ntasks`` of each
    array is the MPI ranks of its cases, ``mem_per_task`` is per rank."""

    partition: str | None = None
    time_limit: str = "01:00:00"
    mem_per_task: str | None = None
    account: str | None = None
    extra_sbatch_lines: tuple[str, ...] = ()
    max_parallel: int | None = None

    def options(self, ntasks: int, job_name: str) -> Any:
        from regomech.execution.slurm import SlurmOptions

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
    plots: bool = True,
) -> SweepOutcome:
    """Submit the work of a sweep as Slurm job arrays and return without waiting.

    Fills go first: one array task per bed (one array per rank count). The cases of each bed
    filled now form an array that depends on its fill task (``afterok``); cases whose bed is
    already filled form arrays without dependencies. Scripts, task lists, logs and
    ``submission.json`` are kept in ``STUDYDIR/slurm/<NNN>/``; each task runs
    ``python -m regomech.cli.main bed|case DIR`` with this interpreter (absolute paths;
    ``plots=False`` adds ``--no-plots`` to the cases).
    """
    out_dir = Path(out_dir).absolute()
    with study_lock(out_dir):
        return _submit(plan, out_dir, settings, retry_failed, python, on_event, plots)


def _submit(
    plan: SweepPlan, out_dir: Path, settings: SlurmSettings, retry_failed: bool, python: str | None,
    on_event: EventCallback | None, plots: bool = True,
) -> SweepOutcome:
    """:func:`submit_slurm` for a caller holding the study lock."""
    from regomech.execution import slurm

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
        write_text_atomic(script, text)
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
        lines = [_shell_line(python, *case_arguments(out_dir, c, plots)) for c in cases]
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
    from regomech.execution.slurm import TERMINAL_STATES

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
    plots: bool = True,
) -> SweepOutcome:
    """Submit the sweep to Slurm and, with ``wait``, poll until every task ended (``plots``: as
    :func:`submit_slurm`)."""
    from regomech.execution import slurm

    if not slurm.slurm_available():
        raise ExecutorError("Slurm is not available here: sinfo is missing or shows no node that can take jobs")
    out_dir = Path(out_dir).absolute()
    with study_lock(out_dir):
        outcome = _submit(plan, out_dir, settings, retry_failed, python, on_event, plots)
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
