"""The measured-data loop (regomech.calibration.loop) against the real engine, on the shipped synthetic datasets.

The datasets (studies/measured/, made by make_datasets.py) hide an effect the sidecar does not
declare; NAME.truth.json says which, and with what magnitude. The data were made from another
realisation of the soil than the loop's model (another bed seed, the declared size classes each
split in two: make_datasets.py), so the loop never meets its own realisation. All loops of this module share one DEM cache, so the runs
they have in common (the reference, the star design, the replicate, the candidates' design runs)
run once. The candidate list is restricted per test to keep the module to a few minutes; the
CLI default considers the whole catalogue. The crusted bed's loop, the longest, is in
test_loop_crust.py, so that another worker runs it beside these.

The no-engine part checks the effect catalogue and the comparison arithmetic.
"""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from regomech.calibration import effects as fx
from regomech.study.load import read_study_dict, study_from_dict
from regomech.calibration.compare import Comparison
from regomech.calibration.evaluator import Evaluator
from regomech.calibration.criteria import MIN_ERROR_DROP
from regomech.calibration.measured import load_measured
from loop_cases import MEASURED, added, confounded_or_added, run_case, truth

WHEEL_CANDIDATES = ["rig_friction_torque", "rolling_resistance", "bed_compaction"]
TRIAX_CANDIDATES = ["rolling_resistance", "bed_compaction", "cohesion"]

# tolerances on recovered magnitudes (DEM is chaotic: a wrong-by-a-little parameter gives a new realisation)
RIG_TORQUE_REL_TOL = 0.25
POUR_FRICTION_ABS_TOL = 0.15
ROLLING_FRICTION_ABS_TOL = 0.12
COHESION_REL_TOL = 0.35


# ---------------------------------------------------------------- no engine: catalogue
def _wheel_dict() -> dict[str, Any]:
    d = read_study_dict(MEASURED / "base_wheel.toml")
    return d


def test_catalogue_has_the_effects_each_off_in_the_baseline() -> None:
    names = set(fx.CATALOGUE)
    assert {"cohesion", "rolling_resistance", "elongated_grains", "bed_compaction", "dense_layer_at_depth",
            "rig_friction_torque"} <= names
    d = _wheel_dict()
    for e in fx.CATALOGUE.values():
        assert e.description and e.params and e.kinds
        for p in e.params:
            assert p.lo < p.hi
        if e.needs_dem:
            off = e.study(d, e.off_values(d))
            assert study_from_dict(copy.deepcopy(off)).param_hash() == study_from_dict(copy.deepcopy(d)).param_hash(), e.name
    assert not fx.get_effect("rig_friction_torque").needs_dem
    assert not fx.get_effect("rig_friction_torque").soil
    assert [e.name for e in fx.effects_for("triaxial")] == ["cohesion", "rolling_resistance", "bed_compaction",
                                                            "grain_size_scale"]
    assert len(fx.effects_for("wheel")) == 10


def test_effects_render_as_valid_studies() -> None:
    d = _wheel_dict()
    s = study_from_dict(fx.get_effect("elongated_grains").study(d, {"aspect_ratio": 1.5}))
    assert s.grains.shape.kind == "multisphere" and s.grains.shape.aspect_ratio == 1.5
    s = study_from_dict(fx.get_effect("rolling_resistance").study(d, {"rolling_friction": 0.3}))
    assert s.contact.rolling_model == "epsd2" and s.contact.rolling_friction == 0.3
    s = study_from_dict(fx.get_effect("cohesion").study(d, {"energy_density_Jm3": 1e5}))
    assert s.contact.cohesion_energy_density_Jm3 == 1e5
    s = study_from_dict(fx.get_effect("bed_compaction").study(d, {"pour_friction": 0.1}))
    assert s.bed.fill_friction == 0.1
    t = dict(d, steps=["fill", "triaxial"])
    s = study_from_dict(fx.get_effect("bed_compaction").study(t, {"pour_friction": 0.1}))
    assert s.triaxial.consolidation_friction == 0.1 and s.bed.fill_friction is None
    s = study_from_dict(fx.get_effect("dense_layer_at_depth").study(d, {"depth_m": 0.02}))
    assert [layer.name for layer in s.bed.layers] == ["dense", "soil"]
    assert s.bed.layers[1].thickness_m == pytest.approx(0.02) and s.bed.layers[0].fill_friction == 0.0
    frame = pd.DataFrame({"torque_Nm": [0.1, 0.2], "sinkage_m": [0.01, 0.02]})
    out = fx.get_effect("rig_friction_torque").output(frame, {"T_rig_Nm": 0.05})
    assert out["torque_Nm"].tolist() == pytest.approx([0.15, 0.25]) and out["sinkage_m"].tolist() == [0.01, 0.02]
    ok, why = fx.get_effect("bed_compaction").applicable("wheel", {"bed": {"target_bulk_density_kgm3": 1600.0}})
    assert not ok and "declares" in why
    assert not fx.get_effect("dense_layer_at_depth").applicable("triaxial", {})[0]


