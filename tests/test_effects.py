"""The effect catalogue, per-pair cohesion between layers, the crust, and priors and ties (no engine),
plus one real-engine check that a per-pair table reaches the engine: a crust bed whose crust has
cohesion within it and none with the soil below lifts off that soil, one glued to it does not."""
from __future__ import annotations

import copy
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from regomech.calibration import effects as fx
from regomech.calibration import priors as pr
from regomech.calibration.effect_transforms import CRUST_MIN_FRACTION
from regomech.errors import ConfigError
from regomech.experiments.materials import material_tables
from regomech.study.load import read_study_dict, study_from_dict

from conftest import STUDIES

MEASURED = STUDIES / "measured"


def _wheel() -> dict[str, Any]:
    return read_study_dict(MEASURED / "base_wheel.toml")


def _valid(d: dict[str, Any]) -> Any:
    return study_from_dict(copy.deepcopy(d))


# ---------------------------------------------------------------- the catalogue
def test_every_effect_declares_kinds_params_and_why_not() -> None:
    for e in fx.CATALOGUE.values():
        assert e.kinds and set(e.kinds) <= set(fx.MEASUREMENT_KINDS), e.name
        assert e.params and e.description
        for p in e.params:
            assert p.lo < p.hi and p.unit and p.design and all(0 < f <= 1 for f in p.design), (e.name, p.name)
        for k in set(fx.MEASUREMENT_KINDS) - set(e.kinds):
            why = e.why_not_for(k)
            assert why.startswith(f"does not act on {k} data"), (e.name, why)
    names = set(fx.CATALOGUE)
    assert {"crust", "dense_layer_at_depth", "wall_friction", "drawbar_pull_offset", "sinkage_offset",
            "slip_dependent_load"} <= names
    assert fx.get_effect("drawbar_pull_offset").kinds == ("slip_curve",)
    assert fx.get_effect("slip_dependent_load").kinds == ("slip_curve",)
    assert set(fx.get_effect("sinkage_offset").kinds) == {"wheel", "slip_curve"}
    assert not any(fx.get_effect(n).soil for n in ("drawbar_pull_offset", "sinkage_offset", "slip_dependent_load"))
    with pytest.raises(ValueError, match="unknown measurement kinds"):
        fx.Effect("x", "x", ("dig",), (fx.Param("a", "-", 0, 1, 0),))


def test_grain_size_scale_scales_every_radius_and_the_step_with_it() -> None:
    """The coarse-graining scale: radii x scale, mass fractions kept, a log-normal's median scaled,
    the study untouched at 1; the automatic step is linear in the radius (Rayleigh and Hertz times
    both scale with r at a fixed stress), so it scales by the same factor."""
    from regomech.study.timestep import decide_timestep

    e = fx.get_effect("grain_size_scale")
    assert set(e.kinds) == {"wheel", "triaxial", "slip_curve"} and e.needs_dem and e.soil
    d = _wheel()
    big = _valid(e.study(d, {"scale": 1.2}))
    base = _valid(d)
    assert big.grains.size.radii_m == pytest.approx(tuple(1.2 * r for r in base.grains.size.radii_m))
    assert big.grains.size.mass_fractions == base.grains.size.mass_fractions
    assert _valid(e.study(d, e.off_values(d))).param_hash() == base.param_hash()
    assert decide_timestep(big, "wheel").dt_s == pytest.approx(1.2 * decide_timestep(base, "wheel").dt_s, rel=1e-9)
    logn = copy.deepcopy(d)
    logn["grains"]["size"] = {"kind": "lognormal", "median_radius_m": 0.004, "sigma": 0.2}
    assert _valid(e.study(logn, {"scale": 0.9})).grains.size.median_radius_m == pytest.approx(0.0036)


