"""Cylindrical servo triaxial cell (triaxial.cell = "cylinder") with the real engine.

Specimens of ~450 grains (the grains of tests/test_triaxial.py in a 12-stave cylinder 75 mm
across and as tall), consolidated frictionless, sheared at 0.5 /s to 15 % axial strain; two
grain frictions (0.3, 0.7) at sigma3 = 5 and 20 kPa: four tests, about 15 s of CPU each on
one core (LIGGGHTS 3.8.0; the file took 82 s, 54 s of CPU, on a shared 2-core machine).
Measured: peak phi 32.0 deg (0.3) and 40.6 deg (0.7); radial-stress error mean +0.2 to +0.5 %,
worst 0.9 to 5.9 %; out-of-roundness at most 7.0 to 10.4 %.
"""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import meshio
import numpy as np
import pandas as pd
import pytest

from regomech.engine.liggghts import Engine
from regomech.errors import ConfigError, EngineError
from regomech.experiments import triaxial
from regomech.experiments import triaxial_cylinder as cyl
from regomech.io.dump import read_dump
from regomech.study.load import study_from_dict
from regomech.study.models import Study

from test_triaxial import BASE, SIGMA3

STAVES = 12


def make_study(friction: float = 0.5, **triax: Any) -> Study:
    d = copy.deepcopy(BASE)
    d["contact"]["friction"] = friction
    d["triaxial"].update({"cell": "cylinder", "cylinder": {"staves": STAVES}, **triax})
    return study_from_dict(d)


def _run(study: Study, engine: Engine, out: Path) -> tuple[dict[str, Any], Path]:
    return triaxial.run(study, out, engine, None, out / "fill"), out / "triaxial"


