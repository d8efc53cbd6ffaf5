"""States given next to a curve (regomech.calibration.curve_states), no engine.

The comparison's arithmetic (one more bin per state, in chi2 but not in the error, left alone by
apparatus effects, its model noise from the realisations), and the loop on a stand-in whose runs
report a stated response: a parameter that moves only the static sinkage is not identifiable from
the dig's curve alone and is found once the static sinkage is given next to it. The stand-in
tests the fit and the report, not any physics.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from regomech.calibration.compare import model_frame
from regomech.calibration.curve_states import STATES_ATTR, WithStates
from regomech.calibration.effects import get_effect
from regomech.calibration.evaluator import RunOutput
from regomech.calibration.loop import run_loop
from regomech.calibration.measured import load_measured
from regomech.calibration.points import comparison_for
from regomech.errors import EngineError
from regomech.study.load import read_study_dict
from stand_in import StandIn

REPO = Path(__file__).resolve().parent.parent
BASE_WHEEL = REPO / "studies" / "measured" / "base_wheel.toml"
DT = 0.0025
SETTLE = 0.15


def _torque(friction: float, t: np.ndarray) -> np.ndarray:
    return 0.2 + 0.6 * friction * (1.0 - np.exp(-t / 0.2))


def _sink(friction: float, t: np.ndarray) -> np.ndarray:
    return 0.004 + 0.01 * t * (1.2 - friction)


def _static(rolling: float) -> float:
    return 0.006 - 0.008 * rolling


def _measurement(tmp_path: Path, states: bool) -> Path:
    t = np.arange(0.0, 1.0 + 1e-9, 0.01)
    pd.DataFrame({"time_s": t, "torque_Nm": _torque(0.5, t), "sinkage_m": _sink(0.5, t)}).to_csv(tmp_path / "dig.csv", index=False)
    side = tmp_path / ("with_states.toml" if states else "curve_only.toml")
    text = (f'kind = "wheel"\ndata = "dig.csv"\nspin_start_s = 0.0\nstudy = "{BASE_WHEEL}"\n'
            '[noise]\ntorque_Nm = 0.01\nsinkage_m = 0.0002\n'
            '[free]\n"contact.friction" = [0.3, 0.7]\n"contact.rolling_friction" = [0.05, 0.5]\n'
            '[compare]\nbin_s = 0.1\n[conditions.contact]\nrolling_model = "epsd2"\n')
    if states:
        text += f'[states]\nstatic_sinkage_m = {{ value = {_static(0.3)!r}, sd = 0.0001 }}\n'
    side.write_text(text)
    return side


def _run_output(cid: str, params: dict[str, float], sd: dict[str, Any], role: str, friction: float, rolling: float,
                wiggle: float = 0.0) -> RunOutput:
    t = np.arange(0.0, 1.0 + 1e-9, DT)
    n_settle = int(round(SETTLE / DT))
    time = np.concatenate([np.arange(n_settle) * DT, n_settle * DT + t])
    phase = ["settle"] * n_settle + ["dig"] * len(t)
    torque = np.concatenate([np.zeros(n_settle), _torque(friction, t) + wiggle])
    sink = np.concatenate([np.full(n_settle, _static(rolling)), _sink(friction, t) + wiggle * 1e-3])
    raw = pd.DataFrame({"time_s": time, "phase": phase, "torque_Nm": torque, "sinkage_m": sink, "force_z_N": 5.9})
    summary = {"dt_s": DT, "sinkage_at_spin_start_m": _static(rolling) + wiggle * 1e-3}
    return RunOutput(cid, dict(params), sd, role, True, summary=summary, raw=raw)


def _response(cid: str, params: dict[str, float], sd: dict[str, Any], role: str) -> RunOutput:
    wiggle = 0.004 * ((int(sd["bed"]["seed"]) % 3) - 1)  # the realisations differ a little (model noise)
    return _run_output(cid, params, sd, role, float(sd["contact"]["friction"]), float(sd["contact"]["rolling_friction"]), wiggle)


def test_a_state_is_one_more_bin_in_chi2_but_not_in_the_error(tmp_path: Path) -> None:
    m = load_measured(_measurement(tmp_path, states=True))
    comp = comparison_for(m)
    assert isinstance(comp, WithStates)
    plain = comparison_for(load_measured(_measurement(tmp_path, states=False)))
    assert comp.size == plain.size + 1 and comp.series[-1].channel == "state:static_sinkage_m"
    sd = read_study_dict(BASE_WHEEL)
    run = _run_output("c-1", {}, sd, "reference", 0.5, 0.2)
    frame = model_frame(run, m)
    assert frame.attrs[STATES_ATTR] == {"static_sinkage_m": pytest.approx(_static(0.2))}
    y = comp.bins_of(frame)
    np.testing.assert_allclose(y[:-1], plain.bins_of(model_frame(run, load_measured(_measurement(tmp_path, False)))))
    assert y[-1] == pytest.approx(_static(0.2))
    # chi2 gains exactly ((model - value) / sd)^2; the error (mean NRMSE of the curve) does not move
    z = (_static(0.2) - _static(0.3)) / 1e-4
    assert comp.chi2(y) == pytest.approx(plain.chi2(y[:-1]) + z**2)
    e = comp.errors(y)
    assert e["total"] == pytest.approx(plain.errors(y[:-1])["total"])
    assert e["states"][0]["z"] == pytest.approx(z)
    # an apparatus effect shifts the curve's sinkage, not the static reading
    off = comp.apply_outputs(y, [(get_effect("sinkage_offset"), {"offset_m": 0.001})])
    assert off[-1] == y[-1] and not np.allclose(off[:-1], y[:-1])
    # model noise: 2 x the realisations' variance of the state
    ys = [y, y.copy(), y.copy()]
    ys[1][-1] += 2e-4
    ys[2][-1] -= 2e-4
    comp.set_model_noise(*ys)
    assert comp.model_var[-1] == pytest.approx(2.0 * np.var([0.0, 2e-4, -2e-4], ddof=1))
    # a run that does not report the state is an error naming it
    bad = _run_output("c-2", {}, sd, "reference", 0.5, 0.2)
    bad.summary.pop("sinkage_at_spin_start_m")
    with pytest.raises(EngineError, match="static_sinkage_m"):
        model_frame(bad, m)


def test_a_parameter_only_the_state_sees_is_found_with_the_state(tmp_path: Path) -> None:
    """Rolling friction moves only the static sinkage here: from the curve alone it is not
    identifiable; with the static sinkage next to the curve it is recovered."""
    base = read_study_dict(BASE_WHEEL)
    curve = run_loop(load_measured(_measurement(tmp_path, states=False)), base, tmp_path / "curve",
                     evaluator=StandIn(tmp_path / "c1", _response), max_rounds=0, predict=False)  # type: ignore[arg-type]
    both = run_loop(load_measured(_measurement(tmp_path, states=True)), base, tmp_path / "both",
                    evaluator=StandIn(tmp_path / "c2", _response), max_rounds=0, predict=False)  # type: ignore[arg-type]
    r_curve = curve["free_parameters"]["contact.rolling_friction"]
    r_both = both["free_parameters"]["contact.rolling_friction"]
    assert r_curve.get("identifiable") is False
    assert r_both.get("identifiable", True) is not False
    lo, hi = r_both["interval"]
    assert lo <= 0.3 <= hi and hi - lo < 0.2
    assert both["final"]["states"][0]["state"] == "static_sinkage_m"
    assert abs(both["final"]["states"][0]["z"]) < 2.0
    assert "**States**" in (tmp_path / "both" / "loop" / "report.md").read_text()
    # friction is recovered either way (the curve sees it)
    for s in (curve, both):
        f = s["free_parameters"]["contact.friction"]
        assert f["value"] == pytest.approx(0.5, abs=0.03)


def test_consolidated_void_ratio_is_read_per_confining_pressure() -> None:
    """From a real cell's strength.json (studies/triaxial_jsc1a.toml, LIGGGHTS 3.8.0): each
    pressure's consolidated void ratio, and a pressure the run did not test is an error naming it."""
    import json

    from regomech.calibration.curve_states import MODEL_STATES
    from regomech.calibration.measured_states import ScalarState
    from regomech.io.tables import parse_noise

    summary = json.loads((REPO / "studies" / "reference_results" / "triaxial_jsc1a_strength.json").read_text())
    noise = parse_noise("sd", 0.01)
    read = MODEL_STATES["consolidated_void_ratio"]
    e = [read(summary, ScalarState("consolidated_void_ratio", 0.5, noise, s3)) for s3 in (2500.0, 5000.0, 10000.0, 20000.0)]
    assert e == sorted(e, reverse=True)  # denser under a larger confining stress
    assert e[0] == pytest.approx(summary["tests"][0]["consolidated"]["void_ratio"])
    with pytest.raises(KeyError, match="7000"):
        read(summary, ScalarState("consolidated_void_ratio", 0.5, noise, 7000.0))