def test_considered_lists_every_effect_with_a_reason() -> None:
    rows = fx.considered(["triaxial"])
    assert [e.name for e, _, _ in rows] == list(fx.CATALOGUE)
    verdict = {e.name: (ok, why) for e, ok, why in rows}
    assert verdict["cohesion"] == (True, "acts on triaxial data")
    ok, why = verdict["crust"]
    assert not ok and "does not act on triaxial data" in why and "drops bed layers" in why
    assert not verdict["wall_friction"][0] and "frictionless" in verdict["wall_friction"][1]
    both = {e.name: ok for e, ok, _ in fx.considered(["wheel", "triaxial"])}
    assert both["crust"] and both["cohesion"] and not both["drawbar_pull_offset"]
    slip = {e.name: ok for e, ok, _ in fx.considered(["slip_curve"], exclude=["crust"])}
    assert slip["drawbar_pull_offset"] and slip["slip_dependent_load"] and not slip["crust"]
    no_dp = {e.name: (ok, why) for e, ok, why in fx.considered(["slip_curve"], channels=["sinkage_m", "torque_Nm"])}
    assert not no_dp["drawbar_pull_offset"][0] and "no drawbar_pull_N channel" in no_dp["drawbar_pull_offset"][1]
    assert no_dp["sinkage_offset"][0] and no_dp["rig_friction_torque"][0]
    with pytest.raises(ConfigError, match="unknown measurement kinds"):
        fx.considered(["dig"])


def test_a_declared_value_is_the_start_not_a_switch() -> None:
    d = _wheel()
    d["contact"].update(rolling_model="epsd2", rolling_friction=0.1)
    roll = fx.get_effect("rolling_resistance")
    conditions = {"contact": {"rolling_model": "epsd2", "rolling_friction": 0.1}}
    assert roll.applicable("wheel", conditions) == (True, "")
    assert roll.off_values(d) == {"rolling_friction": 0.1}
    assert _valid(roll.study(d, {})).param_hash() == _valid(d).param_hash()  # at its start: the baseline
    lo, hi = roll.bounds(roll.params[0])
    assert roll.params[0].design_values(0.1, lo, hi) == pytest.approx([0.26, 0.5])
    # fixed by a prior, or tied: not a candidate
    ok, why = roll.applicable("wheel", conditions, fixed={"contact.rolling_friction"})
    assert not ok and "fixed by its prior" in why
    wall = fx.get_effect("wall_friction")
    ok, why = wall.applicable("wheel", {}, tied={"contact.wall_friction": "contact.friction"})
    assert not ok and "tied to contact.friction" in why
    # a rolling model the study leaves at its default starts from the default friction
    assert roll.off_values({"steps": ["fill", "wheel"]}) == {"rolling_friction": 0.1}
    assert fx.get_effect("cohesion").off_values({"contact": {"cohesion_energy_density_Jm3": 5e4}}) == {
        "energy_density_Jm3": 5e4}
    assert fx.get_effect("wall_friction").off_values({"contact": {"wall_friction": 0.3}}) == {"friction": 0.3}


def test_kind_of_a_testbed_study_is_a_slip_curve() -> None:
    assert fx.kind_of({"steps": ["fill", "testbed"]}) == "slip_curve"
    assert fx.kind_of({"steps": ["fill", "wheel"]}) == "wheel"
    with pytest.raises(ConfigError):
        fx.kind_of({"steps": ["fill"]})


def test_wall_friction_is_its_own_parameter() -> None:
    d = _wheel()
    s = _valid(fx.get_effect("wall_friction").study(d, {"friction": 0.8}))
    assert s.contact.wall_friction == 0.8 and s.contact.friction == 0.5
    assert material_tables(s).friction[-1] == 0.0 and material_tables(s).friction[1] == 0.8  # soil-wall


# ---------------------------------------------------------------- per-pair cohesion and the crust
def _two_layers(pairs: dict[str, float] | None = None, crust_k: float | None = 3e5) -> dict[str, Any]:
    d = _wheel()
    crust: dict[str, Any] = {"name": "crust", "thickness_m": 0.02}
    if crust_k is not None:
        crust["contact"] = {"cohesion_energy_density_Jm3": crust_k}
    d["bed"]["layers"] = [{"name": "soil", "thickness_m": 0.03}, crust]
    if pairs is not None:
        d["bed"]["pair_cohesion"] = pairs
    return d


