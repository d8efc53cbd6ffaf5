"""Issue 13 item 6: what the validator allows the engine runs, and a bed whose physics went wrong fails.

Young's modulus above 1e9 Pa renders ``hard_particles yes`` (LIGGGHTS refuses it otherwise),
booleans are not numbers, and an unsettled, over-dense or leaking final bed fails the fill.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from regomech.study.load import load_study, study_from_dict
from regomech.engine.liggghts import Engine
from regomech.errors import ConfigError, EngineError
from regomech.experiments.fill import REJECTED_BED_JSON, bed_physics_problems, plan_fill, run_fill

from conftest import STUDIES

BASE = (STUDIES / "sweep_tiny.toml").read_text().split("[sweep]")[0]


def _study(tmp_path: Path, extra: str) -> Path:
    (tmp_path / "base.toml").write_text(BASE)
    path = tmp_path / "s.toml"
    path.write_text(f'extends = "base.toml"\n{extra}')
    return path


@pytest.mark.parametrize("data, field", [
    ({"contact": {"friction": True}}, "contact.friction"),
    ({"bed": {"length_m": False}}, "bed.length_m"),
    ({"engine": {"ranks": True}}, "engine.ranks"),
    ({"wheel": {"geometry": {"diameter_m": True}}}, "wheel.geometry.diameter_m"),
    ({"triaxial": {"confining_pressures_Pa": [True, 5e3]}}, "triaxial.confining_pressures_Pa"),
    ({"testbed": {"slip": True}}, "testbed.slip"),
])
def test_booleans_are_not_numbers(data: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=rf"{field}.*a boolean \(\w+\) where a number is expected"):
        study_from_dict(data)


def test_toml_ints_still_work_for_float_fields(tmp_path: Path) -> None:
    study = load_study(_study(tmp_path, "gravity = 10\n[contact]\nfriction = 1\n[engine]\nranks = 2\n"))
    assert study.gravity_ms2 == 10.0 and study.contact.friction == 1.0 and study.engine.ranks == 2
    assert isinstance(study.contact.friction, float)


@pytest.mark.parametrize("youngs, hard", [(5e6, False), (1e9, False), (2e9, True), (9e11, True)])
def test_hard_particles_rendered_above_1e9(youngs: float, hard: bool, tmp_path: Path) -> None:
    study = load_study(_study(tmp_path, f"[contact]\nyoungs_modulus_Pa = {youngs!r}\n"))
    text = plan_fill(study).deck.text
    assert ("hard_particles yes" in text) is hard


def test_stiff_grains_fill_in_liggghts(engine: Engine, tmp_path: Path) -> None:
    """The allowed range (< 1e12) runs: 2e9 Pa grains fill and settle (LIGGGHTS refused them before)."""
    study = load_study(_study(tmp_path, "[contact]\nyoungs_modulus_Pa = 2e9\n"))
    report = run_fill(study, tmp_path / "out", engine)
    assert report["settled"] and report["lost_grains"] == 0
    assert "hard_particles yes" in (tmp_path / "out" / "fill" / "fill.in").read_text()


def test_unsettled_bed_fails_the_fill(engine: Engine, tmp_path: Path) -> None:
    """A fill that runs out of settling time is an EngineError naming the kinetic energy, and
    leaves no bed.json (so no later step or sweep case takes it as a finished bed)."""
    study = load_study(_study(tmp_path, "[bed]\nsettle_max_s = 0.02\n"))
    with pytest.raises(EngineError, match=r"not settled: kinetic energy .* J is above the threshold"):
        run_fill(study, tmp_path / "out", engine)
    fill = tmp_path / "out" / "fill"
    assert not (fill / "bed.json").exists() and (fill / REJECTED_BED_JSON).is_file()


@pytest.mark.parametrize("report, needle", [
    ({"settled": False, "kinetic_energy_J": 1e-3, "settle_threshold_J": 1e-6, "solid_fraction": 0.6, "lost_grains": 0},
     "not settled"),
    ({"settled": True, "solid_fraction": 0.769, "lost_grains": 0}, "solid fraction 0.769 is above 0.74"),
    ({"settled": True, "solid_fraction": 0.6, "lost_grains": 3, "inserted_grains": 200}, "3 of 200 grains were lost"),
])
def test_bed_physics_problems_name_the_figure(report: dict, needle: str) -> None:
    problems = bed_physics_problems(report)
    assert len(problems) == 1 and needle in problems[0]


def test_a_good_bed_has_no_problems() -> None:
    assert bed_physics_problems({"settled": True, "solid_fraction": 0.6, "lost_grains": 0}) == []
