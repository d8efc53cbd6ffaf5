"""Study validation: every kind of bad input gives one clear error and nothing is rendered."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from regomech.study.models import MAX_RAYLEIGH_FRACTION
from regomech.study.load import load_study, study_from_dict
from regomech.errors import ConfigError

from conftest import STUDIES

GOOD = {
    "name": "t",
    "grains": {"size": {"kind": "discrete", "radii_m": [0.004, 0.005], "mass_fractions": [0.5, 0.5]}},
    "bed": {"length_m": 0.1, "width_m": 0.08, "fill_height_m": 0.04},
}


def _with(path: str, value: object) -> dict:
    import copy

    d = copy.deepcopy(GOOD)
    keys = path.split(".")
    cur = d
    for k in keys[:-1]:
        cur = cur.setdefault(k, {})
    cur[keys[-1]] = value
    return d


def test_quickstart_is_valid() -> None:
    study = load_study(STUDIES / "quickstart.toml")
    assert study.gravity_ms2 == pytest.approx(9.81)
    assert 0 < study.dt_s() <= MAX_RAYLEIGH_FRACTION * study.rayleigh_time_s()


@pytest.mark.parametrize(
    "path,value,expect",
    [
        ("contact.frictoin", 0.5, "contact.frictoin: unknown key"),
        ("contact.friction", "high", "contact.friction"),
        ("contact.friction", 3.0, "allowed: >= 0.0 and <= 2.0"),
        ("contact.poisson_ratio", 0.7, "contact.poisson_ratio"),
        ("gravity", "jupiter", "gravity"),
        ("gravity", 500.0, "0.01-100 m/s2"),
        ("grains.size.mass_fractions", [0.5, 0.4], "sum to 0.9"),
        ("grains.size.radii_m", [0.004], "same length"),
        ("grains.shape", {"kind": "multisphere", "n_spheres": 2, "aspect_ratio": 2.5}, "aspect_ratio"),
        ("bed.target_porosity", 0.4, None),  # valid alone; used with density below
        ("timestep", {"mode": "explicit"}, "needs dt_s"),
        ("contact", {"rolling_model": "off", "rolling_friction": 0.2}, "rolling_friction must be 0"),
        ("engine.ranks", 0, "engine.ranks"),
        ("name", "a b; shell rm -rf /", "name"),
    ],
)
def test_bad_values_are_named(path: str, value: object, expect: str | None) -> None:
    data = _with(path, value)
    if expect is None:
        study_from_dict(data)
        return
    with pytest.raises(ConfigError) as info:
        study_from_dict(data, source="case.toml")
    msg = str(info.value)
    assert "case.toml" in msg
    assert expect in msg, msg


def test_inconsistent_values() -> None:
    data = _with("bed.target_porosity", 0.4)
    data["bed"]["target_bulk_density_kgm3"] = 1600.0
    with pytest.raises(ConfigError, match="not both"):
        study_from_dict(data)
    data = _with("bed.layers", [{"name": "a", "thickness_m": 0.01}, {"name": "b", "thickness_m": 0.01}])
    with pytest.raises(ConfigError, match="layer thicknesses sum to 0.02 m but fill_height_m is 0.04"):
        study_from_dict(data)


def test_explicit_step_above_stable_limit() -> None:
    ok = study_from_dict(_with("timestep", {"mode": "explicit", "dt_s": 1e-6}))
    limit = MAX_RAYLEIGH_FRACTION * ok.rayleigh_time_s()
    with pytest.raises(ConfigError) as info:
        study_from_dict(_with("timestep", {"mode": "explicit", "dt_s": 2 * limit}))
    assert "timestep.dt_s" not in str(info.value) or "stable limit" in str(info.value)
    assert "stable limit" in str(info.value)
    assert f"{limit:.4g}" in str(info.value)


def test_rayleigh_time_known_value() -> None:
    # field notes: r = 7 mm, E = 5 MPa, nu = 0.3, rho = 2600 -> about 8.7e-4 s
    from regomech.study.models import rayleigh_time_s

    assert rayleigh_time_s(0.007, 2600, 5e6, 0.3) == pytest.approx(8.7e-4, rel=0.03)


def test_gravity_presets() -> None:
    for name, g in [("earth", 9.81), ("mars", 3.71), ("moon", 1.62)]:
        assert study_from_dict(_with("gravity", name)).gravity_ms2 == g
    assert study_from_dict(_with("gravity", 2.5)).gravity_ms2 == 2.5


def test_lognormal_bins_sum_to_one() -> None:
    s = study_from_dict(_with("grains.size", {"kind": "lognormal", "median_radius_m": 0.005, "sigma": 0.2, "n_bins": 4}))
    bins = s.grains.bins()
    assert len(bins) == 4
    assert sum(f for _, f in bins) == pytest.approx(1.0)
    radii = [r for r, _ in bins]
    assert radii == sorted(radii) and radii[0] < 0.005 < radii[-1]


def test_bad_toml_file(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("name = 'x'\n[contact\nfriction = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_study(p)
    with pytest.raises(ConfigError, match="cannot read"):
        load_study(tmp_path / "missing.toml")


def test_cli_render_refuses_bad_study_and_writes_nothing(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("name = 'x'\n[contact]\nfriction = -1.0\n")
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "regomech.cli.main", "render", str(p), "--out", str(out)],
        capture_output=True, text=True,
    )
    assert proc.returncode == 2
    assert "contact.friction" in proc.stderr
    assert not out.exists()


def test_extends_merges_over_the_base(tmp_path: Path) -> None:
    (tmp_path / "base.toml").write_text("name = 'base'\ngravity = 'earth'\n[contact]\nfriction = 0.4\nrestitution = 0.5\n")
    (tmp_path / "child.toml").write_text("extends = 'base.toml'\nname = 'child'\n[contact]\nfriction = 0.7\n")
    s = load_study(tmp_path / "child.toml")
    assert s.name == "child" and s.contact.friction == 0.7 and s.contact.restitution == 0.5
    (tmp_path / "loop.toml").write_text("extends = 'loop.toml'\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_study(tmp_path / "loop.toml")


def test_all_shipped_studies_validate() -> None:
    for path in sorted(STUDIES.glob("*.toml")):
        load_study(path)


def test_cohesion_too_strong_for_the_stiffness_is_refused() -> None:
    """5e5 J/m3 on 5 MPa grains did not settle in a fill; 4e5 (the loop's upper bound) runs."""
    with pytest.raises(ConfigError, match=r"contact\.cohesion_energy_density_Jm3 = 5e\+05 J/m3 .*allowed range \[0, 4\.5"):
        study_from_dict({"contact": {"cohesion_energy_density_Jm3": 5e5}})
    # (the contacts of so cohesive soft grains overlap by about 24 %: accepted explicitly here)
    study_from_dict({"contact": {"cohesion_energy_density_Jm3": 4e5}, "overlap": {"max_ratio": 0.4}})
    study_from_dict({"contact": {"cohesion_energy_density_Jm3": 5e5, "youngs_modulus_Pa": 5e7}})
    layered = {"bed": {"length_m": 0.3, "width_m": 0.1, "fill_height_m": 0.04, "layers": [
        {"name": "crust", "thickness_m": 0.02, "contact": {"cohesion_energy_density_Jm3": 9e5}},
        {"name": "base", "thickness_m": 0.02}]}}
    with pytest.raises(ConfigError, match=r"bed\.layers\[crust\]\.contact\.cohesion_energy_density_Jm3"):
        study_from_dict(layered)