@pytest.fixture(scope="module")
def low_mu(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    return _run(make_study(0.3), engine, tmp_path_factory.mktemp("cyl_mu03"))


@pytest.fixture(scope="module")
def high_mu(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    return _run(make_study(0.7), engine, tmp_path_factory.mktemp("cyl_mu07"))


# ---------------------------------------------------------------- engine runs
@pytest.mark.engine
def test_cylinder_holds_sigma3_stays_round_and_loses_no_grains(high_mu: tuple[dict[str, Any], Path]) -> None:
    result, cell = high_mu
    assert result["cell"]["kind"] == "cylinder" and result["cell"]["staves"] == STAVES
    servo = json.loads((cell / "servo.json").read_text())
    assert servo["cell"] == "cylinder" and "L_k" in servo["law"]["staves"]
    curves = pd.read_csv(cell / "curves.csv")
    assert sorted(curves["sigma3_Pa"].unique()) == list(SIGMA3)
    for test in result["tests"]:
        s3, sh = test["sigma3_Pa"], test["shear"]
        # grains: none lost, the expected number poured
        assert test["lost_grains"] == 0 and test["n_grains"] == test["inserted_grains"]
        assert abs(test["inserted_grains"] - test["expected_grains"]) <= 0.06 * test["expected_grains"]
        # consolidated isotropically at sigma3, dense
        assert test["consolidated"]["sigma_r_Pa"] == pytest.approx(s3, rel=0.03)
        assert test["consolidated"]["sigma_zz_Pa"] == pytest.approx(s3, rel=0.03)
        assert 0.58 < test["consolidated"]["solid_fraction"] < 0.72
        # radial stress during shear: mean and worst against the bands (5 %, 10 %), and the mean
        # tighter (measured: mean +0.2 to +0.5 %, worst 1.9 % at 5 kPa and 5.9 % at 20 kPa)
        assert sh["lateral_stress_band"] == 0.05 and sh["radial_stress_worst_band"] == 0.10
        assert sh["within_band"] and sh["worst_within_band"]
        assert abs(sh["lateral_stress_error_mean"]) < 0.02, sh["lateral_stress_error_mean"]
        assert sh["lateral_stress_error_max_abs"] < 0.10, sh["lateral_stress_error_max_abs"]
        # round: within the tolerance, and shear does not make it much less round
        assert sh["round_within_tolerance"] and sh["out_of_roundness_max"] < 0.15, sh["out_of_roundness_max"]
        assert sh["out_of_roundness_growth"] < 0.05, sh["out_of_roundness_growth"]
        # the membrane stayed closed: every corner on both its staves, every grain inside
        assert sh["corners_closed"] and sh["corner_margin_min_m"] > 0.25 * sh["stave_half_width_m"], sh["corner_margin_min_m"]
        assert test["grains_outside_membrane"] == 0
        assert sh["final_axial_strain"] == pytest.approx(0.15, abs=0.005)
        assert 0 < sh["inertial_number_mean"] < 5e-3

        run_dir = Path(test["run_dir"])
        deck = (run_dir / "triaxial.in").read_text()
        assert deck.count("mesh/surface/stress/servo file") == STAVES
        hist = pd.read_csv(run_dir / "history.csv")
        r = hist[[f"Rw{k}" for k in range(STAVES)]].to_numpy()
        g = curves[curves["sigma3_Pa"] == s3]
        # volume from the membrane polygon (sum r_k L_k / 2 x height), not a bounding box
        row = hist[hist["step"] == test["steps"]["consolidation"] + test["steps"]["rest"]].index[0]
        area = 0.5 * float((r[row] * cyl.polygon_sides(r[row : row + 1])[0]).sum())
        assert test["consolidated"]["volume_m3"] == pytest.approx(area * test["consolidated"]["height_m"], rel=1e-9)
        assert g["volume_m3"].iloc[0] == pytest.approx(test["consolidated"]["volume_m3"], rel=1e-12)
        # every grain inside every stave plane at the end (none escaped through a corner)
        final = read_dump(run_dir / "final.dump")
        final = final[final["step"] == final["step"].max()]
        xyz, rad = final[["x_m", "y_m", "z_m"]].to_numpy(), final["radius_m"].to_numpy()
        for k, t in enumerate(cyl.stave_angles(STAVES)):
            reach = xyz[:, 0] * math.cos(t) + xyz[:, 1] * math.sin(t) + rad
            assert reach.max() < r[-1, k] + 0.5 * rad.min(), (s3, k)
        assert np.abs(xyz[:, 2]).max() < 0.5 * g["height_m"].iloc[-1]


@pytest.mark.engine
def test_more_grain_friction_gives_larger_peak_friction_angle_in_the_cylinder(
    low_mu: tuple[dict[str, Any], Path], high_mu: tuple[dict[str, Any], Path]
) -> None:
    low, high = low_mu[0], high_mu[0]
    assert high["friction_angle_peak_deg"] > low["friction_angle_peak_deg"] + 3.0, (
        low["friction_angle_peak_deg"], high["friction_angle_peak_deg"],
    )
    assert 10.0 < low["friction_angle_peak_deg"] < high["friction_angle_peak_deg"] < 55.0
    for lo, hi in zip(low["states"], high["states"]):
        assert hi["peak_deviator_Pa"] > lo["peak_deviator_Pa"]
    assert all(t["lost_grains"] == 0 and t["shear"]["within_band"] for t in low["tests"])


# ---------------------------------------------------------------- no engine needed
def test_cylinder_render_writes_staves_around_the_axis(tmp_path: Path) -> None:
    study = make_study()
    triaxial.render(study, tmp_path, 1)
    d = tmp_path / "triaxial" / "s1_5000"
    deck = (d / "triaxial.in").read_text()
    assert deck.count("all mesh/surface/stress/servo file") == STAVES and "kp 1.0 ki 200.0" in deck
    assert "region insreg cylinder z 0.0 0.0" in deck
    assert "CYLINDER_CONSOLIDATED" in deck and "meshes w0 w1 w2" in deck
    radius = 0.5 * 0.075
    half_side = radius * math.tan(math.pi / STAVES)
    for k, t in enumerate(cyl.stave_angles(STAVES)):
        n = np.array([math.cos(t), math.sin(t), 0.0])
        with np.errstate(over="ignore"):
            m = meshio.read(d / f"w{k}.stl", file_format="stl")
        pts = m.points
        assert np.allclose(pts @ n, radius)  # the stave lies in its plane n_k . x = R0
        tangential = pts @ np.array([-n[1], n[0], 0.0])
        assert np.ptp(tangential) == pytest.approx(2 * (half_side + cyl.STAVE_CORNER_ALLOWANCE * radius))
        tri = pts[m.cells_dict["triangle"][0]]
        normal = np.cross(tri[1] - tri[0], tri[2] - tri[0])
        assert float(normal @ n) < 0  # facing the specimen
        assert f"axis {float(n[0])!r} {float(n[1])!r} 0.0 target_val v_Tw{k} " in deck
    servo = json.loads((tmp_path / "triaxial" / "servo.json").read_text())
    assert servo["cylinder"]["staves"] == STAVES and "sum_k F_k / sum_k A_k" in servo["law"]["stress_measurement"]


def test_polygon_geometry_and_roundness() -> None:
    n, r0 = 12, 0.03
    t = cyl.stave_angles(n)
    regular = np.full((1, n), r0)
    assert np.allclose(cyl.polygon_sides(regular), 2 * r0 * math.tan(math.pi / n))
    assert 0.5 * float((regular * cyl.polygon_sides(regular)).sum()) == pytest.approx(cyl.polygon_area(r0, n))
    # a translated regular polygon is round; its offset is the translation
    shifted = r0 + 0.002 * np.cos(t) - 0.001 * np.sin(t)
    mean, oor, offset = cyl.roundness(shifted[None, :])
    assert oor[0] == pytest.approx(0.0, abs=1e-12) and offset[0] == pytest.approx(math.hypot(0.002, 0.001))
    # corners: a regular polygon leaves the whole allowance; a stave pulled in past it opens a gap
    hw = cyl.stave_half_width(r0, n)
    assert cyl.corner_margin(regular, hw)[0] == pytest.approx(hw - r0 * math.tan(math.pi / n))
    dented = regular.copy()
    dented[0, 0] -= 0.6 * r0
    assert cyl.corner_margin(dented, hw)[0] < 0
    pts = np.array([[0.0, 0.0, 0.0], [r0 * 1.01, 0.0, 0.0], [0.0, -0.99 * r0, 0.0]])
    assert cyl.grains_outside(pts, regular[0]) == 1
    # an ellipse-like (mode 2) polygon is not
    oval = r0 * (1 + 0.05 * np.cos(2 * t))
    assert cyl.roundness(oval[None, :])[1][0] == pytest.approx(0.10)


def test_staves_narrower_than_two_grains_refused() -> None:
    # 75 mm across, largest grain 9 mm: 13 staves are 2.06 grains wide, 14 are 1.9
    triaxial.plan_cell(make_study(cylinder={"staves": 13}), 1, 5000.0)
    with pytest.raises(ConfigError, match=r"triaxial\.cylinder\.staves = 14: .*allowed range 6 to 13 staves"):
        triaxial.plan_cell(make_study(cylinder={"staves": 14}), 1, 5000.0)


def test_cylinder_fields_validated_and_cube_is_the_default() -> None:
    d = copy.deepcopy(BASE)
    cube = study_from_dict(d)
    assert cube.triaxial.cell == "cube"
    # dumps read back (as sweep cases are): a cube's dump carries no cylinder table, a cylinder's does
    dumped = cube.model_dump(mode="json")
    assert "cylinder" not in dumped["triaxial"] and study_from_dict(dumped) == cube
    cylinder = make_study()
    assert cylinder.model_dump(mode="json")["triaxial"]["cylinder"]["staves"] == STAVES
    assert study_from_dict(cylinder.model_dump(mode="json")) == cylinder
    # the cost estimate counts the cylinder's grains (polygon, not square, cross-section)
    from regomech.experiments.cost import estimate_cost
    ratio = estimate_cost(cylinder).steps[-1].grains / estimate_cost(cube).steps[-1].grains
    assert ratio == pytest.approx(STAVES * math.tan(math.pi / STAVES) / 4)
    for update, field in (
        ({"cell": "cylinder", "cylinder": {"staves": 4}}, r"triaxial\.cylinder\.staves.*>= 6 and <= 48"),
        ({"cell": "cylinder", "cylinder": {"roundness_tolerance": 0.0}}, r"triaxial\.cylinder\.roundness_tolerance"),
        ({"cell": "cylinder", "cylinder": {"radial_stress_worst_band": 2.0}}, r"triaxial\.cylinder\.radial_stress_worst_band"),
        ({"cell": "prism"}, r"triaxial\.cell"),
        ({"cylinder": {"staves": 12}}, r"triaxial\.cylinder is read only with triaxial\.cell = 'cylinder'"),
    ):
        d = copy.deepcopy(BASE)
        d["triaxial"].update(update)
        with pytest.raises(ConfigError, match=field):
            study_from_dict(d)


def test_failed_cylinder_checks_fail_the_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A test whose radial stress, roundness or membrane check failed makes run() raise, naming
    the field of each band (the cells are replaced by fabricated results: no engine)."""
    study = make_study()

    def fake_cell(plan: Any, *args: Any) -> tuple[pd.DataFrame, dict[str, Any]]:
        curve = pd.DataFrame({"sigma3_Pa": [plan.sigma3_Pa] * 3, "axial_strain": [0.0, 0.01, 0.02],
                              "deviator_stress_Pa": [0.0, 1.0, 2.0], "volumetric_strain": [0.0, 0.0, 0.0]})
        sh = {"within_band": True, "lateral_stress_error_mean": 0.0, "lateral_stress_band": 0.05,
              "worst_within_band": plan.index != 1, "lateral_stress_error_max_abs": 0.2, "radial_stress_worst_band": 0.1,
              "round_within_tolerance": plan.index != 2, "out_of_roundness_max": 0.3, "roundness_tolerance": 0.15,
              "corners_closed": True, "corner_margin_min_m": 0.01, "stave_half_width_m": 0.03}
        rep = {"cell": "cylinder", "sigma3_Pa": plan.sigma3_Pa, "lost_grains": 0, "inserted_grains": 400,
               "grains_outside_membrane": 3 if plan.index == 2 else 0, "shear": sh}
        return curve, rep

    monkeypatch.setattr(triaxial, "_run_cell", fake_cell)
    monkeypatch.setattr(triaxial, "plot_stress_strain", lambda *a, **k: None)
    with pytest.raises(EngineError) as err:
        triaxial.run(study, tmp_path, Engine.from_config(study.engine), None, tmp_path / "fill")
    msg = str(err.value)
    assert "sigma3 = 5000 Pa: worst radial stress error" in msg and "radial_stress_worst_band" in msg
    assert "sigma3 = 20000 Pa: out-of-roundness" in msg and "roundness_tolerance" in msg
    assert "sigma3 = 20000 Pa: the membrane opened: 3 grains outside" in msg
    assert (tmp_path / "triaxial" / "curves.csv").is_file() and not (tmp_path / "triaxial" / "strength.json").exists()
