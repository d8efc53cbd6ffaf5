"""Time step and contact overlap from the contact physics (regomech.study.timestep, issue #11).

Pure checks of the formulas (analytic limits, scalings, refusals), then the real engine: a
soft-grain triaxial at 40 kPa with the automatic step agrees with the same run at half the step,
and the overlap measured in its final dump matches the estimate the step was chosen from.
"""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from regomech.analysis import contact

from regomech.study import timestep

from regomech.experiments import triaxial
from regomech.study.models import Study, Timestep
from regomech.study.load import load_study, read_study_dict, study_from_dict
from regomech.engine.liggghts import Engine
from regomech.errors import ConfigError, EngineError

from conftest import STUDIES

# The independent rig of issue #11 (studies/rig_soft_triaxial.toml), at 10 and 40 kPa here.
RIG: dict[str, Any] = read_study_dict(STUDIES / "rig_soft_triaxial.toml")
RIG["triaxial"]["confining_pressures_Pa"] = [10000.0, 40000.0]


def rig(**sections: dict[str, Any]) -> Study:
    d = copy.deepcopy(RIG)
    for k, v in sections.items():
        d[k] = {**d.get(k, {}), **v} if isinstance(v, dict) else v
    return study_from_dict(d)


# ------------------------------------------------------------------ formulas
def test_overlap_estimate_is_the_hertz_overlap_of_the_mean_force() -> None:
    e, nu, r, s = 5e6, 0.3, 0.004, 20e3
    ratio = contact.overlap_ratio(s, e, nu)
    # invert: the Hertz force at that overlap equals the Love-Weber mean contact force
    e_star = contact.effective_modulus_Pa(e, nu)
    force_hertz = 4.0 / 3.0 * e_star * math.sqrt(r / 2) * (ratio * r) ** 1.5
    force_mean = 4 * math.pi * r**2 * s / contact.PHI_Z
    assert force_hertz == pytest.approx(force_mean, rel=1e-12)
    # delta/r scales as (sigma/E)^(2/3): stiffer grains by 8 -> overlap / 4
    assert contact.overlap_ratio(s, 8 * e, nu) == pytest.approx(ratio / 4, rel=1e-12)
    assert contact.youngs_for_overlap_Pa(s, ratio, nu) == pytest.approx(e, rel=1e-12)
    assert contact.overlap_ratio(0.0, e, nu) == 0.0


def test_collision_time_falls_as_contacts_stiffen() -> None:
    args = (0.003, 2600.0, 5e6, 0.3)
    t1 = contact.hertz_collision_time_s(*args, 1e-5)
    t16 = contact.hertz_collision_time_s(*args, 16e-5)
    assert t16 == pytest.approx(t1 / 2, rel=1e-12)  # t_H ~ delta^(-1/4)
    assert contact.hertz_collision_time_s(*args, 0.0) == math.inf
    # 4x the modulus at the same overlap halves it; so does a lighter grain by 4
    assert contact.hertz_collision_time_s(0.003, 2600.0, 2e7, 0.3, 1e-5) == pytest.approx(t1 / 2, rel=1e-12)


def test_reason_is_collision_under_load_and_rayleigh_when_light() -> None:
    stiff = timestep.decide_timestep(rig(), "triaxial")
    assert stiff.governs == "collision"
    assert stiff.dt_s == pytest.approx(0.05 * stiff.collision_time_s)
    assert stiff.dt_s < 0.15 * stiff.rayleigh_time_s
    # the independent rig's default step was 0.15 t_R = 5.6e-5 s (q 28 % low at 40 kPa); now
    # about half of it, below the 4e-5 s measured to converge
    assert stiff.dt_s < 4e-5
    light = timestep.decide_timestep(rig(triaxial={"confining_pressures_Pa": [50.0, 100.0]}), "fill")
    assert light.governs == "rayleigh"
    assert light.dt_s == pytest.approx(0.15 * light.rayleigh_time_s)


def test_stress_scales_per_experiment() -> None:
    st = load_study(STUDIES / "quickstart.toml")
    fill = timestep.stress_scale(st, "fill")
    wheel = timestep.stress_scale(st, "wheel")
    tri = timestep.stress_scale(st, "triaxial")
    assert fill.reference_Pa == pytest.approx(0.6 * 2900 * 9.81 * 0.05)
    w = st.wheel.effective_mass_kg * 9.81
    assert wheel.reference_Pa == pytest.approx(w / (0.05 * 0.05 * math.acos(0.85)))
    assert tri.reference_Pa == pytest.approx(20000.0 * 5 / 3)  # mean stress at a 30 deg critical state
    assert tri.peak_Pa == pytest.approx(20000.0 * math.tan(math.radians(65)) ** 2)
    # each deck gets its own step: the fill's is the largest here
    assert st.dt_s("fill") > st.dt_s("wheel") > st.dt_s("triaxial") == st.dt_s()


