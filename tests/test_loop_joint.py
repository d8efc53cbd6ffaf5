"""Several measurements, one model (regomech.calibration.joint), with recorded model outputs (no engine).

Two slip-curve measurements of one soil (the reference curve's 0 and 30 degree points, made at
contact friction TRUE_FRICTION by the stand-in of tests/test_loop_slip.py) share the friction;
each brings its own base study (a sidecar ``study`` key, or ``--study``).
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pandas as pd
import pytest

from regomech.calibration.joint import LEG_SEP, Leg, select_candidates
from regomech.calibration.effects import get_effect
from regomech.calibration.loop import load_inputs, run_loop
from regomech.calibration.measured import load_measured
from regomech.calibration.points import comparison_for
from regomech.errors import ConfigError

from test_loop_slip import CURVE, DP_PER_FRICTION, STUDY, TRUE_FRICTION, RecordedEvaluator

REPO = Path(__file__).resolve().parent.parent


def _curve(tmp: Path, name: str, beta: float, free: str, study: str | None, max_slip: float = 1.0) -> Path:
    ref = pd.read_csv(CURVE)
    cols = ["slip", "slip_angle_deg", "drawbar_pull_N", "drawbar_pull_N_se", "sinkage_m", "sinkage_m_se"]
    data = ref.loc[(ref["slip_angle_deg"] == beta) & (ref["slip"] <= max_slip), cols].copy()
    data["drawbar_pull_N"] += DP_PER_FRICTION * (TRUE_FRICTION - 0.5)
    data.to_csv(tmp / f"{name}.csv", index=False)
    key = f'study = "{study}"\n' if study else ""
    (tmp / f"{name}.toml").write_text(f'kind = "slip_curve"\ndata = "{name}.csv"\n{key}[free]\n"contact.friction" = {free}\n'
                                      "[noise]\ndrawbar_pull_N = 0.3\n")
    return tmp / f"{name}.toml"


@pytest.fixture()
def pair(tmp_path: Path) -> list[Path]:
    shutil.copy(STUDY, tmp_path / "bed.toml")
    return [_curve(tmp_path, "straight", 0.0, "[0.3, 0.8]", None), _curve(tmp_path, "yawed", 30.0, "[0.4, 0.9]", "bed.toml", max_slip=0.2)]


def test_joint_loop_shares_the_soil_and_reports_each_measurement(pair: list[Path], tmp_path: Path) -> None:
    ms, bases, sources = load_inputs(pair, STUDY)
    assert sources == [str(STUDY), str(tmp_path / "bed.toml")]
    ev = RecordedEvaluator(tmp_path / "cache")
    s = run_loop(ms, bases, tmp_path / "out", evaluator=ev, candidates=[], study_source=sources)  # type: ignore[arg-type]
    # one shared friction, within both measurements' bounds
    fr = s["free_parameters"]["contact.friction"]
    assert fr["bounds"] == [0.4, 0.8] and fr["value"] == pytest.approx(TRUE_FRICTION, abs=0.03)
    # joint likelihood: 5 + 3 points x 2 channels; BIC with the total number of bins
    assert s["comparison"]["bins"] == 16
    assert s["final"]["bic"] == pytest.approx(s["final"]["chi2"] + s["final"]["k"] * math.log(16))
    # each measurement's error before and after, and who constrained the friction
    rows = {r["name"]: r for r in s["measurements"]}
    assert set(rows) == {"straight", "yawed"} and rows["yawed"]["study"] == "../../bed.toml"
    assert all(r["error_after"] < 0.01 for r in rows.values())
    share = s["constrained_by"]["contact.friction"]
    assert sum(share.values()) == pytest.approx(1.0) and share["straight"] > share["yawed"] > 0
    report = (tmp_path / "out" / "loop" / "report.md").read_text()
    assert "| straight" in report and "Fisher information" in report
    assert (tmp_path / "out" / "loop" / "fit_before_after_yawed.png").is_file()
    # the first batch ran both measurements' points (8 per evaluation)
    assert len([sd for sd in ev.batches[0] if sd["contact"]["friction"] == 0.6 and sd["bed"]["seed"] == 1401]) == 8


def test_single_measurement_keeps_its_summary(pair: list[Path], tmp_path: Path) -> None:
    m = load_measured(pair[0])
    s = run_loop(m, load_inputs([pair[0]], STUDY)[1][0], tmp_path / "o", evaluator=RecordedEvaluator(tmp_path / "c"),  # type: ignore[arg-type]
                 candidates=[], predict=False)
    assert s["constrained_by"] == {} and len(s["measurements"]) == 1 and s["comparison"]["bins"] == 10
    assert "contact.friction" in s["uncertainties"] and "constrained_by" not in s["uncertainties"]["contact.friction"]


def test_apparatus_effects_belong_to_one_measurement(tmp_path: Path) -> None:
    src = (REPO / "studies" / "measured" / "wheel_rig_torque.toml").read_text()
    legs = []
    for name in ("rig_a", "rig_b"):
        text = src.replace('data = "wheel_rig_torque.csv"', f'data = "{REPO / "studies" / "measured" / "wheel_rig_torque.csv"}"')
        (tmp_path / f"{name}.toml").write_text(text.replace('name = "wheel_rig_torque"', f'name = "{name}"'))
        m = load_measured(tmp_path / f"{name}.toml")
        legs.append(Leg(m, {}, {}, comparison_for(m)))
    cands, _ = select_candidates(legs, [get_effect("rig_friction_torque"), get_effect("rolling_resistance")])
    names = [e.name for e in cands]
    assert names == [f"rig_friction_torque{LEG_SEP}rig_a", f"rig_friction_torque{LEG_SEP}rig_b", "rolling_resistance"]


def test_joint_inputs_refused_early(pair: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from regomech.cli.main import main

    with pytest.raises(ConfigError, match="no base study"):
        load_inputs([pair[0]], None)
    # a rig field free in two measurements is refused (it belongs to one rig)
    for p in pair:
        p.write_text(p.read_text() + '"testbed.carriage_speed_ms" = [0.05, 0.1]\n')
    rc = main(["loop", "--measured", str(pair[0]), "--measured", str(pair[1]), "--study", str(STUDY),
               "--out", str(tmp_path / "o"), "--dry-run"])
    assert rc != 0 and "testbed.carriage_speed_ms" in capsys.readouterr().err


def test_cli_dry_run_of_two_measurements(pair: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from regomech.cli.main import main

    rc = main(["loop", "--measured", str(pair[0]), "--measured", str(pair[1]), "--study", str(STUDY),
               "--out", str(tmp_path / "o"), "--dry-run", "--candidates", "rolling_resistance"])
    out = capsys.readouterr().out
    assert rc == 0 and "contact.friction [0.4, 0.8] shared" in out and "<yawed>" in out and "<straight>" in out
    assert not (tmp_path / "o").exists()
    json.dumps(out)


def test_a_shared_soil_effect_leaves_a_measurement_that_fixes_its_field(pair: list[Path]) -> None:
    """bed_compaction is shared, but the yawed measurement declares its bed's pouring friction: the
    effect changes only the straight measurement's study."""
    from typing import cast

    from regomech.calibration.evaluator import Evaluator
    from regomech.calibration.loop import LoopRun

    pair[1].write_text(pair[1].read_text() + "[conditions.bed]\nfill_friction = 2.0\n")
    ms, bases, _ = load_inputs(pair, STUDY)
    lp = LoopRun(ms, bases, cast(Evaluator, None), ["bed_compaction"], lambda msg: None, 1, False)
    assert [e.name for e in lp.cands] == ["bed_compaction"] and lp.acts_on["bed_compaction"] == [0]
    p = {"contact.friction": 0.6, "bed_compaction:pour_friction": 0.5}
    assert lp.study_for(p, leg=0)["bed"]["fill_friction"] == 0.5
    assert lp.study_for(p, leg=1)["bed"]["fill_friction"] == 2.0


def test_offsets_on_either_measurement_are_confounded(pair: list[Path], tmp_path: Path) -> None:
    """A drawbar-pull offset in the straight measurement only: with the shared friction free, an offset
    of the straight rig, or a higher friction plus an offset of the yawed rig, fit alike (the stand-in
    model moves drawbar pull uniformly with friction). The loop says confounded and adds neither."""
    df = pd.read_csv(tmp_path / "straight.csv")
    df["drawbar_pull_N"] += 3.0
    df.to_csv(tmp_path / "straight.csv", index=False)
    ms, bases, sources = load_inputs(pair, STUDY)
    s = run_loop(ms, bases, tmp_path / "out", evaluator=RecordedEvaluator(tmp_path / "c"),  # type: ignore[arg-type]
                 candidates=["drawbar_pull_offset"], study_source=sources)
    (c,) = s["confounded"]
    # both named (in the order of their BIC, which the recorded reference curve decides)
    assert sorted(c["effects"]) == ["drawbar_pull_offset@straight", "drawbar_pull_offset@yawed"]
    assert s["effects_added"] == [] and "no measurement kind separates them" in c["message"]
