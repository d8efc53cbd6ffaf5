"""DEM evaluations of the loop: each run is a case of the executor, cached by the hash of its study."""
from __future__ import annotations

import copy
import json
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from regomech.calibration.progress import BatchProgress, CostEntry, CostLedger, RecordPoller, case_wall_s
from regomech.errors import ConfigError, ExecutorError
from regomech.execution.slurm_submit import SlurmSettings
from regomech.experiments import registry as experiments
from regomech.study.load import study_from_dict
from regomech.study.models import Study

EXECUTORS = ("local", "slurm")


@dataclass(frozen=True)
class LoopExecutor:
    """How the Evaluator runs each DEM batch: ``local`` (:func:`regomech.execution.local.run_local` on
    ``jobs`` core slots) or ``slurm`` (one :func:`regomech.execution.slurm_submit.run_slurm` per batch,
    job arrays with ``slurm``'s sbatch settings, waited for, polled every ``poll_s``; ``timeout_s``
    bounds each batch's wait)."""

    kind: str = "local"
    jobs: int | None = None
    slurm: SlurmSettings | None = None
    poll_s: float = 2.0
    timeout_s: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise ConfigError(f"executor {self.kind!r} is not one of {', '.join(EXECUTORS)}")
        if self.jobs is not None and (isinstance(self.jobs, bool) or not isinstance(self.jobs, int) or self.jobs < 1):
            raise ConfigError(f"jobs = {self.jobs!r} is out of range: at least 1 core slot")
        if not self.poll_s > 0:
            raise ConfigError(f"poll_s = {self.poll_s!r} must be positive")
        if self.timeout_s is not None and not self.timeout_s > 0:
            raise ConfigError(f"timeout_s = {self.timeout_s!r} must be positive")
        if self.kind == "slurm":
            (self.slurm or SlurmSettings()).options(1, "regomech-check")  # bad --time/--mem/--max-parallel, now

    def check_available(self) -> None:
        """ExecutorError unless this executor can run here (Slurm: sbatch on PATH and a node up)."""
        if self.kind != "slurm":
            return
        from regomech.execution.slurm import slurm_available

        if shutil.which("sbatch") is None:
            raise ExecutorError("executor 'slurm': sbatch is not on PATH")
        if not slurm_available():
            raise ExecutorError("executor 'slurm': sinfo is missing or shows no node that can take jobs")


# ---------------------------------------------------------------- running DEM cases
@dataclass
class RunOutput:
    """One DEM evaluation: its parameters, study, outcome and (aligned) model output."""

    case_id: str
    params: dict[str, float]
    study: dict[str, Any]
    role: str
    ok: bool
    reason: str = ""
    cached: bool = False
    run_dir: Path | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    bed: dict[str, Any] = field(default_factory=dict)
    raw: pd.DataFrame | None = None  # the step's table (timeseries.csv or curves.csv)

    @property
    def effects(self) -> frozenset[str]:
        return frozenset(k.split(":", 1)[0] for k in self.params if ":" in k)


