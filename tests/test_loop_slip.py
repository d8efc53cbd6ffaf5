"""The loop on a slip curve, with recorded model outputs (no engine).

The model's points are the reference testbed sweep's steady values
(studies/reference_results/single_wheel_testbed_slip_curve.csv, what collect wrote from the
real runs' steady.json), moved linearly with contact.friction: a stand-in for the DEM whose
calibrated friction is known.
"""
from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from regomech.calibration.evaluator import RunOutput
from regomech.calibration.loop import run_loop
from regomech.calibration.plan import plan_loop
from regomech.calibration.measured import load_measured
from regomech.experiments.fill import fill_key
from regomech.study.load import read_study_dict, study_from_dict

REPO = Path(__file__).resolve().parent.parent
#: a slip curve a real testbed sweep produced (the reference study's 0.15 m run, commit 5cbdd61), kept
#: as a recorded fixture so these engine-free loop tests do not move when the reference is rerun
CURVE = REPO / "tests" / "fixtures" / "measured" / "recorded_slip_curve.csv"
STUDY = REPO / "studies" / "single_wheel_testbed.toml"
CHANNELS = ("drawbar_pull_N", "side_force_N", "normal_load_N", "torque_Nm", "sinkage_m")
DP_PER_FRICTION = 20.0  # N of drawbar pull per unit of contact.friction (the stand-in model)
TRUE_FRICTION = 0.62


class RecordedEvaluator:
    """Serves testbed cases from the recorded slip curve; records each batch's studies."""

    backend = "recorded"
    jobs = 1

    def __init__(self, cache_dir: Path) -> None:
        self.cache_dir = cache_dir
        self.ref = pd.read_csv(CURVE)
        self.batches: list[list[dict[str, Any]]] = []
        self.executed = 0

    @property
    def counts(self) -> dict[str, int]:
        return {"dem_runs": self.executed, "cached": 0, "failed": 0, "batches": len(self.batches)}

    def evaluate(self, requests: Sequence[tuple[dict[str, float], dict[str, Any], str]]) -> list[RunOutput]:
        self.batches.append([copy.deepcopy(sd) for _, sd, _ in requests])
        out = []
        for params, sd, role in requests:
            tb = sd["testbed"]
            row = self.ref[(self.ref["slip"] == tb["slip"]) & (self.ref["slip_angle_deg"] == tb["slip_angle_deg"])].iloc[0]
            mu = float(sd["contact"]["friction"])
            seed_shift = 0.05 * (int(sd["bed"]["seed"]) - 1401)
            summary: dict[str, Any] = {"steady": bool(row["steady"])}
            for c in CHANNELS:
                summary[c] = float(row[c]) + (DP_PER_FRICTION * (mu - 0.5) + seed_shift if c == "drawbar_pull_N" else 0.0)
                summary[c + "_se"] = float(row[c + "_se"])
            cid = "c-" + hashlib.sha256(json.dumps(sd, sort_keys=True).encode()).hexdigest()[:12]
            self.executed += 1
            out.append(RunOutput(cid, dict(params), sd, role, True, summary=summary, bed={"n_grains": 6400}))
        return out


@pytest.fixture()
def slip_measurement(tmp_path: Path) -> Path:
    """The reference curve as a measurement made at friction TRUE_FRICTION, plus a point above the slip cap."""
    ref = pd.read_csv(CURVE)
    data = ref[["slip", "slip_angle_deg", "drawbar_pull_N", "drawbar_pull_N_se", "sinkage_m", "sinkage_m_se"]].copy()
    data["drawbar_pull_N"] += DP_PER_FRICTION * (TRUE_FRICTION - 0.5)
    extra = data.iloc[[0]].assign(slip=0.97)
    pd.concat([data, extra]).to_csv(tmp_path / "curve.csv", index=False)
    (tmp_path / "curve.toml").write_text(
        'kind = "slip_curve"\ndata = "curve.csv"\n[free]\n"contact.friction" = [0.3, 0.8]\n'
        '[noise]\ndrawbar_pull_N = 0.3\n')
    return tmp_path / "curve.toml"


