"""A triaxial core taken from the study's filled bed (triaxial.specimen = "core") with the real engine.

One small bed (the grains of tests/test_triaxial.py, 0.10 x 0.10 m, about 2500 grains, poured
with friction 0.5: about 8 s) and one core 60 mm across and as tall (about 390 grains, centres
inside), tested in the 12-stave cylinder at sigma3 = 5 and 20 kPa with the grains' own friction
(about 20 s a test on one core, LIGGGHTS 3.8.0). Measured: core 1718 kg/m3 against the bed's
1692 (+1.5 %; +1.3 % against the bed's grid-sampled density inside the same cylinder, the
centre rule's effect); radial-stress error worst 1.3 %; out-of-roundness at most 13 % at 5 kPa.
"""
from __future__ import annotations

import copy
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from regomech.engine.liggghts import Engine
from regomech.errors import ConfigError
from regomech.experiments import triaxial
from regomech.experiments import triaxial_core as tc
from regomech.experiments.fill import DUMP_NAME, run_fill
from regomech.io.dump import read_dump
from regomech.study.identity import case_id
from regomech.study.load import study_from_dict
from regomech.study.models import Study

from test_triaxial import BASE, SIGMA3

CORE_WIDTH = 0.06
CLEARANCE = 2.0


def core_dict(**core: Any) -> dict[str, Any]:
    d = copy.deepcopy(BASE)
    d["bed"] = {"seed": 2024, "length_m": 0.1, "width_m": 0.1, "fill_height_m": 0.11, "settle_max_s": 2.0}
    d["triaxial"].pop("consolidation_friction")  # the core keeps its fabric: consolidated with friction 0.5
    d["triaxial"].update({
        "cell": "cylinder", "specimen": "core", "sample_width_m": CORE_WIDTH,
        "core": {"clearance_grains": CLEARANCE, **core},
    })
    return d


def core_study(**core: Any) -> Study:
    return study_from_dict(core_dict(**core))