def test_pair_cohesion_table_reaches_the_material_table() -> None:
    mean = material_tables(_valid(_two_layers()))
    assert mean.cohesion_Jm3[:3] == [0.0, 1.5e5, 0.0] and mean.cohesion_Jm3[4] == 3e5  # the mean rule
    s = _valid(_two_layers({"crust-soil": 0.0}))
    t = material_tables(s)
    n = t.n_types
    assert n == 3 and t.cohesion
    table = np.array(t.cohesion_Jm3).reshape(n, n)
    assert table[1, 1] == 3e5 and table[0, 1] == table[1, 0] == 0.0 and table[0, 0] == 0.0
    assert (table[2] == 0).all() and (table[:, 2] == 0).all()  # walls: no cohesion
    # "crust-crust" is the crust's own cohesion: the same study as giving it on the layer
    same = _valid(_two_layers({"crust-crust": 3e5, "soil-crust": 0.0}, crust_k=None))
    assert material_tables(same).cohesion_Jm3 == t.cohesion_Jm3
    assert same.layer_contacts()[1].cohesion_energy_density_Jm3 == 3e5  # the time-step estimate sees it
    assert same.bed.pair_cohesion == {"soil-crust": 0.0} and same.bed.pair_cohesion_of("crust", "soil") == 0.0
    assert study_from_dict(_two_layers({"crust-crust": 3e5}, crust_k=None)).param_hash() == _valid(_two_layers()).param_hash()


def test_studies_without_pairs_keep_their_case_ids() -> None:
    s = _valid(_two_layers())
    assert "pair_cohesion" not in s.model_dump(mode="json")["bed"]
    assert "pair_cohesion" in _valid(_two_layers({"crust-soil": 0.0})).model_dump(mode="json")["bed"]
    back = study_from_dict(_valid(_two_layers({"crust-soil": 0.0})).model_dump(mode="json"))
    assert back.bed.pair_cohesion == {"crust-soil": 0.0}


