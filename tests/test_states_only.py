"""A measurement that is [states] alone (regomech.calibration.states_only), no engine.

Reading and validation of such sidecars; the comparison against a recorded core's strength.json
(a real LIGGGHTS run of studies/triaxial_core.toml); and the loop's arithmetic on it -- a ridge
for two free parameters and one number -- with a stand-in evaluator whose runs report a stated
linear response (a test of the fit and the report, not of any physics).
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from regomech.calibration.compare import model_frame
from regomech.calibration.evaluator import RunOutput
from regomech.calibration.loop import run_loop
from regomech.calibration.measured import load_measured
from regomech.calibration.model import model_study_dict
from regomech.calibration.points import comparison_for
from regomech.calibration.states_only import StateComparison
from regomech.errors import ConfigError, EngineError
from regomech.study.load import read_study_dict
from stand_in import StandIn

REPO = Path(__file__).resolve().parent.parent
KNUTH = REPO / "studies" / "measured" / "knuth2012_phi.toml"
CORE = json.loads((REPO / "tests" / "fixtures" / "measured" / "core_strength.json").read_text())
BASE = 'kind = "triaxial"\nstudy = "{study}"\n'


def _side(tmp_path: Path, body: str, kind: str = "triaxial") -> Path:
    p = tmp_path / "m.toml"
    p.write_text(f'kind = "{kind}"\n' + body)
    return p


def test_the_knuth_sidecar_is_a_published_number_without_a_curve() -> None:
    m = load_measured(KNUTH)
    assert m.states_only and m.kind == "triaxial"
    assert m.channels == ("friction_angle_peak_deg",)
    (st,) = m.states
    assert (st.value, st.sigma) == (37.5, 0.5)
    assert m.noise == {"friction_angle_peak_deg": 0.5}
    assert set(m.free) == {"contact.friction", "contact.rolling_friction"}
    assert m.study_path == (REPO / "studies" / "triaxial_core.toml").resolve()
    # the model is the cored study as it is: its own strains and pressures, fill + triaxial
    base = read_study_dict(m.study_path)
    d = model_study_dict(base, m)
    assert d["steps"] == ["fill", "triaxial"]
    assert d["triaxial"] == base["triaxial"]


@pytest.mark.parametrize(("body", "kind", "needle"), [
    ("", "triaxial", "no data = \"...\" and no [states]"),
    ("[states]\nfriction_angle_peak_deg = { value = 37.5, sd = 0.5 }\n", "wheel", "needs a data file"),
    ("[states]\nfriction_angle_peak_deg = { value = 95.0, sd = 0.5 }\n", "triaxial",
     "states.friction_angle_peak_deg.value = 95 is outside the allowed range [1, 80]"),
    ("[states]\nfriction_angle_peak_deg = { value = 37.5, sd = -0.5 }\n", "triaxial", "friction_angle_peak_deg.sd"),
    ("[states]\nfriction_angle_peak_deg = { value = 37.5 }\n", "triaxial", "must be { value = ..., sd = ... }"),
    ("[states]\nbulk_density_kgm3 = { value = 1.66, sd = 0.02 }\n", "triaxial",
     "bulk_density_kgm3.value = 1.66 is outside the allowed range [100, 5000]"),
    ("[states]\nfriction_angle_peak = { value = 37.5, sd = 0.5 }\n", "triaxial",
     "allowed: consolidated_void_ratio, friction_angle_peak_deg"),
    ('[noise]\nfriction_angle_peak_deg = 0.5\n[states]\nfriction_angle_peak_deg = { value = 37.5, sd = 0.5 }\n', "triaxial",
     "has no channel; give each state's sd in [states]"),
    ('[conditions.triaxial]\nconfining_pressures_Pa = [5000.0]\n[states.consolidated_void_ratio]\n'
     '"5000" = { value = 0.7, sd = 0.01 }\n', "triaxial", "not comparable without curves"),
    ('[compare]\nchannels = ["deviator_stress_Pa"]\n[states]\nfriction_angle_peak_deg = { value = 37.5, sd = 0.5 }\n',
     "triaxial", "compare.channels names 'deviator_stress_Pa', which is none of the [states]"),
])
def test_bad_states_only_sidecars_are_refused_naming_the_field(tmp_path: Path, body: str, kind: str, needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_measured(_side(tmp_path, body, kind))
    assert needle in str(err.value)


def test_a_recorded_core_is_compared_on_its_peak_angle_and_density(tmp_path: Path) -> None:
    p = _side(tmp_path, "[states]\nfriction_angle_peak_deg = { value = 37.5, sd = 0.5 }\n"
                        "bulk_density_kgm3 = { value = 1660.0, sd = \"1%\" }\n")
    m = load_measured(p)
    comp = comparison_for(m)
    assert isinstance(comp, StateComparison) and comp.size == 2
    run = RunOutput("c-core", {}, {}, "reference", True, summary=CORE, raw=None)
    with pytest.raises(EngineError):  # no output at all: as for curves
        model_frame(run, m)
    run.raw = pd.DataFrame()  # the curves are there, but a states-only comparison reads the summary
    y = comp.bins_of(model_frame(run, m))
    assert y.tolist() == [CORE["friction_angle_peak_deg"], CORE["core"]["core_bulk_density_kgm3"]]
    want = ((y[0] - 37.5) / 0.5) ** 2 + ((y[1] - 1660.0) / 16.6) ** 2
    assert math.isclose(comp.chi2(y), want, rel_tol=1e-12)
    err = comp.errors(y)
    assert math.isclose(err["channels"]["friction_angle_peak_deg"], abs(y[0] - 37.5) / 0.5, rel_tol=1e-12)
    # a poured cell has no bed density to compare
    poured = RunOutput("c-poured", {}, {}, "reference", True, summary={k: v for k, v in CORE.items() if k != "core"},
                       raw=run.raw)
    with pytest.raises(EngineError, match="not a core"):
        model_frame(poured, m)


# ---------------------------------------------------------------- the loop's arithmetic on one number
def _phi(p: dict[str, Any]) -> float:
    """The stand-in response: linear in both frictions (a stated test input, not a DEM result)."""
    return 20.0 + 10.0 * float(p["contact"]["friction"]) + 30.0 * float(p["contact"]["rolling_friction"])


def _response(cid: str, params: dict[str, float], sd: dict[str, Any], role: str) -> RunOutput:
    seed = int(sd["bed"]["seed"])
    summary = {"friction_angle_peak_deg": _phi(sd) + (0.3 if seed % 2 else 0.0)}  # replicate: 0.3 deg apart
    return RunOutput(cid, params, sd, role, True, summary=summary, raw=pd.DataFrame({"x": [0.0]}))


def test_one_number_and_two_free_parameters_give_a_ridge_not_a_small_sigma(tmp_path: Path) -> None:
    m = load_measured(KNUTH)
    base = read_study_dict(m.study_path)  # type: ignore[arg-type]
    ev = StandIn(tmp_path, _response)
    s = run_loop(m, base, tmp_path, evaluator=ev, max_rounds=0, predict=False)  # type: ignore[arg-type]
    r = s["ridge"]
    assert r is not None and r["identifiable"] is False and "not jointly identifiable" in r["note"]
    sigma = r["sigma"]["friction_angle_peak_deg"]
    assert sigma > 0.5  # the declared sd and the replicate's model noise
    band = [row for row in r["band"] if "lo" in row]
    assert len(band) >= 10
    for row in band:  # on the ridge: the stand-in's phi within one sigma of 37.5 at both ends of the band
        f = row["contact.friction"]
        for roll in (row["lo"], row["hi"]):
            assert abs(20.0 + 10.0 * f + 30.0 * roll - 37.5) <= sigma * (1 + 1e-6) + 30.0 * 0.6 / 40
        assert row["lo"] <= row["best"] <= row["hi"]
    # rolling falls as friction rises along the ridge
    assert band[0]["best"] > band[-1]["best"]
    for k in ("contact.friction", "contact.rolling_friction"):
        v = s["free_parameters"][k]
        assert v["identifiable"] is False and v["sigma"] is None
    report = (tmp_path / "loop" / "report.md").read_text()
    assert "**Ridge.**" in report and "not identifiable from this data" in report
    assert np.isfinite(s["final_error"])