@pytest.fixture(scope="module")
def cored(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("core")
    study = core_study()
    run_fill(study, out, engine, None)
    return triaxial.run(study, out, engine, None, out / "fill"), out


# ---------------------------------------------------------------- engine runs
@pytest.mark.engine
def test_cored_specimen_has_the_beds_density(cored: tuple[dict[str, Any], Path]) -> None:
    result, out = cored
    core = json.loads((out / "triaxial" / tc.CORE_RECORD).read_text())
    bed = json.loads((out / "fill" / "bed.json").read_text())
    assert result["core"] == core and result["cell"]["specimen"] == "core"
    # the core's bulk density (grain mass / pi R^2 H) matches the bed's within 2 %
    assert core["bed_bulk_density_kgm3"] == bed["bulk_density_kgm3"]
    assert core["core_bulk_density_kgm3"] == pytest.approx(bed["bulk_density_kgm3"], rel=0.02), core
    # and the bed's own (grid-sampled) density inside the same cylinder: the centre rule's effect is small
    assert abs(core["centre_rule_effect"]) < 0.02, core["centre_rule_effect"]
    assert core["bed_bulk_density_in_core_kgm3"] == pytest.approx(bed["bulk_density_kgm3"], rel=0.02)
    radius, height = 0.5 * CORE_WIDTH, CORE_WIDTH
    assert core["core_volume_m3"] == pytest.approx(math.pi * radius**2 * height)
    assert core["core_bulk_density_kgm3"] == pytest.approx(core["mass_kg"] / core["core_volume_m3"])
    # the grains are the bed's whose centres are inside the core, at their positions (shifted to the axis)
    atoms = read_dump(out / "fill" / DUMP_NAME)
    atoms = atoms[atoms["step"] == atoms["step"].max()]
    z0, z1 = core["z_range_m"]
    assert z0 == pytest.approx(CLEARANCE * 2 * 0.0045) and z1 - z0 == pytest.approx(height)
    inside = atoms[(np.hypot(atoms["x_m"], atoms["y_m"]) <= radius) & atoms["z_m"].between(z0, z1)]
    assert core["n_grains"] == len(inside) > 300
    cell_dir = out / "triaxial" / f"s1_{int(SIGMA3[0])}"
    data = pd.read_csv(cell_dir / tc.CORE_DATA, sep=" ", skiprows=11, header=None,
                       names=["id", "type", "diameter", "density", "x", "y", "z"])
    expected = inside[["x_m", "y_m", "z_m"]].to_numpy() - [0.0, 0.0, 0.5 * (z0 + z1)]
    got = data[["x", "y", "z"]].to_numpy()
    assert np.allclose(got[np.lexsort(got.T)], expected[np.lexsort(expected.T)], rtol=0, atol=1e-12)
    assert sorted(data["diameter"]) == pytest.approx(sorted(2 * inside["radius_m"]))
    # both sides of the cut are recorded; the cell starts around them (no grain touches a wall)
    assert core["grains_cut_kept"] > 0 and core["grains_cut_left_out"] > 0
    assert core["cell_start"]["stave_apothem_m"] == pytest.approx(radius + 0.0045 + tc.START_GAP_RADII * 0.0035)


@pytest.mark.engine
def test_cored_run_passes_the_cell_checks(cored: tuple[dict[str, Any], Path]) -> None:
    result, out = cored
    n = result["core"]["n_grains"]
    assert [t["sigma3_Pa"] for t in result["tests"]] == list(SIGMA3)
    for test in result["tests"]:
        s3, sh = test["sigma3_Pa"], test["shear"]
        assert test["specimen"] == "core"
        # every cored grain in the cell, none lost or outside the membrane
        assert test["inserted_grains"] == test["n_grains"] == test["expected_grains"] == n
        assert test["lost_grains"] == 0 and test["grains_outside_membrane"] == 0
        assert test["consolidated"]["sigma_r_Pa"] == pytest.approx(s3, rel=0.03)
        assert test["consolidated"]["sigma_zz_Pa"] == pytest.approx(s3, rel=0.03)
        # sigma3 held during shear (mean within 5 %, worst within 10 %), round, membrane closed
        assert sh["within_band"] and abs(sh["lateral_stress_error_mean"]) < 0.05
        assert sh["worst_within_band"] and sh["lateral_stress_error_max_abs"] < 0.10
        assert sh["round_within_tolerance"] and sh["out_of_roundness_max"] < 0.15, sh["out_of_roundness_max"]
        assert sh["corners_closed"] and sh["corner_margin_min_m"] > 0
        assert sh["final_axial_strain"] == pytest.approx(0.15, abs=0.005)
        deck = (Path(test["run_dir"]) / "triaxial.in").read_text()
        assert "read_data core.data" in deck and "insert/pack" not in deck
    assert 10.0 < result["friction_angle_peak_deg"] < 50.0


@pytest.mark.engine
def test_core_above_the_measured_surface_refused(cored: tuple[dict[str, Any], Path], tmp_path: Path) -> None:
    """Checked again before the cell runs, against the surface the fill measured."""
    _, out = cored
    bed_dir = tmp_path / "fill"
    shutil.copytree(out / "fill", bed_dir, ignore=shutil.ignore_patterns("calibration"))
    bed = json.loads((bed_dir / "bed.json").read_text())
    bed["surface_height_m"] = 0.09
    (bed_dir / "bed.json").write_text(json.dumps(bed))
    with pytest.raises(ConfigError, match=r"the filled bed's measured surface is 0\.09 m"):
        tc.take_core(core_study(), bed_dir)


# ---------------------------------------------------------------- no engine needed
@pytest.mark.parametrize(
    ("core", "width", "match"),
    [
        ({"centre_x_m": 0.02}, CORE_WIDTH, r"triaxial\.core\.centre_x_m = 0\.02 m .*allowed range -0\.002 to 0\.002 m"),
        ({"centre_y_m": -0.01}, CORE_WIDTH, r"triaxial\.core\.centre_y_m = -0\.01 m .*allowed range"),
        ({"base_height_m": 0.04}, CORE_WIDTH, r"triaxial\.core\.base_height_m = 0\.04 m: .*allowed range 0\.018 to 0\.032 m"),
        ({"base_height_m": 0.005}, CORE_WIDTH, r"triaxial\.core\.base_height_m = 0\.005 m"),
        ({}, 0.07, r"triaxial\.sample_width_m = 0\.07 m: .*allowed sample_width_m <= 0\.064 m"),
        ({"clearance_grains": 1.0}, CORE_WIDTH, r"triaxial\.core\.clearance_grains"),
    ],
)
def test_core_that_does_not_fit_the_bed_refused(core: dict[str, Any], width: float, match: str) -> None:
    d = core_dict(**core)
    d["triaxial"]["sample_width_m"] = width
    with pytest.raises(ConfigError, match=match):
        study_from_dict(d)


def test_core_fields_validated_and_poured_dumps_unchanged(tmp_path: Path) -> None:
    d = core_dict()
    d["triaxial"]["cell"] = "cube"
    d["triaxial"].pop("cylinder", None)
    with pytest.raises(ConfigError, match=r"triaxial\.cell = 'cube': a core .* set cell = 'cylinder'"):
        study_from_dict(d)
    d = copy.deepcopy(BASE)
    d["triaxial"]["core"] = {"centre_x_m": 0.0}
    with pytest.raises(ConfigError, match=r"triaxial\.core is read only with triaxial\.specimen = 'core'"):
        study_from_dict(d)
    d = core_dict()
    d["bed"]["fill_height_m"] = 0.08
    with pytest.raises(ConfigError, match=r"triaxial\.height_to_width = 1: .*needs a bed at least 0\.096 m deep"):
        study_from_dict(d)
    # a poured study's dump carries neither field (its case ID is what it was before cores existed)
    poured = study_from_dict(copy.deepcopy(BASE))
    assert poured.triaxial.specimen == "poured"
    dumped = poured.model_dump(mode="json")["triaxial"]
    assert "specimen" not in dumped and "core" not in dumped
    explicit = copy.deepcopy(BASE)
    explicit["triaxial"]["specimen"] = "poured"
    assert case_id(study_from_dict(explicit)) == case_id(poured)
    study = core_study()
    assert study_from_dict(study.model_dump(mode="json")) == study
    assert case_id(study) != case_id(study_from_dict(core_dict(centre_x_m=0.001)))
    # rendered before the fill: decks only; the staves start around the core (R + r_max)
    triaxial.render(study, tmp_path, 1, tmp_path / "fill")
    cell = tmp_path / "triaxial" / f"s1_{int(SIGMA3[0])}"
    deck = (cell / "triaxial.in").read_text()
    assert "read_data core.data" in deck and "create_box" not in deck and "insert/pack" not in deck
    assert not (cell / tc.CORE_DATA).exists()
    plan = triaxial.plan_cell(study, 1, SIGMA3[0])
    assert plan.radius_m == pytest.approx(0.5 * CORE_WIDTH + 0.0045 + tc.START_GAP_RADII * 0.0035)
    assert plan.height_m == pytest.approx(CORE_WIDTH + 2 * (0.0045 + tc.START_GAP_RADII * 0.0035))


def test_a_core_of_clumps_is_refused() -> None:
    """The bed's dump does not say which spheres share a clump: a core would cut clumps apart."""
    d = core_dict()
    d["grains"]["shape"] = {"kind": "multisphere", "n_spheres": 2, "aspect_ratio": 1.5}
    d["bed"].update({"length_m": 0.2, "width_m": 0.2, "fill_height_m": 0.15})  # room for the clumps' clearance
    with pytest.raises(ConfigError, match=r"specimen = \"core\" with grains.shape multisphere"):
        triaxial.plan_triaxial(study_from_dict(d))