@pytest.mark.parametrize("pairs, crust_k, needle", [
    ({"crust-mud": 0.0}, 3e5, "bed.pair_cohesion.crust-mud: 'mud' is not a layer"),
    ({"crustsoil": 0.0}, 3e5, "key 'crustsoil' must name two layers"),
    ({"crust-soil": 0.0, "soil-crust": 0.0}, 3e5, "name the same pair of layers"),
    ({"crust-soil": 2e5}, 1e5, "bed.pair_cohesion.crust-soil = 2e+05 J/m3 exceeds both layers' own cohesion"),
    ({"crust-soil": -1.0}, 3e5, "bed.pair_cohesion.crust-soil"),
    ({"crust-crust": 1e5}, 3e5, "a layer's own cohesion is given once"),
    ({"crust-crust": 6e5}, None, "allowed range [0, 4.516e+05] J/m3"),
])
def test_bad_pair_cohesion_is_refused_naming_the_field(pairs: dict[str, float], crust_k: float | None, needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        _valid(_two_layers(pairs, crust_k))
    assert needle in str(err.value)


def test_pair_cohesion_needs_layers() -> None:
    d = _wheel()
    d["bed"]["pair_cohesion"] = {"a-b": 0.0}
    with pytest.raises(ConfigError, match="bed.pair_cohesion needs bed.layers"):
        _valid(d)


def test_crust_effect_builds_a_cohesive_top_layer() -> None:
    d = _wheel()
    crust = fx.get_effect("crust")
    assert crust.joint_design and crust.needs_dem and crust.soil
    s = _valid(crust.study(d, {"thickness_m": 0.02, "cohesion_energy_density_Jm3": 3e5}))
    assert [ly.name for ly in s.bed.layers] == ["soil", "crust"]
    assert s.bed.layers[1].thickness_m == pytest.approx(0.02) and s.bed.layers[0].thickness_m == pytest.approx(0.03)
    assert s.layer_contacts()[1].cohesion_energy_density_Jm3 == 3e5 and s.layer_contacts()[0].cohesion_energy_density_Jm3 == 0
    assert s.bed.pair_cohesion_of("crust", "soil") == 0.0
    # no crust at its start (no thickness, or the soil's own cohesion): the study is unchanged
    for v in ({}, {"thickness_m": 0.02}, {"cohesion_energy_density_Jm3": 3e5}):
        assert _valid(crust.study(d, v)).param_hash() == _valid(d).param_hash()
    # over a soil with its own cohesion the crust-soil pair takes the weaker one
    c = copy.deepcopy(d)
    c["contact"]["cohesion_energy_density_Jm3"] = 5e4
    s = _valid(crust.study(c, {"thickness_m": 0.02, "cohesion_energy_density_Jm3": 3e5}))
    assert s.bed.pair_cohesion_of("crust", "soil") == 5e4
    # over a dense layer at depth: the crust splits the top layer, the dense layer keeps its packing
    deep = fx.get_effect("dense_layer_at_depth").study(d, {"depth_m": 0.03})
    s = _valid(crust.study(deep, {"thickness_m": 0.01, "cohesion_energy_density_Jm3": 2e5}))
    assert [ly.name for ly in s.bed.layers] == ["dense", "soil", "crust"]
    assert s.bed.layers[0].fill_friction == 0.0 and s.bed.layers[1].thickness_m == pytest.approx(0.02)
    assert s.bed.pair_cohesion == {"crust-dense": 0.0, "crust-soil": 0.0}
    # a crust as thick as the bed leaves a soil layer below it
    s = _valid(crust.study(d, {"thickness_m": 0.05, "cohesion_energy_density_Jm3": 2e5}))
    assert s.bed.layers[0].thickness_m == pytest.approx(0.05 * CRUST_MIN_FRACTION)


def test_crust_design_varies_thickness_and_cohesion_together() -> None:
    d = _wheel()
    crust = fx.get_effect("crust")
    pts = crust.design_points(d)
    assert len(pts) == 4 and all(set(p) == {"thickness_m", "cohesion_energy_density_Jm3"} for p in pts)
    h = 0.05
    assert {round(p["thickness_m"] / h, 6) for p in pts} == {0.24, 0.48}
    assert {round(p["cohesion_energy_density_Jm3"]) for p in pts} == {140000, 320000}
    for p in pts:  # every design point is a crust (a valid study that differs from the baseline)
        assert _valid(crust.study(d, p)).param_hash() != _valid(d).param_hash()
    star = fx.get_effect("cohesion").design_points(d)
    assert star == [{"energy_density_Jm3": pytest.approx(1.4e5)}, {"energy_density_Jm3": pytest.approx(3.2e5)}]


# ---------------------------------------------------------------- apparatus effects on outputs
def test_output_effects_are_affine_per_sample() -> None:
    frame = pd.DataFrame({"group": 0.0, "x": [-0.2, 0.0, 0.3, 0.6], "drawbar_pull_N": [-3.0, 0.5, 4.0, 6.0],
                          "normal_load_N": 25.0, "torque_Nm": [0.1, 0.3, 0.6, 0.8], "sinkage_m": [0.004, 0.006, 0.01, 0.02]})
    out = fx.get_effect("drawbar_pull_offset").output(frame, {"offset_N": 0.7})
    assert out["drawbar_pull_N"].tolist() == pytest.approx([-2.3, 1.2, 4.7, 6.7]) and out["torque_Nm"].equals(frame["torque_Nm"])
    out = fx.get_effect("sinkage_offset").output(frame, {"offset_m": -0.001})
    assert out["sinkage_m"].tolist() == pytest.approx([0.003, 0.005, 0.009, 0.019])
    out = fx.get_effect("slip_dependent_load").output(frame, {"load_slope": 0.2})
    f = 1 + 0.2 * frame["x"]
    assert out["normal_load_N"].tolist() == pytest.approx((25.0 * f).tolist())
    assert out["drawbar_pull_N"].tolist() == pytest.approx((frame["drawbar_pull_N"] * f).tolist())
    assert out["sinkage_m"].tolist() == pytest.approx((frame["sinkage_m"] * f ** (2 / 3)).tolist())
    assert fx.get_effect("slip_dependent_load").output(frame, {"load_slope": 0.0}).equals(frame)
    with pytest.raises(ConfigError, match="negative"):
        fx.get_effect("slip_dependent_load").output(frame.assign(x=[-1.0, 0, 0, 0]), {"load_slope": 1.5})
    # the mean of a bin of samples transforms as its samples do (same slip within a point)
    pts = frame.assign(x=0.3)
    for name, v in (("drawbar_pull_offset", {"offset_N": 0.7}), ("slip_dependent_load", {"load_slope": -0.3}),
                    ("rig_friction_torque", {"T_rig_Nm": 0.05})):
        e = fx.get_effect(name)
        mean_then = e.output(pts.mean().to_frame().T, v)
        then_mean = e.output(pts, v).mean().to_frame().T
        for c in ("drawbar_pull_N", "normal_load_N", "torque_Nm"):
            assert mean_then[c].iloc[0] == pytest.approx(then_mean[c].iloc[0]), (name, c)
    assert fx.get_effect("drawbar_pull_offset").bounds(fx.get_effect("drawbar_pull_offset").params[0],
                                                       {"drawbar_pull_N": 5.0}) == pytest.approx((-1.0, 1.0))


# ---------------------------------------------------------------- priors and ties
def test_priors_and_ties_are_read() -> None:
    p = pr.read_priors(
        {"contact.rolling_friction": {"value": 0.1, "sd": 0.05},
         "contact.friction": {"value": 0.5, "sd": 0.1, "lo": 0.3, "hi": 0.7},
         "contact.cohesion_energy_density_Jm3": {"value": 0.0, "fixed": True},
         "sinkage_offset:offset_m": {"value": 0.0, "sd": 0.001}},
        {"walls.friction": "contact.friction"},
    )
    assert p.prior("contact.rolling_friction") == pr.Prior("contact.rolling_friction", 0.1, 0.05)
    assert p.fixed_fields() == {"contact.cohesion_energy_density_Jm3"}
    assert p.ties == {"contact.wall_friction": "contact.friction"}
    assert p.penalty({"contact.rolling_friction": 0.2, "contact.friction": 0.6, "x.y": 3.0}) == pytest.approx(4.0 + 1.0)
    assert math.isinf(p.penalty({"contact.friction": 0.8}))
    roll = fx.get_effect("rolling_resistance")
    assert pr.effect_prior(roll, "rolling_friction", p) is p.prior("contact.rolling_friction")
    assert pr.effect_prior(fx.get_effect("sinkage_offset"), "offset_m", p) == pr.Prior("sinkage_offset:offset_m", 0.0, 0.001)
    assert pr.prior_bounds(p.prior("contact.rolling_friction"), 0.0, 0.5) == pytest.approx((0.0, 0.3))
    assert pr.prior_bounds(None, 0.0, 0.5) == (0.0, 0.5)
    # a loop parameter vector: effect keys take their own prior, else their study field's
    assert pr.params_penalty({"rolling_resistance:rolling_friction": 0.2, "sinkage_offset:offset_m": 0.002,
                              "contact.friction": 0.5, "cohesion:energy_density_Jm3": 0.0, "crust:thickness_m": 0.01},
                             p) == pytest.approx(4.0 + 4.0)
    # the considered list follows the priors and ties
    verdict = {e.name: (ok, why) for e, ok, why in fx.considered(["wheel"], fixed=p.fixed_fields(), tied=p.ties)}
    assert verdict["rolling_resistance"][0]
    assert not verdict["cohesion"][0] and "fixed by its prior" in verdict["cohesion"][1]
    assert not verdict["wall_friction"][0] and "tied" in verdict["wall_friction"][1]


def test_ties_and_priors_apply_to_a_study_dict() -> None:
    d = _wheel()
    d["contact"]["friction"] = 0.62
    out = pr.apply_ties(d, {"walls.friction": "contact.friction"})
    assert out["contact"]["wall_friction"] == 0.62 and d["contact"]["wall_friction"] == 0.5  # a copy
    out = pr.apply_ties(d, {"contact.wall_friction": {"to": "contact.friction", "factor": 0.5}})
    assert out["contact"]["wall_friction"] == pytest.approx(0.31)
    # a chain: a target is set before what follows it; an undeclared target reads its default
    out = pr.apply_ties({"steps": ["fill"]}, {"contact.wall_friction": "contact.friction",
                                              "contact.restitution": {"to": "contact.wall_friction", "factor": 0.8}})
    assert out["contact"]["wall_friction"] == 0.5 and out["contact"]["restitution"] == pytest.approx(0.4)
    p = pr.read_priors({"contact.rolling_friction": {"value": 0.1, "sd": 0.05}, "contact.friction": {"value": 0.55, "sd": 0.1}},
                       {"walls.friction": "contact.friction"})
    d2 = copy.deepcopy(d)
    d2["contact"]["rolling_model"] = "epsd2"
    m = pr.apply_priors(d2, p)
    assert m["contact"]["rolling_friction"] == 0.1 and m["contact"]["wall_friction"] == 0.55
    assert _valid(m).contact.rolling_friction == 0.1
    assert fx.get_effect("rolling_resistance").off_values(m) == {"rolling_friction": 0.1}
    with pytest.raises(ConfigError, match="declare it once"):
        pr.apply_priors(d2, p, conditions={"contact": {"rolling_friction": 0.2}})


@pytest.mark.parametrize("priors, ties, needle", [
    ({"contact.rolling_friction": 0.1}, None, 'a bare number is a declaration'),
    ({"contact.rolling_friction": {"value": 0.1}}, None, "needs sd"),
    ({"contact.rolling_friction": {"value": 0.1, "sd": -0.1}}, None, "sd = -0.1 must be >= 0"),
    ({"contact.rolling_friction": {"value": 0.1, "sd": 0.1, "mean": 1}}, None, "unknown key(s) ['mean']"),
    ({"contact.friction": {"value": 0.9, "sd": 0.1, "hi": 0.7}}, None, "value 0.9 must lie within [lo, hi]"),
    ({"contact.frictoin": {"value": 0.5, "sd": 0.1}}, None, "'contact.frictoin' is not a numeric study field"),
    ({"crust:depth": {"value": 0.5, "sd": 0.1}}, None, "effect crust has no parameter 'depth'"),
    ({"crusty:depth": {"value": 0.5, "sd": 0.1}}, None, "unknown effect 'crusty'"),
    ({"contact.friction": {"value": 0.5, "sd": 0.1, "fixed": True}}, None, "fixed = true with sd"),
    ({"contact.friction": {"value": "0.5", "sd": 0.1}}, None, "value must be a finite number"),
    (None, {"contact.friction": "contact.friction"}, "cannot be tied to itself"),
    (None, {"contact.friction": "contact.wall_friction", "walls.friction": "contact.friction"}, "cycle"),
    ({"walls.friction": {"value": 0.4, "sd": 0.1}}, {"contact.wall_friction": "contact.friction"}, "has a prior too"),
    (None, {"contact.wall_friction": {"to": "contact.friction", "factor": -1.0}}, "factor = -1 must be > 0"),
    (None, {"contact.wall_friction": 0.5}, "must be a field name"),
])
def test_bad_priors_are_refused_naming_the_key(priors: Any, ties: Any, needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        pr.read_priors(priors, ties, source="m.toml")
    assert needle in str(err.value) and "m.toml" in str(err.value)


# ---------------------------------------------------------------- real engine: the pair table in the engine
_LIFT = """
# --- lift: the soil held still, the crust pulled up by a reversed gravity of {g} m/s2 for {t} s
unfix integr
unfix gravi
fix integr crust nve/sphere
fix gravi crust gravity {g} vector 0.0 0.0 1.0
variable zc0 equal xcm(crust,z)
variable zs equal bound(soil,zmax)
variable zclo equal bound(crust,zmin)
print "LIFT_START zc $(xcm(crust,z)) zsoil ${{zs}} zcrustmin ${{zclo}}"
run {steps}
print "LIFT_END zc $(xcm(crust,z)) zsoil ${{zs}} zcrustmin ${{zclo}}"
"""


def _lift(engine: Any, tmp: Path, crust_soil: float | None) -> tuple[float, float]:
    """Fill a soil + crust bed with crust-crust 3e5 J/m3 and the given crust-soil cohesion (None: no
    table, the mean rule), then pull the crust up with the soil held still: the crust's
    centre-of-mass rise and the final gap between them."""
    from regomech.experiments.fill import plan_fill

    d: dict[str, Any] = {
        "name": f"lift_{'mean' if crust_soil is None else int(crust_soil)}",
        "grains": {"density_kgm3": 2600.0, "size": {"kind": "discrete", "radii_m": [0.004, 0.005], "mass_fractions": [0.5, 0.5]}},
        "contact": {"rolling_model": "off", "rolling_friction": 0.0},
        "overlap": {"max_ratio": 0.3},
        "bed": {"length_m": 0.08, "width_m": 0.06, "fill_height_m": 0.03, "box_height_m": 0.12, "seed": 5, "settle_max_s": 1.0,
                "layers": [{"name": "soil", "thickness_m": 0.015},
                           {"name": "crust", "thickness_m": 0.015, "contact": {"cohesion_energy_density_Jm3": 3e5}}],
                "pair_cohesion": {} if crust_soil is None else {"crust-soil": crust_soil}},
    }
    study = study_from_dict(d)
    plan = plan_fill(study)
    dt = study.dt_s("fill")
    g, t = 2.0, 0.12
    deck = plan.deck.text.replace("write_restart", _LIFT.format(g=g, t=t, steps=int(t / dt)) + "\nwrite_restart", 1)
    run_dir = tmp / d["name"]
    run_dir.mkdir()
    (run_dir / "fill.in").write_text(deck)
    result = engine.run(run_dir / "fill.in")
    text = result.log.read_text()
    nums = {}
    for tag in ("LIFT_START", "LIFT_END"):
        m = re.findall(rf"^{tag} zc (\S+) zsoil (\S+) zcrustmin (\S+)", text, re.M)
        assert m, f"no {tag} line in the engine log"
        nums[tag] = [float(x) for x in m[-1]]
    rise = nums["LIFT_END"][0] - nums["LIFT_START"][0]
    gap = nums["LIFT_END"][2] - nums["LIFT_END"][1]
    return rise, gap


def test_crust_with_no_cohesion_to_the_soil_lifts_off_it(engine: Any, tmp_path: Path) -> None:
    """Real engine (~15 s, two ~500-grain fills): with "crust-soil" = 0 in bed.pair_cohesion a reversed
    gravity of 2 m/s2 lifts the crust off the held soil as free fall would (1/2 g t^2 = 14 mm in 0.12 s);
    under the mean rule (no table: 1.5e5 J/m3 between them) the same crust stays on the soil."""
    free = 0.5 * 2.0 * 0.12**2
    rise, gap = _lift(engine, tmp_path, 0.0)
    assert rise > 0.7 * free and gap > 0.005, (rise, gap)
    rise_mean, gap_mean = _lift(engine, tmp_path, None)
    assert rise_mean < 0.001 and gap_mean < 0.001, (rise_mean, gap_mean)


# ---------------------------------------------------------------- output effects on the bin vector
@pytest.mark.parametrize("dataset", ["wheel_rig_torque", "triax_cohesion", "slip_plain"])
def test_offset_outputs_on_the_vector_equal_their_frame_definition(dataset: str) -> None:
    """An output effect that declares ``output_offsets`` is applied to the bin vector directly (the
    loop's fits call it ~10^4 times a loop); the result is bit for bit what its ``apply_output``
    gives through the frame, alone and in sequence with another, on every comparison kind."""
    import dataclasses

    from regomech.calibration.measured import load_measured
    from regomech.calibration.points import comparison_for

    comp = comparison_for(load_measured(MEASURED / f"{dataset}.toml"))
    y = np.random.default_rng(7).normal(1.0, 0.3, comp.size)
    offsetting = [e for e in fx.CATALOGUE.values() if e.output_offsets is not None]
    assert {e.name for e in offsetting} >= {"rig_friction_torque", "sinkage_offset", "drawbar_pull_offset"}
    for e in offsetting:
        effects = [e, offsetting[0]]
        outs = [(e, {p.name: 0.01 * (i + 1) + p.hi / 3 for p in e.params}) for i, e in enumerate(effects)]
        by_frame = [(dataclasses.replace(e, output_offsets=None), v) for e, v in outs]
        fast, slow = comp.apply_outputs(y, outs), comp.apply_outputs(y, by_frame)
        assert np.array_equal(fast, slow), [e.name for e in effects]
    touched = {c for e in offsetting for c in e.output_offsets({p.name: 1.0 for p in e.params})}  # type: ignore[misc]
    rig = fx.CATALOGUE["rig_friction_torque"]
    moved = comp.apply_outputs(y, [(rig, {"T_rig_Nm": 0.5})]) - y
    for s in comp.series:  # the offset lands on its own channel only
        assert np.allclose(moved[s.offset:s.offset + len(s.meas)], 0.5 if s.channel == "torque_Nm" else 0.0)
    assert touched >= {"torque_Nm", "sinkage_m", "drawbar_pull_N"}


def test_frame_round_trip_by_position_and_by_group_and_bin() -> None:
    """``to_frame`` -> ``from_frame`` gives the vector back; a frame whose rows an effect reordered is
    read by group and bin, to the same vector."""
    from regomech.calibration.measured import load_measured
    from regomech.calibration.points import comparison_for

    for dataset in ("wheel_rig_torque", "triax_cohesion"):
        comp = comparison_for(load_measured(MEASURED / f"{dataset}.toml"))
        y = np.arange(comp.size, dtype=float) * 0.37
        frame = comp.to_frame(y)
        assert list(frame.columns[:3]) == ["group", "x", "bin"] and len(frame) == len(frame.drop_duplicates(["group", "bin"]))
        assert np.array_equal(comp.from_frame(frame), y)
        assert np.array_equal(comp.from_frame(frame.sample(frac=1.0, random_state=3)), y)
