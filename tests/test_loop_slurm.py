"""A loop batch through Slurm gives what the local executor gives (real engine, one-node cluster).

Two runs of the tiny triaxial loop's first batch (the reference and one rolling-resistance design
run of triax_plain on base_triaxial.toml), each through ``LoopExecutor("local")`` and through
``LoopExecutor("slurm")`` into separate caches: the same case ids, the same curves, the same error
against the measurement; the Slurm batch logs a progress line per run and is charged core-hours.
Skips without Slurm (``.ci/slurm_up.sh`` as root starts the cluster) or without LIGGGHTS.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, cast

import numpy as np
import pandas as pd
import pytest

from regomech.calibration.evaluator import Evaluator, LoopExecutor
from regomech.calibration.loop import LoopRun
from regomech.calibration.measured import load_measured
from regomech.execution.slurm import slurm_available
from regomech.execution.slurm_submit import SlurmSettings
from regomech.study.load import read_study_dict

REPO = Path(__file__).resolve().parent.parent
MEASURED = REPO / "studies" / "measured"


@pytest.fixture(scope="module")
def cluster() -> None:
    """Skip unless a Slurm node is up (the conftest marks tests using this fixture ``slurm``)."""
    if not slurm_available():
        pytest.skip("no Slurm cluster: sinfo is missing or shows no idle/mixed node "
                    "(run .ci/slurm_up.sh as root to start the local one-node cluster)")


def _requests() -> tuple[list[tuple[dict[str, float], dict[str, Any], str]], Any]:
    m = load_measured(MEASURED / "triax_plain.toml")
    lp = LoopRun([m], [read_study_dict(MEASURED / "base_triaxial.toml")], cast(Evaluator, None),
                 ["rolling_resistance"], lambda msg: None, 1, True)
    reqs, _ = lp.batch1_requests(lp.reference_params())
    picked = [next(r for r in reqs if r[1] == "reference"), next(r for r in reqs if r[1].startswith("design:"))]
    out = []
    for params, role in picked:
        dem_params, legs = lp.cases(params, role)
        out.append((dem_params, legs[0][0], role))
    return out, lp


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_slurm_batch_matches_the_local_one(cluster: None, engine: Any, tmp_path: Path) -> None:
    reqs, lp = _requests()
    t0 = time.monotonic()
    local = Evaluator(tmp_path / "local", executor=LoopExecutor("local", jobs=2)).evaluate(reqs)
    t_local = time.monotonic() - t0
    lines: list[str] = []
    ev = Evaluator(tmp_path / "slurm", log=lines.append,
                   executor=LoopExecutor("slurm", slurm=SlurmSettings(time_limit="00:15:00"), poll_s=1.0,
                                         timeout_s=800.0))
    t0 = time.monotonic()
    slurm = ev.evaluate(reqs)
    t_slurm = time.monotonic() - t0
    print(f"local batch {t_local:.0f} s, Slurm batch {t_slurm:.0f} s\n" + "\n".join(lines))

    assert all(o.ok for o in local), [o.reason for o in local]
    assert all(o.ok for o in slurm), [o.reason for o in slurm]
    assert [o.case_id for o in slurm] == [o.case_id for o in local]
    for a, b in zip(local, slurm):
        assert a.raw is not None and b.raw is not None
        pd.testing.assert_frame_equal(a.raw, b.raw)  # the same engine on the same inputs: the same curves
        assert (b.run_dir / ".." / ".." / "slurm").resolve().is_dir()  # it did go through Slurm
        ea, eb = lp.comp.errors(lp.bins(a)), lp.comp.errors(lp.bins(b))  # the error against the measurement
        assert np.isfinite(ea["total"]) and eb["total"] == pytest.approx(ea["total"], rel=1e-12)
    assert list(Path(tmp_path / "slurm" / "slurm").glob("*/submission.json"))
    assert not (tmp_path / "local" / "slurm").exists()
    # the loop's runs are made without plots, through either executor; their results are all there
    for where in ("local", "slurm"):
        for o in (local if where == "local" else slurm):
            cdir = tmp_path / where / "cases" / o.case_id
            assert (cdir / "triaxial" / "curves.csv").is_file() and next(cdir.rglob("*.png"), None) is None
    tasks = [t.read_text() for t in (tmp_path / "slurm" / "slurm").glob("*/cases-*.txt")]
    assert tasks and all(line.endswith("--no-plots") for t in tasks for line in t.splitlines() if " case " in line)
    # one progress line per run, the first with an ETA, and each run's core-hours under its role
    runs = [ln for ln in lines if ln.startswith("  run ")]
    assert len(runs) == 2 and runs[0].startswith("  run 1/2 done (c-") and "batch ETA" in runs[0]
    assert any(ln.startswith("  Slurm job ") and "submitted" in ln for ln in lines)
    by = ev.core_hours_by_effect()
    assert set(by) == {"baseline", "rolling_resistance"}
    assert all(g["runs"] == 1 and g["fills"] == 1 and g["core_hours"] > 0 for g in by.values())
    assert ev.cost["executor"] == "slurm"


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_slurm_resume_waits_for_the_tasks_a_stopped_loop_left_queued(cluster: None, engine: Any, tmp_path: Path) -> None:
    """A loop stopped while it waited on Slurm leaves its tasks queued; the rerun on the same cache
    submits nothing new, waits for them and reads their runs."""
    import copy

    from regomech.execution.slurm_submit import submit_slurm
    from regomech.experiments.fill import fill_key
    from regomech.study.load import study_from_dict
    from regomech.study.sweep import Case, SweepPlan, case_id

    reqs, _ = _requests()
    studies = [study_from_dict(copy.deepcopy(sd), source="test") for _p, sd, _r in reqs]
    cases = tuple(Case(i, case_id(s), {"loop_case": i}, s, fill_key(s)) for i, s in enumerate(studies))
    cache = tmp_path / "cache"
    settings = SlurmSettings(time_limit="00:15:00")
    first = submit_slurm(SweepPlan(cases[0].study, None, cases, source="regomech loop", parameter_names=()),
                         cache.absolute(), settings)  # what the stopped loop had submitted
    assert first.job_ids and sorted(first.ran) == sorted(c.case_id for c in cases)
    lines: list[str] = []
    ev = Evaluator(cache, log=lines.append, executor=LoopExecutor("slurm", slurm=settings, poll_s=1.0, timeout_s=800.0))
    t0 = time.monotonic()
    out = ev.evaluate(reqs)
    print(f"resumed Slurm batch {time.monotonic() - t0:.0f} s\n" + "\n".join(lines))
    assert all(o.ok for o in out), [o.reason for o in out]
    assert [o.case_id for o in out] == [c.case_id for c in cases]
    assert any("waiting for 2 Slurm task(s) an earlier run submitted" in ln for ln in lines)
    assert [p.name for p in sorted((cache / "slurm").iterdir())] == ["001"]  # nothing submitted again
    assert not any(ln.startswith("  Slurm job ") for ln in lines)  # no "Slurm job N submitted" line