class Evaluator:
    """Runs batches of studies as DEM cases, cached by the hash of the resolved study, through
    :func:`regomech.execution.local.run_local` (one process per case, shared fills, ``cache_dir`` laid
    out as a sweep's study directory), or through Slurm (``executor``, a :class:`LoopExecutor`; ``jobs``
    is used only without one).

    Logs a line per finished run with the batch's ETA, and keeps each run's core-hours with the role
    it was asked for (:meth:`core_hours_by_effect`, :attr:`cost`). A rerun on the same cache runs only
    the cases not finished: done and failed ones are read back, a case left ``running`` by a killed
    process (nobody holds its lock) is run again by the executor."""

    backend = "executor"

    def __init__(self, cache_dir: Path, jobs: int | None = None,
                 log: Callable[[str], None] | None = None, executor: LoopExecutor | None = None) -> None:
        if executor is not None and jobs is not None:
            raise ConfigError("Evaluator: give jobs in the LoopExecutor, not beside it")
        executor = executor or LoopExecutor("local", jobs=jobs)
        executor.check_available()
        self.executor = executor
        self.cache_dir = Path(cache_dir).absolute()
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        jobs = executor.jobs
        if jobs is None:
            from regomech.execution.local import available_cores

            jobs = max(1, min(2, available_cores()))
        self.jobs = int(jobs)
        self.log = log or (lambda msg: None)
        self.executed = 0
        self.cached = 0
        self.failed = 0
        self.batches = 0
        self.ledger = CostLedger()
        self._memo: dict[str, RunOutput] = {}

    # -- public
    def evaluate(self, requests: Sequence[tuple[dict[str, float], dict[str, Any], str]]) -> list[RunOutput]:
        """Run ``(params, study dict, role)`` requests (one parallel batch); same order out.

        A study that does not validate gives a failed RunOutput (its reason), not an exception."""
        import hashlib

        from regomech.study.sweep import case_id

        prepared: list[tuple[str, Study | None, str]] = []
        for _params, sd, role in requests:
            try:
                study = study_from_dict(copy.deepcopy(sd), source=f"loop run ({role})")
            except ConfigError as err:
                blob = json.dumps(sd, sort_keys=True, default=str).encode()
                prepared.append(("invalid-" + hashlib.sha256(blob).hexdigest()[:12], None, str(err)))
                continue
            prepared.append((case_id(study), study, ""))
        todo: dict[str, Study] = {}
        for cid, maybe, _ in prepared:
            if maybe is not None and cid not in self._memo and cid not in todo:
                todo[cid] = maybe
        fresh: dict[str, Study] = {}
        if todo:
            fresh = {cid: s for cid, s in todo.items() if not self._complete(cid)}
            n_cached = len(todo) - len(fresh)
            self.cached += n_cached
            if fresh:
                self.batches += 1
                where = (f"on {self.jobs} job(s)" if self.executor.kind == "local"
                         else "as Slurm job array(s)")
                self.log(f"  DEM batch {self.batches}: {len(fresh)} run(s) {where}"
                         + (f", {n_cached} from the cache" if n_cached else ""))
                t0 = time.monotonic()
                ran, filled = self._run_executor(fresh)
                self.executed += len(fresh)
                self.log(f"  DEM batch {self.batches} done in {time.monotonic() - t0:.0f} s")
                self._charge(requests, prepared, fresh, ran, filled)
        self._charge_cached(requests, prepared, fresh)
        out: list[RunOutput] = []
        for (params, sd, role), (cid, maybe, reason) in zip(requests, prepared):
            if maybe is None:
                out.append(RunOutput(cid, dict(params), sd, role, False, reason=reason))
                continue
            if cid not in self._memo:
                self._memo[cid] = self._read(cid, maybe)
                if not self._memo[cid].ok:
                    self.failed += 1
            b = self._memo[cid]
            out.append(RunOutput(cid, dict(params), b.study or maybe.model_dump(mode="json"), role, b.ok, b.reason,
                                 cid not in fresh, b.run_dir, b.summary, b.bed, b.raw))
        return out

    @property
    def counts(self) -> dict[str, int]:
        return {"dem_runs": self.executed, "cached": self.cached, "failed": self.failed, "batches": self.batches,
                "ledger_entries": len(self.ledger.entries)}  # its difference over a loop is that loop's cost_of_last

    def core_hours_by_effect(self) -> dict[str, dict[str, Any]]:
        """Core-hours (wall time x ranks) of the runs made for each effect (``design:<effect>``,
        ``confirm:<effect>``, ``screen:<effect>``), the rest under ``baseline``; each group with its
        executed ``runs``, ``cached`` requests (0 core-hours) and ``fills`` (its first request's beds)."""
        return self.ledger.by_effect()

    @property
    def cost(self) -> dict[str, Any]:
        """What this Evaluator's DEM runs cost: total and fill core-hours, by effect and by role (JSON)."""
        return {"executor": self.executor.kind, **self.ledger.summary()}

    def cost_of_last(self, entries: int) -> dict[str, Any]:
        """:attr:`cost` of the last ``entries`` requests (one loop's: the change of ``counts["ledger_entries"]``)."""
        return {"executor": self.executor.kind, **self.ledger.summary(last=entries)}

    # -- cost accounting
    def _charge(self, requests: Sequence[tuple[dict[str, float], dict[str, Any], str]],
                prepared: list[tuple[str, Study | None, str]], fresh: dict[str, Study],
                ran: list[str], filled: list[str]) -> None:
        """Record the wall time x ranks of each case run now under the role of its first request, and
        each bed filled now under the first request that needed it."""
        from regomech.execution.layout import BED_STATE_JSON, bed_root, read_record
        from regomech.experiments.fill import fill_key

        seen: set[str] = set()
        beds = set(filled)
        for (_p, _sd, role), (cid, study, _r) in zip(requests, prepared):
            if study is None or cid not in fresh or cid in seen:
                continue
            seen.add(cid)
            ranks = int(study.engine.ranks)
            wall = case_wall_s(self.cache_dir, cid) if cid in ran else None
            self.ledger.add(CostEntry(cid, role, wall or 0.0, ranks))
            key = fill_key(study)
            if key in beds:
                beds.discard(key)
                rec = read_record(bed_root(self.cache_dir, key) / BED_STATE_JSON) or {}
                bwall = rec.get("run_s")
                self.ledger.add(CostEntry(key, role, float(bwall) if isinstance(bwall, (int, float)) else 0.0,
                                          ranks, kind="fill"))

    def _charge_cached(self, requests: Sequence[tuple[dict[str, float], dict[str, Any], str]],
                       prepared: list[tuple[str, Study | None, str]], fresh: dict[str, Study]) -> None:
        """Every other valid request was answered by the cache or an earlier batch: 0 core-hours."""
        charged: set[str] = set()
        for (_p, _sd, role), (cid, study, _r) in zip(requests, prepared):
            if study is None:
                continue
            if cid in fresh and cid not in charged:
                charged.add(cid)
                continue
            self.ledger.add(CostEntry(cid, role, 0.0, int(study.engine.ranks), cached=True))

    # -- backends
    def _case_dir(self, cid: str) -> Path:
        return self.cache_dir / "cases" / cid

    def _complete(self, cid: str) -> bool:
        from regomech.execution.layout import CASE_JSON, read_record
        from regomech.execution.status import case_complete

        cdir = self._case_dir(cid)
        rec = read_record(cdir / CASE_JSON)
        if rec is None:
            return False
        if rec.get("state") == "failed":
            return True  # a deterministic failure is not run again
        return bool(case_complete(cdir, rec))

    def _run_executor(self, fresh: dict[str, Study]) -> tuple[list[str], list[str]]:
        """Run the batch on the executor; return the case ids it ran and the beds it filled.

        ExecutorError when a case is still unfinished after it (running in another process that
        holds its lock, or pending): the loop cannot go on without it."""
        from regomech.execution import local, slurm_submit
        from regomech.execution.layout import CASE_JSON, case_dir, read_record
        from regomech.experiments.fill import fill_key
        from regomech.study.sweep import Case, SweepPlan

        cases = tuple(Case(i, cid, {"loop_case": i}, s, fill_key(s)) for i, (cid, s) in enumerate(fresh.items()))
        plan = SweepPlan(cases[0].study, None, cases, source="regomech loop", parameter_names=())
        ex = self.executor
        if ex.kind == "local":
            slots = max(1, self.jobs // max(min(c.ranks, self.jobs) for c in cases))
            progress = BatchProgress(len(cases), slots, self.log, lambda cid: case_wall_s(self.cache_dir, cid))
            outcome = local.run_local(plan, self.cache_dir, jobs=self.jobs, retry_failed=False, on_event=progress,
                                      plots=False)
        else:
            settings = ex.slurm or SlurmSettings()
            progress = BatchProgress(len(cases), settings.max_parallel or len(cases), self.log,
                                     lambda cid: case_wall_s(self.cache_dir, cid))

            def on_event(event: Any) -> None:
                if event.kind == "slurm":
                    self.log(f"  Slurm job {event.ident} {event.state}: {event.detail}")
                else:
                    progress(event)

            poller = RecordPoller(self.cache_dir, fresh, on_event, poll_s=ex.poll_s, beds=plan.beds())
            if settings.max_parallel is None:  # the slots are the most runs seen running at once
                poller.on_poll = lambda p: setattr(progress, "slots", max(1, p.max_running or len(cases)))
            with poller:
                outcome = slurm_submit.run_slurm(plan, self.cache_dir, settings, retry_failed=False, wait=True,
                                                 poll_s=ex.poll_s, timeout_s=ex.timeout_s, on_event=on_event,
                                                 plots=False)
                self._wait_for_earlier_slurm_tasks(plan, fresh)
        if ex.kind == "local":
            self._wait_for_earlier_slurm_tasks(plan, fresh)
        unfinished = []
        for cid in fresh:
            rec = read_record(case_dir(self.cache_dir, cid) / CASE_JSON) or {}
            if rec.get("state") not in ("done", "failed"):
                why = outcome.skipped.get(cid) or f"state {rec.get('state', 'missing')}"
                unfinished.append(f"{cid} ({why})")
        if unfinished:
            raise ExecutorError(
                f"{len(unfinished)} DEM run(s) of the batch in {self.cache_dir} did not finish: "
                + "; ".join(unfinished[:5]) + ("; ..." if len(unfinished) > 5 else "")
                + ". Let the other process finish (or stop it), then run the loop again with the same --cache "
                "(--resume): finished runs are read back, only these run again")
        return list(outcome.ran), list(outcome.filled)

    def _wait_for_earlier_slurm_tasks(self, plan: Any, fresh: dict[str, Study]) -> None:
        """Runs of the batch still queued in Slurm by an earlier loop on this cache (stopped while it
        waited; the executor left them alone as running elsewhere): wait for their tasks, then record
        what Slurm ended without the case recording it."""
        from regomech.execution import slurm
        from regomech.execution.layout import CASE_JSON, case_dir, read_record
        from regomech.execution.locks import study_lock
        from regomech.execution.slurm_submit import reconcile_slurm

        jobs = set()
        for cid in fresh:
            rec = read_record(case_dir(self.cache_dir, cid) / CASE_JSON) or {}
            if rec.get("state") in ("pending", "running") and rec.get("slurm_job"):
                jobs.add(str(rec["slurm_job"]))
        if not jobs or not slurm.slurm_available():
            return
        self.log(f"  waiting for {len(jobs)} Slurm task(s) an earlier run submitted: {', '.join(sorted(jobs)[:5])}"
                 + (", ..." if len(jobs) > 5 else ""))
        states = slurm.wait(sorted(jobs), poll_s=self.executor.poll_s, timeout_s=self.executor.timeout_s)
        with study_lock(self.cache_dir):
            reconcile_slurm(plan, self.cache_dir, states)

    def _read(self, cid: str, study: Study) -> RunOutput:
        cdir = self._case_dir(cid)
        kind = next(st for st in reversed(study.steps) if st != "fill")  # the test the case runs
        rec_path = cdir / "case.json"
        try:
            rec = json.loads(rec_path.read_text())
        except (OSError, ValueError):
            return RunOutput(cid, {}, {}, "", False, reason=f"no record in {cdir}", run_dir=cdir)
        if rec.get("state") != "done":
            reason = rec.get("reason") or f"case state {rec.get('state')}"
            return RunOutput(cid, {}, {}, "", False, reason=reason, run_dir=cdir)
        exp = experiments.get(kind)
        try:
            if exp.table_file is None:
                raise ValueError(f"experiment {kind!r} declares no table file")
            raw = pd.read_csv(cdir / exp.table_file)
            summary = exp.read_summary(cdir)
        except (OSError, ValueError) as err:
            return RunOutput(cid, {}, {}, "", False, reason=f"outputs of {cdir} unreadable: {err}", run_dir=cdir)
        bed: dict[str, Any] = {}
        fill_rel = (rec.get("outputs") or {}).get("fill")
        if fill_rel:
            try:
                b = json.loads((cdir / fill_rel).read_text())
                bed = {k: b.get(k) for k in ("n_grains", "bulk_density_kgm3", "porosity", "surface_height_m")}
                bed["layers"] = [{k: lay.get(k) for k in ("name", "bulk_density_kgm3", "z_top_m")} for lay in b.get("layers", [])]
            except (OSError, ValueError):
                pass
        return RunOutput(cid, {}, study.model_dump(mode="json"), "", True, run_dir=cdir, summary=summary, bed=bed, raw=raw)