def test_too_soft_for_the_load_is_refused_naming_youngs_modulus() -> None:
    with pytest.raises(ConfigError) as err:
        rig(overlap={"max_ratio": 0.05})
    msg = str(err.value)
    assert "contact.youngs_modulus_Pa = 5e+06" in msg and "20.1%" in msg and "triaxial" in msg
    assert "overlap.max_ratio" in msg
    # the stiffness it names does fix it, at the step it names
    e_need = float(msg.split("use youngs_modulus_Pa >= ")[1].split(" Pa")[0])
    ok = rig(overlap={"max_ratio": 0.05}, contact={"youngs_modulus_Pa": 1.01 * e_need})
    assert timestep.decide_timestep(ok, "triaxial").mean_overlap_ratio <= 0.05


def test_explicit_step_above_the_collision_cap_is_refused() -> None:
    auto = rig().dt_s("triaxial")
    cap = timestep.decide_timestep(rig(), "triaxial").stable_limit_s
    assert cap == pytest.approx(0.07 / 0.05 * auto)
    with pytest.raises(ConfigError, match=r"timestep\.dt_s = .* above the stable limit .* of the triaxial"):
        rig(timestep={"mode": "explicit", "dt_s": 1.05 * cap})
    # 0.20 Rayleigh times (accepted before, q 72 % low at 40 kPa) is refused now
    t_r = rig().rayleigh_time_s()
    with pytest.raises(ConfigError, match="Hertz collision time"):
        rig(timestep={"mode": "explicit", "dt_s": 0.2 * t_r})
    # below the stability cap but above the converged limit: only with the explicit opt-in
    with pytest.raises(ConfigError, match=r"timestep\.dt_s = .* above the stable limit"):
        rig(timestep={"mode": "explicit", "dt_s": 1.05 * cap, "allow_unconverged": True})
    opted = rig(timestep={"mode": "explicit", "dt_s": 0.99 * cap, "allow_unconverged": True})
    assert opted.dt_s("triaxial") == pytest.approx(0.99 * cap)


def test_automatic_step_is_held_at_the_converged_limit_explicit_one_refused() -> None:
    """The converged limit is the coarsest step shown to converge (CONVERGED_FRACTIONS), per
    experiment: a raised rayleigh_fraction that a light fill may take is held for the cell, and
    an explicit step above it is refused, unless the study opts in."""
    light = rig(gravity="moon", steps=["fill"], timestep={"rayleigh_fraction": 0.25})
    fill = timestep.decide_timestep(light, "fill")
    assert fill.governs == "rayleigh" and fill.dt_s == pytest.approx(0.25 * fill.rayleigh_time_s)
    assert not fill.beyond_converged and not fill.held_at_converged  # converged at 0.25 t_R = 0.05 t_H
    d = copy.deepcopy(RIG)
    d.update(gravity="moon", timestep={"rayleigh_fraction": 0.25})
    d["triaxial"]["confining_pressures_Pa"] = [50.0, 100.0]
    raised = study_from_dict(copy.deepcopy(d))
    conv_r, conv_h = timestep.converged_fractions("triaxial", "no_rolling")  # the rig has no rolling resistance
    tri = timestep.decide_timestep(raised, "triaxial")
    assert tri.governs == "rayleigh" and tri.dt_s == pytest.approx(conv_r * tri.rayleigh_time_s)
    assert tri.held_at_converged and not tri.beyond_converged and tri.contact_class == "no_rolling"
    assert tri.converged_fractions == (conv_r, conv_h)
    assert tri.rayleigh_fraction == conv_r and tri.requested_fractions == (0.25, 0.05)
    assert tri.record()["held_at_converged"] and tri.record()["requested_fractions"] == (0.25, 0.05)
    # a raised fraction that is held is said, naming the experiment and the opt-in
    with pytest.warns(timestep.HeldStepWarning, match=r"triaxial: timestep\.rayleigh_fraction = 0\.25 .* held"):
        timestep.warn_overlaps(raised)
    # the defaults are held silently: the quickstart's dig on Mars runs at the wheel's 0.1236 t_R
    qs = read_study_dict(STUDIES / "quickstart.toml")
    qs["gravity"] = "mars"
    mars = study_from_dict(qs)
    dig = timestep.decide_timestep(mars, "wheel")
    assert dig.held_at_converged and dig.dt_s == pytest.approx(timestep.converged_fractions("wheel")[0] * dig.rayleigh_time_s)
    assert dig.dt_s < timestep.DEFAULT_RAYLEIGH_FRACTION * dig.rayleigh_time_s
    assert timestep.held_step_warnings(mars) == []
    # the limit is per contact class: the loop's base dig, without rolling resistance, was shown
    # converged at its own coarser step, and runs there
    base = load_study(STUDIES / "measured" / "base_wheel.toml")
    plain = timestep.decide_timestep(base, "wheel")
    assert plain.contact_class == "no_rolling" and dig.contact_class == "rolling"
    assert plain.converged_fractions[0] > dig.converged_fractions[0]
    assert not plain.held_at_converged and plain.governs == "collision"
    # an explicit step above the limit is refused, naming the allowed range
    d["timestep"] = {"mode": "explicit", "dt_s": 0.2 * tri.rayleigh_time_s}
    with pytest.raises(ConfigError) as err:
        study_from_dict(copy.deepcopy(d))
    msg = str(err.value)
    assert "timestep.dt_s = " in msg and "gives the triaxial a step" in msg
    assert f"rayleigh_fraction <= {conv_r:g} and collision_fraction <= {conv_h:g}" in msg and "allow_unconverged" in msg
    # an experiment registered without figures of its own is held to the default fractions
    assert timestep.converged_fractions("an_unmeasured_experiment") == (0.15, 0.05)
    # auto steps at the defaults never exceed it, for any shipped study (tests/test_config loads them all)
    assert not timestep.decide_timestep(rig(), "triaxial").beyond_converged
    # the opt-in uses the fractions as given, says so, records it; off, it leaves the study's hash as it was
    d["timestep"] = {"rayleigh_fraction": 0.25, "allow_unconverged": True}
    opted = study_from_dict(copy.deepcopy(d))
    tri = timestep.decide_timestep(opted, "triaxial")
    assert tri.dt_s == pytest.approx(min(0.25 * tri.rayleigh_time_s, conv_h * tri.collision_time_s))
    assert not tri.held_at_converged
    assert tri.beyond_converged and tri.converged_limit_s == pytest.approx(
        min(conv_r * tri.rayleigh_time_s, conv_h * tri.collision_time_s))
    with pytest.warns(timestep.UnconvergedStepWarning, match="triaxial.*accepted"):
        timestep.warn_overlaps(opted)
    assert timestep.held_step_warnings(opted) == []
    assert tri.record()["beyond_converged"]
    assert "allow_unconverged" not in rig().model_dump()["timestep"]
    assert rig(timestep={"allow_unconverged": False}).param_hash() == rig().param_hash()
    assert rig(timestep={"allow_unconverged": True}).param_hash() != rig().param_hash()