def test_slip_curve_loop_calibrates_per_point(slip_measurement: Path, tmp_path: Path) -> None:
    m = load_measured(slip_measurement)
    ev = RecordedEvaluator(tmp_path / "cache")
    out = tmp_path / "out"
    s = run_loop(m, read_study_dict(STUDY), out, evaluator=ev, predict=False, study_source=str(STUDY),
                 candidates=[])  # type: ignore[arg-type]
    # one testbed case per runnable point, each evaluation's points on one bed
    first = ev.batches[0]
    assert all(sd["steps"] == ["fill", "testbed"] for sd in first)
    ref_points = [sd for sd in first if sd["contact"]["friction"] == 0.55 and sd["bed"]["seed"] == 1401]
    n = len(pd.read_csv(CURVE))
    assert len(ref_points) == n and max(sd["testbed"]["slip"] for sd in ref_points) == 0.75
    assert len({fill_key(study_from_dict(copy.deepcopy(sd))) for sd in ref_points}) == 1
    # the point above the cap is skipped and said so
    assert [p["slip"] for p in s["skipped_points"]] == [0.97] and "cap" in s["skipped_points"][0]["reason"]
    # only the channels present are compared, per point: n points x 2 channels
    assert s["comparison"]["bins"] == 2 * n and set(s["channels_after"]) == {"drawbar_pull_N", "sinkage_m"}
    assert s["free_parameters"]["contact.friction"]["value"] == pytest.approx(TRUE_FRICTION, abs=0.03)
    assert s["final_error"] < 0.01  # the stand-in is linear in friction: the calibrated model meets the data
    ref = next(r for r in s["runs"] if r["role"] == "reference")
    assert ref["params"] == {"contact.friction": 0.55}
    # the model's steady se enters the variance
    assert "steady-state" in s["model_noise"]["method"]
    # unsteady model points are listed, not silently used
    unsteady = {(u["slip"], u["slip_angle_deg"]) for u in s["unsteady_model_points"]}
    ref_curve = pd.read_csv(CURVE)
    expect = {(float(r.slip), float(r.slip_angle_deg)) for r in ref_curve.itertuples() if not bool(r.steady)}
    assert expect and unsteady == expect
    report = (out / "loop" / "report.md").read_text()
    assert "not steady" in report and "Point skipped" in report
    # relative paths only
    def strings(x: Any) -> list[str]:
        if isinstance(x, dict):
            return [v for k in x for v in strings(k) + strings(x[k])]
        if isinstance(x, list):
            return [v for i in x for v in strings(i)]
        return [x] if isinstance(x, str) else []

    summary = json.loads((out / "loop" / "summary.json").read_text())
    assert not [t for t in strings(summary) if t.startswith("/")]
    assert str(tmp_path) not in report and "`/" not in report
    assert summary["measured"]["sidecar"] == "../../curve.toml" and summary["cache"] == "../../cache"


def test_slip_curve_dry_run_lists_each_point(slip_measurement: Path) -> None:
    plan = plan_loop(load_measured(slip_measurement), read_study_dict(STUDY), model_noise=False)
    assert plan["kind"] == "slip_curve"
    # an effect acting on a channel the curve lacks (torque) is not a candidate, and says why
    assert "rig_friction_torque" not in plan["candidates"]
    ref = [r for r in plan["runs"] if r["role"] == "reference"]
    n = len(pd.read_csv(CURVE))
    assert len(ref) == n and {r["point"]["slip_angle_deg"] for r in ref} == {0.0, 30.0}
    assert len([r for r in plan["runs"] if r["role"] == "baseline-design"]) == n * 2
    assert len(plan["runs"]) % n == 0 and plan["skipped_points"][0]["slip"] == 0.97


def test_cli_dry_run_on_a_slip_curve(slip_measurement: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from regomech.cli.main import main

    rc = main(["loop", str(slip_measurement), "--study", str(STUDY), "--out", str(tmp_path / "o"), "--dry-run",
               "--candidates", "rolling_resistance"])
    out = capsys.readouterr().out
    assert rc == 0 and "point skipped: slip 0.97" in out and "[slip 0.75, slip angle 0 deg]" in out
    assert not (tmp_path / "o").exists()


def test_a_flat_parameter_is_not_identifiable(slip_measurement: Path, tmp_path: Path) -> None:
    """contact.restitution does not move the stand-in model: its profile is flat, so it is reported
    'not identifiable from this data' with its range and no sigma; the friction keeps its sigma."""
    slip_measurement.write_text(slip_measurement.read_text().replace(
        '[free]\n"contact.friction" = [0.3, 0.8]\n', '[free]\n"contact.friction" = [0.3, 0.8]\n"contact.restitution" = [0.2, 0.5]\n'))
    m = load_measured(slip_measurement)
    s = run_loop(m, read_study_dict(STUDY), tmp_path / "out", evaluator=RecordedEvaluator(tmp_path / "c"),  # type: ignore[arg-type]
                 predict=False, candidates=[])
    rest = s["free_parameters"]["contact.restitution"]
    assert rest["identifiable"] is False and rest["sigma"] is None and rest["range"] == [0.2, 0.5]
    assert "not identifiable from this data" in rest["note"]
    fr = s["free_parameters"]["contact.friction"]
    assert fr["identifiable"] is True and fr["sigma"] is not None and fr["sigma"] > 0
    lo, hi = fr["profile_interval"]
    assert lo <= fr["value"] <= hi
    report = (tmp_path / "out" / "loop" / "report.md").read_text()
    assert "not identifiable from this data (could be anywhere in [0.2, 0.5])" in report
    assert "| contact.restitution |" in report and "±" not in report


def test_declared_dig_longer_than_the_compared_window_is_a_note(tmp_path: Path) -> None:
    """A declared wheel.dig_s that outlasts compare.t_max_s is said (plan and loop), not silent."""
    from regomech.calibration.model import model_notes

    src = REPO / "studies" / "measured" / "wheel_rig_torque.toml"
    text = src.read_text().replace('data = "wheel_rig_torque.csv"', f'data = "{src.with_suffix(".csv")}"')
    text = text.replace("[compare]\n", "[compare]\nt_max_s = 0.5\n", 1)
    text = text.replace("[conditions.wheel]\n", "[conditions.wheel]\ndig_s = 1.5\n", 1)
    (tmp_path / "w.toml").write_text(text)
    m = load_measured(tmp_path / "w.toml")
    (note,) = model_notes(m)
    assert "dig_s = 1.5 s is longer than compare.t_max_s = 0.5 s" in note
    plan = plan_loop(m, read_study_dict(REPO / "studies" / "measured" / "base_wheel.toml"), candidates=[], model_noise=False)
    assert plan["notes"] == [note]