def test_comparison_arithmetic() -> None:
    m = load_measured(MEASURED / "wheel_rig_torque.toml")
    comp = Comparison(m)
    df = m.frame
    model = pd.DataFrame({"group": 0.0, "x": df["time_s"], "torque_Nm": df["torque_Nm"], "sinkage_m": df["sinkage_m"]})
    y = comp.bins_of(model)
    assert np.allclose(y, comp.meas)
    e = comp.errors(y)
    assert e["total"] == pytest.approx(0.0, abs=1e-12)
    model["torque_Nm"] += 0.05
    e = comp.errors(comp.bins_of(model))
    span = next(s.scale for s in comp.series if s.channel == "torque_Nm")
    assert e["channels"]["torque_Nm"] == pytest.approx(0.05 / span, rel=1e-9)
    assert e["total"] == pytest.approx(0.5 * 0.05 / span, rel=1e-9)
    # bins cover the data from the spin start, bin_s wide
    n_bins = round((df["time_s"].iloc[-1] - m.spin_start_s) / m.compare.bin_s)
    assert comp.size == 2 * len(comp.series[0].meas) and len(comp.series[0].meas) == n_bins


# ---------------------------------------------------------------- engine
@pytest.fixture(scope="module")
def evaluator(tmp_path_factory: pytest.TempPathFactory, engine: Any) -> Evaluator:
    return Evaluator(tmp_path_factory.mktemp("loopcache"), jobs=2)