def test_warnings_above_one_percent() -> None:
    warn = timestep.overlap_warnings(rig())
    assert any(w.startswith("triaxial:") and "20.1%" in w for w in warn)
    stiff = rig(contact={"youngs_modulus_Pa": 5e9}, triaxial={"confining_pressures_Pa": [1000.0, 2000.0]})
    assert timestep.overlap_warnings(stiff) == []


def test_measured_overlap_of_a_known_pair() -> None:
    atoms = pd.DataFrame({"x_m": [0.0, 0.0095, 0.05], "y_m": [0.0] * 3, "z_m": [0.0] * 3,
                          "radius_m": [0.005, 0.005, 0.004], "type": [1, 1, 2]})
    m = contact.measured_overlaps(atoms)
    assert m["contacts"] == 1 and m["mean_overlap_ratio"] == pytest.approx(0.0005 / 0.005)
    st = rig()
    timestep.check_measured_overlap(m, st, "here")  # 10 % < 25 %
    with pytest.raises(EngineError, match=r"measured mean contact overlap 10\.0%.*overlap\.max_ratio = 0\.05"):
        timestep.check_measured_overlap(m, st.model_copy(update={"overlap": st.overlap.model_copy(update={"max_ratio": 0.05})}), "here")


# ------------------------------------------------------------------ real engine
def _q5(out: Path) -> dict[float, float]:
    c = pd.read_csv(out / "triaxial" / "curves.csv")
    return {float(s): float(g.loc[(g["axial_strain"] - 0.05).abs().idxmin(), "deviator_stress_Pa"])
            for s, g in c.groupby("sigma3_Pa")}


@pytest.mark.engine
@pytest.mark.slow
def test_automatic_step_at_40kPa_agrees_with_half_the_step(engine: Engine, tmp_path: Path) -> None:
    st = rig()
    auto = st.dt_s("triaxial")
    triaxial.run(st, tmp_path / "auto", engine, None, tmp_path / "auto" / "fill")
    half = st.model_copy(update={"timestep": Timestep(mode="explicit", dt_s=0.5 * auto)})
    triaxial.run(half, tmp_path / "half", engine, None, tmp_path / "half" / "fill")
    q_auto, q_half = _q5(tmp_path / "auto"), _q5(tmp_path / "half")
    assert q_auto[40000.0] == pytest.approx(q_half[40000.0], rel=0.03)
    assert q_auto[10000.0] == pytest.approx(q_half[10000.0], rel=0.03)
    rec = json.loads((tmp_path / "auto" / "triaxial" / "s2_40000" / "timestep.json").read_text())
    assert rec["governs"] == "collision" and rec["dt_s"] == pytest.approx(auto)
    meas = rec["measured_overlap"]
    # the estimate (20 % at 40 kPa) bounds what the final dump shows (13 % measured when written),
    # so a study that passes validation does not fail after its run; and it is not far above
    assert 0.5 * rec["mean_overlap_ratio"] < meas["mean_overlap_ratio"] <= rec["mean_overlap_ratio"]
    assert meas["p99_overlap_ratio"] > meas["mean_overlap_ratio"] > 0.05
