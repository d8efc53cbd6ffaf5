"""DEM evaluations of the loop: each run is a case of the executor, cached by the hash of its study."""
from __future__ import annotations

import copy
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from regomech.experiments import registry as experiments
from regomech.study.models import Study
from regomech.study.load import study_from_dict
from regomech.errors import ConfigError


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
    out as a sweep's study directory)."""

    backend = "executor"

    def __init__(self, cache_dir: Path, jobs: int | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        self.cache_dir = Path(cache_dir).absolute()
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        if jobs is None:
            from regomech.execution.local import available_cores

            jobs = max(1, min(2, available_cores()))
        self.jobs = int(jobs)
        self.log = log or (lambda msg: None)
        self.executed = 0
        self.cached = 0
        self.failed = 0
        self.batches = 0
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
                self.log(f"  DEM batch {self.batches}: {len(fresh)} run(s) on {self.jobs} job(s)"
                         + (f", {n_cached} from the cache" if n_cached else ""))
                t0 = time.monotonic()
                self._run_executor(fresh)
                self.executed += len(fresh)
                self.log(f"  DEM batch {self.batches} done in {time.monotonic() - t0:.0f} s")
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
        return {"dem_runs": self.executed, "cached": self.cached, "failed": self.failed, "batches": self.batches}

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

    def _run_executor(self, fresh: dict[str, Study]) -> None:
        from regomech.execution import local
        from regomech.experiments.fill import fill_key
        from regomech.study.sweep import Case, SweepPlan

        cases = tuple(Case(i, cid, {"loop_case": i}, s, fill_key(s)) for i, (cid, s) in enumerate(fresh.items()))
        plan = SweepPlan(cases[0].study, None, cases, source="regomech loop", parameter_names=())
        local.run_local(plan, self.cache_dir, jobs=self.jobs, retry_failed=False)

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


