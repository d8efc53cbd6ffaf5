"""Servo triaxial cell with the real engine (~580 grains per specimen, two sigma3 per material).

The specimens are consolidated frictionless (dense, identical packings whatever the grain
friction) and sheared at 0.5 /s to 15 % axial strain; each pair of tests takes about 15 s
on one core. Materials: the JSC-1A stand-in grains of studies/triaxial_jsc1a.toml with
friction 0.5 (base), 0.2 and 0.8, and the base with SJKR cohesion.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import meshio
import numpy as np
import pandas as pd
import pytest

from regomech.study.models import Study
from regomech.study.load import study_from_dict
from regomech.engine.liggghts import Engine
from regomech.errors import ConfigError
from regomech.experiments import triaxial

SIGMA3 = (5000.0, 20000.0)
# Both materials are tested at sigma3 = 5 and 20 kPa. With 3e5 J/m3 the fitted cohesion came
# out about 4 kPa (and the friction angle lower, ~23 deg: with tangential_reduce on the Coulomb
# limit uses the net normal force), against 0 (clamped) without cohesion; two-point fits of
# cohesionless materials gave intercepts up to ~0.8 kPa (noise), hence the thresholds below.
# 1e6 J/m3 collapsed the soft (5 MPa) grains into each other; 1e5 J/m3 was lost in the noise.
COHESION_JM3 = 3e5
NO_COHESION_MAX_PA = 1000.0
COHESION_MIN_PA = 2000.0

BASE: dict[str, Any] = {
    "name": "triax_test",
    "steps": ["fill", "triaxial"],
    "grains": {
        "density_kgm3": 2900.0,
        "size": {"kind": "discrete", "radii_m": [0.0035, 0.004, 0.0045], "mass_fractions": [0.3, 0.4, 0.3]},
    },
    "contact": {
        "youngs_modulus_Pa": 5e6, "poisson_ratio": 0.3, "restitution": 0.3, "friction": 0.5,
        "wall_friction": 0.5, "rolling_model": "epsd2", "rolling_friction": 0.1,
    },
    "bed": {"seed": 2024},
    # soft 5 MPa grains at 20 kPa: about 13 % mean overlap (regomech.study.timestep), accepted explicitly
    "overlap": {"max_ratio": 0.15},
    "triaxial": {
        "confining_pressures_Pa": list(SIGMA3),
        "sample_width_m": 0.075,
        "initial_solid_fraction": 0.35,
        "consolidation_friction": 0.0,
        "axial_strain_rate_per_s": 0.5,
        "max_axial_strain": 0.15,
        "consolidation_s": 0.3,
        "servo": {"kp": 1.0, "ki": 200.0, "vel_max_ms": 0.1},
    },
}


def make_study(**sections: dict[str, Any]) -> Study:
    d = copy.deepcopy(BASE)
    for name, update in sections.items():
        d.setdefault(name, {}).update(update)
    return study_from_dict(d)


def _run(study: Study, engine: Engine, out: Path) -> tuple[dict[str, Any], Path]:
    return triaxial.run(study, out, engine, None, out / "fill"), out / "triaxial"


@pytest.fixture(scope="module")
def base_run(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    return _run(make_study(), engine, tmp_path_factory.mktemp("triax_base"))


@pytest.fixture(scope="module")
def low_friction_run(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    return _run(make_study(contact={"friction": 0.2}), engine, tmp_path_factory.mktemp("triax_mu02"))


@pytest.fixture(scope="module")
def high_friction_run(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    return _run(make_study(contact={"friction": 0.8}), engine, tmp_path_factory.mktemp("triax_mu08"))


#: Two-sphere clumps of aspect 1.5, radii volume-equivalent to the base's spheres.
CLUMPS = {"kind": "multisphere", "n_spheres": 2, "aspect_ratio": 1.5}


@pytest.fixture(scope="module")
def clump_run(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    return _run(make_study(grains={"shape": CLUMPS}), engine, tmp_path_factory.mktemp("triax_clumps"))


@pytest.fixture(scope="module")
def cohesive_run(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    # SJKR pulls contacts in: about 28 % mean overlap at 20 kPa (regomech.study.timestep), accepted explicitly
    study = make_study(contact={"cohesion_energy_density_Jm3": COHESION_JM3}, overlap={"max_ratio": 0.35})
    return _run(study, engine, tmp_path_factory.mktemp("triax_coh"))


# ---------------------------------------------------------------- engine runs
@pytest.mark.engine
def test_outputs_written_and_no_grains_lost(base_run: tuple[dict[str, Any], Path]) -> None:
    result, cell = base_run
    for name in ("curves.csv", "strength.json", "servo.json", "stress_strain.png", "mohr_coulomb.png"):
        assert (cell / name).stat().st_size > 0, name
    curves = pd.read_csv(cell / "curves.csv")
    for col in (
        "sigma3_Pa", "axial_strain", "volumetric_strain", "sigma1_Pa", "sigma3_meas_Pa",
        "deviator_stress_Pa", "mean_stress_Pa", "void_ratio", "time_s", "inertial_number",
        "lateral_stress_error",
    ):
        assert col in curves.columns, col
    assert sorted(curves["sigma3_Pa"].unique()) == list(SIGMA3)
    assert json.loads((cell / "strength.json").read_text())["peak"] == result["peak"]
    servo = json.loads((cell / "servo.json").read_text())
    assert servo["lateral"]["ki_per_s"] == 200.0
    assert "vel_max" in servo["law"]["lateral_walls"] and servo["dt_s"] > 0
    assert servo["lateral"]["vel_max_ms"] < servo["vel_limit_ms"]
    for test in result["tests"]:
        assert 450 <= test["n_grains"] <= 800
        assert test["lost_grains"] == 0
        assert test["n_grains"] == test["inserted_grains"]
        assert abs(test["inserted_grains"] - test["expected_grains"]) <= 0.05 * test["expected_grains"]
        # dense (frictionless consolidation) and still a packing of separate soft spheres
        assert 0.58 < test["consolidated"]["solid_fraction"] < 0.75
        assert test["consolidated"]["void_ratio"] == pytest.approx(1 / test["consolidated"]["solid_fraction"] - 1)
        assert 0 < test["shear"]["inertial_number_mean"] < 5e-3
        assert test["shear"]["final_axial_strain"] == pytest.approx(0.15, abs=0.005)


@pytest.mark.engine
def test_lateral_stress_within_5_percent_during_shear(base_run: tuple[dict[str, Any], Path]) -> None:
    result, cell = base_run
    curves = pd.read_csv(cell / "curves.csv")
    for s3, g in curves.groupby("sigma3_Pa"):
        rel = g["sigma3_meas_Pa"].to_numpy() / s3 - 1.0
        assert np.abs(rel).max() < 0.05, (s3, np.abs(rel).max())
        assert abs(rel.mean()) < 0.05
        # each lateral direction separately, not only their mean
        for col in ("sigma_xx_Pa", "sigma_yy_Pa"):
            assert np.abs(g[col].to_numpy()[1:] / s3 - 1.0).mean() < 0.05, (s3, col)
    for test in result["tests"]:
        assert test["shear"]["within_band"]
        assert test["shear"]["lateral_stress_error_max_abs"] < 0.05
        # consolidation ended isotropic at sigma3
        for k in ("sigma_xx_Pa", "sigma_yy_Pa", "sigma_zz_Pa"):
            assert test["consolidated"][k] == pytest.approx(test["sigma3_Pa"], rel=0.03), k


@pytest.mark.engine
def test_deviator_rises_to_a_peak(base_run: tuple[dict[str, Any], Path]) -> None:
    _, cell = base_run
    curves = pd.read_csv(cell / "curves.csv")
    for s3, g in curves.groupby("sigma3_Pa"):
        q = g["deviator_stress_Pa"].to_numpy()
        eps = g["axial_strain"].to_numpy()
        assert eps[0] == 0.0 and abs(q[0]) < 0.05 * s3  # isotropic at the start of shear
        i = int(np.argmax(q))
        assert q[i] > 3.0 * abs(q[1]), (s3, q[i], q[1])  # q[1]: first sample, 0.1 % strain
        assert eps[i] > 0.01, (s3, eps[i])
        assert q[i] > 0.5 * s3
    low = curves[curves["sigma3_Pa"] == SIGMA3[0]]["deviator_stress_Pa"].to_numpy()
    assert low[-1] < 0.95 * low.max(), "the dense sample at low sigma3 should soften after its peak"


@pytest.mark.engine
def test_friction_angle_physical(base_run: tuple[dict[str, Any], Path]) -> None:
    result, _ = base_run
    assert 15.0 < result["friction_angle_peak_deg"] < 50.0
    assert 15.0 < result["friction_angle_critical_deg"] <= result["friction_angle_peak_deg"] + 1.0
    assert result["peak"]["n_points"] == 2


@pytest.mark.engine
def test_higher_grain_friction_gives_higher_friction_angle(
    low_friction_run: tuple[dict[str, Any], Path], high_friction_run: tuple[dict[str, Any], Path]
) -> None:
    low, high = low_friction_run[0], high_friction_run[0]
    assert high["friction_angle_peak_deg"] > low["friction_angle_peak_deg"] + 3.0, (
        low["friction_angle_peak_deg"], high["friction_angle_peak_deg"],
    )
    for lo, hi in zip(low["states"], high["states"]):
        assert hi["peak_deviator_Pa"] > lo["peak_deviator_Pa"]


@pytest.mark.engine
def test_sjkr_cohesion_gives_a_cohesion_intercept(
    base_run: tuple[dict[str, Any], Path], cohesive_run: tuple[dict[str, Any], Path]
) -> None:
    plain, coh = base_run[0], cohesive_run[0]
    assert plain["peak"]["cohesion_clamped"] or plain["cohesion_peak_Pa"] < NO_COHESION_MAX_PA, plain["peak"]
    assert coh["cohesion_peak_Pa"] > COHESION_MIN_PA, coh["peak"]
    assert not coh["peak"]["cohesion_clamped"]
    deck = (cohesive_run[1] / "s1_5000" / "triaxial.in").read_text()
    assert "cohesion sjkr" in deck and "tangential_reduce on" in deck
    assert all(t["lost_grains"] == 0 for t in coh["tests"])


@pytest.mark.engine
def test_clumps_complete_the_cell_and_are_stronger_than_spheres(
    base_run: tuple[dict[str, Any], Path], clump_run: tuple[dict[str, Any], Path]
) -> None:
    """Elongated grains interlock: at the same grain friction a clump specimen (aspect 1.5) is
    stronger than spheres of equal volume (measured 43.6 against 35.1 deg). Grain counts are
    clumps, not spheres, and the solid volume is the clumps' (mass(all) is the bodies' mass)."""
    spheres, clumps = base_run[0], clump_run[0]
    assert clumps["friction_angle_peak_deg"] > spheres["friction_angle_peak_deg"] + 3.0, (
        spheres["friction_angle_peak_deg"], clumps["friction_angle_peak_deg"])
    for t in clumps["tests"]:
        assert t["lost_grains"] == 0
        assert 0.5 * t["expected_grains"] < t["n_grains"] <= t["expected_grains"] * 1.05, t
    cell = json.loads((clump_run[1] / "s1_5000" / "cell.json").read_text())
    hist = (clump_run[1] / "s1_5000" / "screen.txt").read_text()
    assert f"CELL_INSERTED grains {2 * cell['n_grains']} " in hist  # the deck counted spheres
    # the pour's shortfall is recorded (aspect 1.5: about 89 % of the planned clumps, above the warning's 80 %)
    assert 0.8 <= cell["inserted_fraction_of_planned"] <= 1.05, cell["inserted_fraction_of_planned"]
    # the solid fraction (from the clumps' volume) is physical: 0.76 measured at 20 kPa, above
    # the spheres' 0.72 (elongated grains pack denser) and a nominal figure: these soft grains
    # overlap ~13 % of a radius, so the sum of grain volumes counts the overlaps twice
    for s in clumps["states"]:
        assert 0.2 < 1.0 / (1.0 + s["critical_void_ratio"]) < 0.80


# ---------------------------------------------------------------- no engine needed
class _NoRunEngine(Engine):
    """An engine that fails the test if anything tries to run."""

    def run(self, *args: Any, **kwargs: Any) -> Any:  # type: ignore[override]
        raise AssertionError("the engine must not be started")


def test_bad_servo_speed_refused_before_anything_runs(tmp_path: Path) -> None:
    # explicit dt at 0.24 Rayleigh times (below the 0.25 cap): skin/(2 dt) is about 7.6 m/s here.
    # Confining pressures this low (and a shallow bed) keep the Hertz collision cap above it.
    dt = 0.24 * make_study().rayleigh_time_s()
    study = make_study(
        triaxial={"servo": {"kp": 1.0, "ki": 200.0, "vel_max_ms": 10.0}, "confining_pressures_Pa": [50.0, 100.0]},
        timestep={"mode": "explicit", "dt_s": dt, "allow_unconverged": True},  # above the converged 0.15
        bed={"fill_height_m": 0.04},
    )
    with pytest.raises(ConfigError, match=r"triaxial\.servo\.vel_max_ms"):
        triaxial.run(study, tmp_path, _NoRunEngine(), None, tmp_path / "fill")
    with pytest.raises(ConfigError, match=r"skin/\(2 dt\)"):
        triaxial.render(study, tmp_path, 1, tmp_path / "fill")
    assert list(tmp_path.iterdir()) == []
    limits = triaxial.check_servo(make_study())
    assert 0.1 < limits["vel_limit_ms"] == pytest.approx(limits["skin_m"] / (2 * limits["dt_s"]))


def test_platen_speed_above_skin_limit_refused(tmp_path: Path) -> None:
    study = make_study(triaxial={"axial_strain_rate_per_s": 100.0, "sample_width_m": 0.6})
    with pytest.raises(ConfigError, match=r"triaxial\.axial_strain_rate_per_s"):
        triaxial.render(study, tmp_path, 1, tmp_path / "fill")


def test_render_writes_decks_and_walls_without_running(tmp_path: Path) -> None:
    # SJKR pulls contacts in: about 28 % mean overlap at 20 kPa (regomech.study.timestep), accepted explicitly
    study = make_study(contact={"cohesion_energy_density_Jm3": COHESION_JM3}, overlap={"max_ratio": 0.35})
    paths = triaxial.render(study, tmp_path, 2, tmp_path / "fill")
    cell = tmp_path / "triaxial"
    assert sorted(p.name for p in cell.iterdir() if p.is_dir()) == ["s1_5000", "s2_20000"]
    assert cell / "servo.json" in paths
    w = 0.075
    for tag, s3 in (("s1_5000", 5000.0), ("s2_20000", 20000.0)):
        d = cell / tag
        deck = (d / "triaxial.in").read_text()
        assert d / "triaxial.in" in paths
        assert not (d / "log.liggghts").exists() and not (d / "history.txt").exists()
        assert deck.count("all mesh/surface/stress/servo file") == 4
        assert deck.count("ctrlPV force axis") == 4 and "kp 1.0 ki 200.0" in deck
        assert f"variable sig3    equal {s3!r}" in deck
        assert "variable Txp equal -v_sig3*v_Ax" in deck
        assert "linear/variable v_zero v_zero v_vzp" in deck
        assert "processors   1 2 1" in deck or "processors   2 1 1" in deck
        # cohesion in the pair style; wall/gran takes tangential_reduce only after the meshes
        assert "pair_style gran model hertz tangential history cohesion sjkr rolling_friction epsd2 tangential_reduce on" in deck
        assert "meshes xp xm yp ym zp zm tangential_reduce on" in deck
        # smooth walls: grain-wall friction and rolling friction are zero
        assert "coefficientFriction peratomtypepair 2 0.0 0.0 0.0 0.0" in deck  # consolidation friction 0
        assert "coefficientFriction peratomtypepair 2 0.5 0.0 0.0 0.0" in deck  # restored before shear
        assert "coefficientRollingFriction peratomtypepair 2 0.1 0.0 0.0 0.0" in deck
        for name, axis in (("xp", 0), ("xm", 0), ("yp", 1), ("ym", 1), ("zp", 2), ("zm", 2)):
            with np.errstate(over="ignore"):  # meshio's binary-STL probe overflows on ASCII files
                pts = meshio.read(d / f"{name}.stl", file_format="stl").points
            assert np.allclose(pts[:, axis], (0.5 if name.endswith("p") else -0.5) * w)
            for k in range(3):
                if k != axis:
                    assert np.ptp(pts[:, k]) == pytest.approx(1.6 * w)
    servo = json.loads((cell / "servo.json").read_text())
    assert servo["lateral"] == {
        "kp": 1.0, "ki_per_s": 200.0, "kd": 0.0, "vel_max_ms": 0.1,
        "target": "-sigma3 * A(t), A from current wall positions",
    }
    assert servo["axial_strain_rate_per_s"] == 0.5 and servo["wall_friction"] == 0.0


@pytest.mark.parametrize("cell", [{"cell": "cube"}, {"cell": "cylinder", "cylinder": {"staves": 10}}])
def test_clump_cell_is_planned_with_the_multisphere_integrator(cell: dict[str, Any]) -> None:
    """Clumps in either cell: the deck pours particletemplate/multisphere grains and integrates
    them with fix multisphere, and the plan knows the deck's count(all) counts 2 spheres per grain."""
    study = make_study(grains={"shape": CLUMPS}, triaxial=cell)
    plan = triaxial.plan_triaxial(study)[0]
    assert plan.spheres_per_grain == 2
    text = plan.deck.text
    assert "particletemplate/multisphere" in text and "multisphere allow_group_and_set yes" in text
    assert "nve/sphere" not in text


def test_cell_materials_have_smooth_walls() -> None:
    study = make_study(triaxial={"consolidation_friction": 0.1})
    mat = triaxial.cell_materials(study)
    assert mat.n_types == 2
    assert mat.friction == [0.5, 0.0, 0.0, 0.0]
    assert mat.rolling_friction == [0.1, 0.0, 0.0, 0.0]
    assert triaxial.cell_materials(study, 0.1).friction == [0.1, 0.0, 0.0, 0.0]
