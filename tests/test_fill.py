"""Real bed fills (~1k grains): no grains lost, settled, physical and self-consistent densities."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from regomech.study.load import study_from_dict
from regomech.engine.liggghts import Engine
from regomech.experiments.fill import run_fill

# engine tests are marked by the fixtures they use (conftest.pytest_collection_modifyitems)

GRAINS = {"density_kgm3": 2600.0, "size": {"kind": "discrete", "radii_m": [0.004, 0.005], "mass_fractions": [0.5, 0.5]}}


def _layered() -> dict:
    return {
        "name": "layered",
        "grains": GRAINS,
        "bed": {
            "length_m": 0.12, "width_m": 0.08, "fill_height_m": 0.07, "seed": 77,
            "layers": [
                {"name": "loose", "thickness_m": 0.035},
                {"name": "crust", "thickness_m": 0.035, "fill_friction": 0.0},
            ],
        },
    }


@pytest.fixture(scope="module")
def layered_bed(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("layered")
    report = run_fill(study_from_dict(_layered()), out, engine)
    return report, out


def test_no_grains_lost_and_settled(layered_bed: tuple[dict, Path]) -> None:
    report, out = layered_bed
    assert 800 <= report["n_grains"] <= 2500
    assert report["lost_grains"] == 0
    assert report["n_grains"] == report["inserted_grains"]
    assert report["settled"], (report["kinetic_energy_J"], report["settle_threshold_J"])
    assert report["kinetic_energy_J"] < report["settle_threshold_J"]
    assert (out / "fill" / "bed.restart").stat().st_size > 0
    assert json.loads((out / "fill" / "bed.json").read_text())["n_grains"] == report["n_grains"]


def test_density_physical_and_consistent(layered_bed: tuple[dict, Path]) -> None:
    report, _ = layered_bed
    rho_p = GRAINS["density_kgm3"]
    # random packings of spheres: solid fraction between random loose (~0.55) and close (~0.64)
    assert 0.52 < report["solid_fraction"] < 0.67
    assert report["bulk_density_kgm3"] == pytest.approx((1 - report["porosity"]) * rho_p, rel=1e-5)  # dump precision
    # mass conservation: the grains' mass over the box section gives a height close to the surface
    area = 0.12 * 0.08
    h_from_mass = report["total_mass_kg"] / (area * report["bulk_density_kgm3"])
    assert h_from_mass == pytest.approx(report["surface_height_m"], rel=0.15)


def test_denser_layer_is_measurably_denser(layered_bed: tuple[dict, Path]) -> None:
    report, _ = layered_bed
    loose, crust = report["layers"]
    assert loose["name"] == "loose" and crust["name"] == "crust"
    assert loose["n_grains"] > 100 and crust["n_grains"] > 100
    assert crust["bulk_density_kgm3"] > 1.03 * loose["bulk_density_kgm3"]
    assert loose["z_top_m"] == pytest.approx(crust["z_bottom_m"])


def test_calibrated_pour_reaches_target_density(engine: Engine, tmp_path: Path) -> None:
    # a plain pour of these grains gives about 1530 kg/m3; ask for a denser bed
    target = 1600.0
    study = study_from_dict(
        {
            "name": "compacted",
            "grains": GRAINS,
            "bed": {"length_m": 0.12, "width_m": 0.08, "fill_height_m": 0.045, "seed": 5, "target_bulk_density_kgm3": target},
        }
    )
    report = run_fill(study, tmp_path, engine)
    assert report["lost_grains"] == 0
    comp = report["compaction"]
    assert comp["calibration_fills"], "no calibration fill was run"
    assert abs(report["layers"][0]["bulk_density_kgm3"] - target) <= comp["tolerance"] * target
    # denser than the first pour at the study's friction: the calibration did something
    first = comp["calibration_fills"][0]
    assert first["pour_friction"] == pytest.approx(0.5)
    assert comp["pour_friction"]["soil"] < 0.5


def test_multisphere_clumps_fill(engine: Engine, tmp_path: Path) -> None:
    study = study_from_dict(
        {
            "name": "clumps",
            "grains": {"density_kgm3": 2600.0, "size": {"kind": "discrete", "radii_m": [0.0045], "mass_fractions": [1.0]},
                       "shape": {"kind": "multisphere", "n_spheres": 2, "aspect_ratio": 1.6}},
            "bed": {"length_m": 0.1, "width_m": 0.08, "fill_height_m": 0.03, "box_height_m": 0.12, "seed": 9},
        }
    )
    report = run_fill(study, tmp_path, engine)
    assert report["lost_grains"] == 0
    assert report["n_spheres"] == 2 * report["n_grains"]
    assert 0.45 < report["solid_fraction"] < 0.70
    assert report["bulk_density_kgm3"] == pytest.approx(report["solid_fraction"] * 2600.0, rel=1e-9)


def test_multisphere_refuses_several_ranks() -> None:
    from regomech.errors import ConfigError
    from regomech.experiments.fill import plan_fill

    study = study_from_dict({"grains": {"shape": {"kind": "multisphere", "n_spheres": 2, "aspect_ratio": 1.5}}})
    with pytest.raises(ConfigError, match="1 MPI rank"):
        plan_fill(study, ranks=2)


def test_cohesive_bed_fills(engine: Engine, tmp_path: Path) -> None:
    # SJKR cohesion puts 'tangential_reduce on' after the geometry words of every wall/gran
    study = study_from_dict(
        {"name": "cohesive", "grains": GRAINS, "contact": {"cohesion_energy_density_Jm3": 2e4},
         "bed": {"length_m": 0.1, "width_m": 0.08, "fill_height_m": 0.03, "box_height_m": 0.12, "seed": 3}}
    )
    report = run_fill(study, tmp_path, engine)
    deck = (tmp_path / "fill" / "fill.in").read_text()
    assert "primitive type 2 zplane 0.0 tangential_reduce on" in deck
    assert report["lost_grains"] == 0 and report["n_grains"] > 200


@pytest.mark.parametrize("model", ["off", "cdt", "epsd", "epsd3"])
def test_every_rolling_model_runs(engine: Engine, tmp_path: Path, model: str) -> None:
    contact = {"rolling_model": model, "rolling_friction": 0.0 if model == "off" else 0.1}
    study = study_from_dict(
        {"name": f"roll_{model}", "grains": GRAINS, "contact": contact,
         "bed": {"length_m": 0.08, "width_m": 0.06, "fill_height_m": 0.02, "box_height_m": 0.1, "seed": 3}}
    )
    report = run_fill(study, tmp_path, engine)
    assert report["lost_grains"] == 0 and report["n_grains"] > 50