def test_the_beds_bulk_density_is_a_state_read_from_the_runs_bed(tmp_path: Path) -> None:
    """``bed_bulk_density_kgm3`` (wheel, slip curve): the model's value is the run's filled bed
    (``RunOutput.bed``, from its bed.json), one more bin in chi2; missing, an error names the state."""
    side = _measurement(tmp_path, states=False)
    side.write_text(side.read_text() + '[states]\nbed_bulk_density_kgm3 = { value = 1660.0, sd = "1%" }\n')
    m = load_measured(side)
    comp = comparison_for(m)
    assert comp.series[-1].channel == "state:bed_bulk_density_kgm3" and comp.sigma2[-1] == pytest.approx(16.6**2)
    sd = read_study_dict(BASE_WHEEL)
    run = _run_output("c-1", {}, sd, "reference", 0.5, 0.2)
    run.bed = {"bulk_density_kgm3": 1610.0, "n_grains": 1500}
    y = comp.bins_of(model_frame(run, m))
    assert y[-1] == pytest.approx(1610.0)
    assert comp.chi2(y) - comp.inner.chi2(y[:-1]) == pytest.approx((50.0 / 16.6) ** 2)
    run.bed = {}
    with pytest.raises(EngineError, match="bed_bulk_density_kgm3"):
        model_frame(run, m)


def test_a_states_gain_counts_as_structure_in_the_signature(tmp_path: Path) -> None:
    """A scalar state has no axis to take a level along: a candidate that moves only the state gains
    structure, never level, and the split stays exact."""
    from regomech.calibration.signature import signature

    side = _measurement(tmp_path, states=False)
    side.write_text(side.read_text() + '[states]\nbed_bulk_density_kgm3 = { value = 1660.0, sd = 10.0 }\n')
    comp = comparison_for(load_measured(side))
    y_cur = comp.meas.copy()
    y_cur[-1] = 1600.0  # the model's bed 6 sigma too loose; the curves fit
    y_new = y_cur.copy()
    y_new[-1] = 1655.0  # a denser pour
    s = signature(comp, y_cur, y_new, 1)
    assert s["gain_total"] == pytest.approx(36.0 - 0.25, rel=1e-9)
    assert s["gain_level"] == pytest.approx(0.0, abs=1e-9) and s["gain_structured"] == pytest.approx(s["gain_total"])
    assert s["structured"] and "state:bed_bulk_density_kgm3" not in s["levels"]