@pytest.fixture(scope="module")
def rig(evaluator: Evaluator, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return run_case("wheel_rig_torque", "base_wheel.toml", tmp_path_factory.mktemp("rig"), evaluator, WHEEL_CANDIDATES)


@pytest.fixture(scope="module")
def compaction(evaluator: Evaluator, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return run_case("wheel_compaction", "base_wheel.toml", tmp_path_factory.mktemp("compaction"), evaluator, WHEEL_CANDIDATES)


@pytest.fixture(scope="module")
def triax_cohesion(evaluator: Evaluator, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return run_case("triax_cohesion", "base_triaxial.toml", tmp_path_factory.mktemp("tcoh"), evaluator, TRIAX_CANDIDATES)


@pytest.fixture(scope="module")
def plain(evaluator: Evaluator, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("plain")
    return run_case("wheel_plain", "base_wheel.toml", out, evaluator, WHEEL_CANDIDATES, other="triax_plain"), out


@pytest.fixture(scope="module")
def triax(evaluator: Evaluator, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    # the wheel needs the wheel bin's DEM domain, not the triaxial base's tiny bed: --other-study
    return run_case("triax_rolling", "base_triaxial.toml", tmp_path_factory.mktemp("triax"), evaluator, TRIAX_CANDIDATES,
                 other="wheel_rolling", other_study="base_wheel.toml")


def _value(s: dict[str, Any], effect: str, param: str) -> float:
    e = next(e for e in s["effects_added"] if e["name"] == effect)
    return float(e["parameters"][param]["value"])


@pytest.mark.engine
@pytest.mark.slow
def test_rig_friction_torque_is_attributed_to_the_rig(rig: dict[str, Any]) -> None:
    t = truth("wheel_rig_torque")["effects"]["rig_friction_torque"]["T_rig_Nm"]
    assert added(rig)[0] == "rig_friction_torque"
    assert all(e["kind"] == "apparatus" for e in rig["effects_added"]), "a soil effect took the rig's torque"
    assert rig["effects_added"][0]["kind"] == "apparatus"
    assert _value(rig, "rig_friction_torque", "T_rig_Nm") == pytest.approx(t, rel=RIG_TORQUE_REL_TOL)
    # data from another bed keeps the realisation floor the model cannot remove (the null case,
    # wheel_plain, ends at error 0.12): the rig torque removes at least the loop's own
    # significance share of the error, not the half an inverse-crime dataset allowed
    assert rig["final_error"] <= (1.0 - MIN_ERROR_DROP) * rig["baseline_error"]
    # the rig torque needs no DEM run of its own
    cand = next(c for c in rig["rounds"][0]["candidates"] if c["name"] == "rig_friction_torque")
    assert cand["dem_runs"] <= 1 and cand["delta_bic"] < -10
    sig = rig["effects_added"][0]["parameters"]["T_rig_Nm"]["sigma"]
    assert sig is not None and 0 < sig < 0.5 * t


@pytest.mark.engine
@pytest.mark.slow
def test_compaction_is_attributed_to_the_soil_or_said_confounded(compaction: dict[str, Any]) -> None:
    """A denser bed sinks less. On this small dig bed compaction and rolling resistance (and cohesion)
    both lower the sinkage and differ in torque by about the DEM scatter. The loop either names bed
    compaction, with the right pour friction, or says "confounded" naming it and a rival and adds
    neither; it never blames the rig, and never names a rival alone. Or, as this dig alone does (a
    denser bed mostly lowers the sinkage as a whole, within the bed-to-bed scatter, as a higher
    friction does): it adds nothing and says bed compaction is confounded with the friction, whose
    interval holds only without it, the compaction's fit moving the friction toward the truth, and
    the bed's measured density as what would separate them (wheel_compaction_density, below)."""
    assert "rig_friction_torque" not in added(compaction)
    with_free = compaction["confounded_with_free"]
    if not added(compaction) and with_free:
        (c,) = [c for c in with_free if c["effect"] == "bed_compaction"]
        m = c["free"]["contact.friction"]
        mu = truth("wheel_compaction")["free"]["contact.friction"]
        assert abs(m["with_effect"] - mu) < abs(m["without"] - mu)
        assert compaction["uncertainties"]["contact.friction"]["confounded_with"][0]["effect"] == "bed_compaction"
        assert "bulk density" in c["message"] and abs(c["delta_chi2"]) < c["margin"]
        return
    if confounded_or_added(compaction, "bed_compaction", ("rolling_resistance", "cohesion")):
        return
    assert compaction["channels_after"]["sinkage_m"] <= 0.3 * compaction["channels_before"]["sinkage_m"]
    assert compaction["final_error"] <= 0.6 * compaction["baseline_error"]
    mu = truth("wheel_compaction")["effects"]["bed_compaction"]["pour_friction"]
    assert _value(compaction, "bed_compaction", "pour_friction") == pytest.approx(mu, abs=POUR_FRICTION_ABS_TOL)
    # the bed it ends with is at least as dense as the baseline's (each run's fill reports its density;
    # 0.5 % is the fill's own scatter between pours)
    assert compaction["final"]["bed"]["bulk_density_kgm3"] >= 0.995 * compaction["baseline"]["bed"]["bulk_density_kgm3"]


@pytest.fixture(scope="module")
def compaction_density(evaluator: Evaluator, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return run_case("wheel_compaction_density", "base_wheel.toml", tmp_path_factory.mktemp("compaction_density"), evaluator,
                 WHEEL_CANDIDATES)


@pytest.mark.engine
@pytest.mark.slow
def test_compaction_is_named_when_the_beds_density_is_measured(compaction_density: dict[str, Any]) -> None:
    """The same dig with the bed's bulk density beside it, as a laboratory weighs its bin (a state, sd 1 %):
    the loop names bed compaction with the pour friction that made the data, the friction's interval
    covers the truth, and the model's bed ends at the measured density within its sigma."""
    s = compaction_density
    assert added(s) and added(s)[0] == "bed_compaction" and "rig_friction_torque" not in added(s)
    t = truth("wheel_compaction")
    assert _value(s, "bed_compaction", "pour_friction") == pytest.approx(
        t["effects"]["bed_compaction"]["pour_friction"], abs=POUR_FRICTION_ABS_TOL)
    lo, hi = s["uncertainties"]["contact.friction"]["interval"]
    assert lo <= t["free"]["contact.friction"] <= hi
    (st,) = s["final"]["states"]
    assert st["state"] == "bed_bulk_density_kgm3" and abs(st["z"]) < 2.0
    assert s["final"]["bed"]["bulk_density_kgm3"] >= 1.03 * s["baseline"]["bed"]["bulk_density_kgm3"]
    assert s["channels_after"]["sinkage_m"] <= 0.5 * s["channels_before"]["sinkage_m"]
    assert s["final_error"] <= 0.6 * s["baseline_error"]


@pytest.mark.engine
@pytest.mark.slow
@pytest.mark.timeout(1800)  # the cell's loops run the contention's replicates: 6.5 min alone on 2 cores
@pytest.mark.parametrize(
    ("fixture", "dataset", "effect", "parameter", "tolerance"),
    [
        ("triax", "triax_rolling", "rolling_resistance", "rolling_friction", {"abs": ROLLING_FRICTION_ABS_TOL}),
        ("triax_cohesion", "triax_cohesion", "cohesion", "energy_density_Jm3", {"rel": COHESION_REL_TOL}),
    ],
)
def test_triaxial_effect_is_found(
    request: pytest.FixtureRequest, fixture: str, dataset: str, effect: str, parameter: str,
    tolerance: dict[str, float],
) -> None:
    """The injected effect is named, or -- cohesion and rolling resistance both strengthen the cell at 2
    and 6 kPa -- the round says "confounded" naming it and its rival and adds neither; never the rival alone."""
    summary = request.getfixturevalue(fixture)
    injected = truth(dataset)["effects"][effect][parameter]
    rivals = tuple(c for c in TRIAX_CANDIDATES if c != effect)
    if effect == "rolling_resistance":  # named outright since issue #11: no confounding accepted
        assert added(summary)[0] == effect
    elif confounded_or_added(summary, effect, rivals):
        return
    assert _value(summary, effect, parameter) == pytest.approx(injected, **tolerance)
    assert summary["final_error"] <= 0.5 * summary["baseline_error"]


@pytest.mark.engine
@pytest.mark.slow
def test_no_injected_effect_adds_nothing(plain: tuple[dict[str, Any], Path]) -> None:
    s, _ = plain
    assert s["effects_added"] == []
    assert s["final_error"] == s["baseline_error"]
    assert all(not c["significant"] for c in s["candidates"])
    assert "estimated" in " ".join(s["noise"]["source"].values())  # wheel_plain declares no noise


@pytest.mark.engine
@pytest.mark.slow
def test_both_directions_predict_the_other_test(plain: tuple[dict[str, Any], Path], triax: dict[str, Any]) -> None:
    s, _ = plain
    p = s["prediction"]
    assert p["kind"] == "triaxial" and p["ok"]
    assert math.isfinite(p["predicted"]["friction_angle_peak_deg"]) and p["predicted"]["cohesion_peak_Pa"] is not None
    assert p["error"]["total"] > 0 and set(p["error"]["channels"]) == {"deviator_stress_Pa", "volumetric_strain"}
    assert "friction_angle_peak_deg" in p["measured"]
    assert p["soil"]["contact"]["friction"] == pytest.approx(s["final"]["params"]["contact.friction"])
    q = triax["prediction"]
    assert q["kind"] == "wheel" and q["ok"]
    assert q["predicted"]["steady_torque_mean_Nm"] > 0 and q["predicted"]["final_sinkage_m"] > 0
    assert q["error"]["total"] > 0
    # the triaxial's rolling resistance is carried to the wheel, its specimen packing is not
    assert q["soil"]["contact"]["rolling_friction"] == pytest.approx(_value(triax, "rolling_resistance", "rolling_friction"))


@pytest.mark.engine
@pytest.mark.slow
def test_report_files(plain: tuple[dict[str, Any], Path]) -> None:
    s, out = plain
    loop = out / "loop"
    on_disk = json.loads((loop / "summary.json").read_text())
    for key in ("baseline_error", "final_error", "channels_before", "channels_after", "effects_added", "candidates",
                "dem_runs", "free_parameters", "model_noise", "prediction", "thresholds"):
        assert key in on_disk
    assert on_disk["dem_runs"] == s["dem_runs"]
    for c in on_disk["candidates"]:
        assert {"name", "status", "significant"} <= set(c)
    report = (loop / "report.md").read_text()
    assert "before" in report and "Candidates" in report and "Prediction of the triaxial test" in report
    for png in ("fit_before_after.png", "residuals_before_after.png", "candidates.png", "prediction.png"):
        assert (loop / png).stat().st_size > 10_000
        assert f"]({png})" in report
    # each evaluated candidate: its residual signature, recorded and plotted (issue #15 item 7)
    assert "## Residual signatures" in report
    for c in (c for c in on_disk["candidates"] if c.get("error") is not None):
        assert {"gain_level", "gain_structured", "verdict", "series"} <= set(c["signature"])
        assert all(x["verdict"] in ("shape", "partial", "level only", "overshoots", "against") for x in c["signature"]["series"])
        assert f"](signature_r1_{c['name']}.png)" in report and (loop / f"signature_r1_{c['name']}.png").exists()


@pytest.mark.engine
@pytest.mark.slow
def test_repeated_loop_is_served_from_the_cache(rig: dict[str, Any], evaluator: Evaluator, tmp_path: Path) -> None:
    again = run_case("wheel_rig_torque", "base_wheel.toml", tmp_path, evaluator, WHEEL_CANDIDATES)
    assert again["_runs_this_loop"] == 0
    assert again["final_error"] == pytest.approx(rig["final_error"])
    assert added(again) == added(rig)
    cases = sorted((evaluator.cache_dir / "cases").glob("c-*"))  # the loop's runs: results, no plots
    assert cases and all((c / "wheel" / "timeseries.csv").is_file() or (c / "triaxial" / "curves.csv").is_file()
                         for c in cases)
    assert next((p for c in cases for p in c.rglob("*.png")), None) is None


@pytest.mark.engine
@pytest.mark.slow
def test_cli_loop(rig: dict[str, Any], evaluator: Evaluator, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from regomech.cli.main import main

    rc = main(["loop", str(MEASURED / "wheel_rig_torque.toml"), "--study", str(MEASURED / "base_wheel.toml"),
               "--out", str(tmp_path), "--cache", str(evaluator.cache_dir), "--candidates", ",".join(WHEEL_CANDIDATES),
               "--no-predict", "-q"])
    assert rc == 0
    s = json.loads((tmp_path / "loop" / "summary.json").read_text())
    assert s["dem_runs"] == 0 and [e["name"] for e in s["effects_added"]] == added(rig)


def test_cli_refuses_a_bad_measurement(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from regomech.cli.main import main

    (tmp_path / "m.csv").write_text("time_s,torque_Nmm,sinkage_m\n0,1,0\n0.1,1,0\n0.2,1,0\n0.3,1,0\n")
    (tmp_path / "m.toml").write_text('kind = "wheel"\ndata = "m.csv"\n')
    rc = main(["loop", str(tmp_path / "m.toml"), "--study", str(MEASURED / "base_wheel.toml"), "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "torque_Nmm" in capsys.readouterr().err
    assert not (tmp_path / "o" / "loop" / "summary.json").exists()
