"""Running a sweep on this machine: choosing the work, and a pool of case and bed processes.

Shared fills run first, then their cases, in parallel on the cores this process may use.
Each bed and case runs in its own process (``python -m regomech.cli.main bed|case DIR``), so one
crashing case never takes others down. :func:`select_work` and :class:`SweepOutcome` are
shared with the Slurm executor (:mod:`regomech.execution.slurm_submit`).
"""
from __future__ import annotations

import os
import shlex
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from regomech.errors import ExecutorError
from regomech.execution.layout import (
    BED_STATE_JSON,
    CASE_JSON,
    RUNNER_LOG,
    Event,
    EventCallback,
    _tail,
    bed_root,
    case_dir,
    now_iso,
    read_record,
)
from regomech.execution.locks import LOCK_NAME, _mark, study_lock
from regomech.execution.runner import prepare
from regomech.execution.status import _queued, _slurm_states, bed_done, case_status, study_status
from regomech.study.sweep import Case, SweepPlan


def available_cores() -> int:
    """Cores this process may run on (CPU affinity, else os.cpu_count())."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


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
    """``python -m regomech.cli.main ARGS`` as an argument list."""
    return [python, "-m", "regomech.cli.main", *args]


def case_arguments(out_dir: Path, case: Case, plots: bool = True) -> list[str]:
    """``case DIR --bed-dir BED [--no-plots]``: what each executor runs for one case."""
    return ["case", str(case_dir(out_dir, case.case_id)), "--bed-dir", str(bed_root(out_dir, case.fill_key) / "fill"),
            *(() if plots else ("--no-plots",))]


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
    plots: bool = True,
) -> SweepOutcome:
    """Run the sweep on this machine: shared fills first, then their cases, in parallel.

    ``jobs`` is the number of core slots (default: the cores this process may use); a case
    with ``engine.ranks = n`` takes n slots (a case needing more than all of them runs alone).
    Each bed and case runs as ``python -m regomech.cli.main bed|case DIR`` in this process group
    (``plots=False``: the cases with ``--no-plots``, as the loop's cached runs are made).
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
                        args = cli_command(python, *case_arguments(out_dir, case, plots))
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
