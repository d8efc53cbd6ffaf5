"""Cost is known before anything runs: estimates in plan/render/run, caps refuse runaway inputs."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from regomech.study.load import load_study
from regomech.experiments.cost import DEFAULT_CAPS, check_cost, cost_caps, estimate_cost
from regomech.errors import ConfigError

from conftest import STUDIES

BASE = STUDIES / "sweep_tiny.toml"


def _cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    full = dict(os.environ)
    full.update(env or {})
    return subprocess.run([sys.executable, "-m", "regomech.cli.main", *args], capture_output=True, text=True,
                          timeout=120, env=full)


def _study(tmp_path: Path, extra: str, base: Path = BASE, name: str = "s") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(f'extends = "{base}"\n{extra}')
    return path


def _fill_only(tmp_path: Path, extra: str) -> Path:
    base = tmp_path / "base.toml"
    base.write_text(BASE.read_text().split("[sweep]")[0])
    return _study(tmp_path, extra, base)


CASES = {
    "huge-grains": ('[bed]\nlength_m = 10.0\nwidth_m = 10.0\nfill_height_m = 0.05\nbox_height_m = 0.1\n'
                    '[grains]\nsize = { kind = "discrete", radii_m = [0.0005], mass_fractions = [1.0] }\n',
                    "grains > max_grains"),
    "tiny-dt": ('[timestep]\nmode = "explicit"\ndt_s = 1e-30\n', "steps > max_steps"),
    "huge-settle": ('[timestep]\nmode = "explicit"\ndt_s = 1e-9\n[bed]\nsettle_max_s = 1000.0\n', "1e+12 steps > max_steps"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_run_refuses_runaway_cost_and_renders_nothing(tmp_path: Path, name: str) -> None:
    extra, needle = CASES[name]
    out = tmp_path / "out"
    proc = _cli("run", str(_fill_only(tmp_path, extra)), "--out", str(out), "-q")
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr and "--no-cost-limits" in proc.stderr
    assert "\n" not in proc.stderr.strip()
    assert not out.exists(), "nothing may be written before the refusal"


def test_dig_typed_in_ms_is_refused_by_the_wall_time(tmp_path: Path) -> None:
    path = _study(tmp_path, "[wheel]\ndig_s = 10000.0\n", STUDIES / "quickstart.toml")
    proc = _cli("run", str(path), "--out", str(tmp_path / "o"), "-q")
    assert proc.returncode == 2, proc.stderr
    assert "step wheel" in proc.stderr and "walltime_s" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_plan_and_render_print_the_estimate(tmp_path: Path) -> None:
    proc = _cli("plan", str(BASE))
    assert proc.returncode == 0 and "estimated cost:" in proc.stdout and "core-hours" in proc.stdout
    proc = _cli("render", str(_fill_only(tmp_path, "")), "--out", str(tmp_path / "r"))
    assert proc.returncode == 0 and "estimated cost: ~" in proc.stdout and "grains" in proc.stdout


def test_huge_lhs_is_refused_with_its_count(tmp_path: Path) -> None:
    path = tmp_path / "lhs.toml"
    path.write_text(BASE.read_text().split("[sweep]")[0]
                    + '[sweep]\nmode = "lhs"\nsamples = 100000\nseed = 1\n[sweep.parameters]\n"contact.friction" = [0.3, 0.6]\n')
    proc = _cli("plan", str(path))
    assert proc.returncode == 2 and "100000 cases, above max_cases = 5000" in proc.stderr


def test_caps_from_environment_and_user_config(tmp_path: Path) -> None:
    assert cost_caps({"HOME": str(tmp_path)}) == DEFAULT_CAPS
    conf = tmp_path / "regomech" / "engine.toml"
    conf.parent.mkdir()
    conf.write_text("[limits]\nmax_grains = 100\n")
    caps = cost_caps({"XDG_CONFIG_HOME": str(tmp_path), "REGOMECH_MAX_STEPS": "5000"})
    assert caps["max_grains"] == 100 and caps["max_steps"] == 5000
    est = estimate_cost(load_study(_fill_only(tmp_path, "")))
    with pytest.raises(ConfigError, match=r"~203 grains > max_grains 100; step fill: 1 s / dt .* steps > max_steps 5000"):
        check_cost(est, caps)
    with pytest.raises(ConfigError, match="REGOMECH_MAX_STEPS"):
        cost_caps({"REGOMECH_MAX_STEPS": "-1", "HOME": str(tmp_path)})


def test_override_flag_and_estimates_of_shipped_studies(tmp_path: Path) -> None:
    est = estimate_cost(load_study(_fill_only(tmp_path, "")))
    assert 150 < est.grains < 300  # the tiny fill has 196 grains
    check_cost(est, DEFAULT_CAPS)
    for study in ("quickstart.toml", "sweep_tiny.toml", "mer_wheel_jsc1a.toml", "triaxial_jsc1a.toml"):
        check_cost(estimate_cost(load_study(STUDIES / study)), DEFAULT_CAPS)  # every shipped study is allowed
    proc = _cli("run", str(_fill_only(tmp_path, '[timestep]\nmode = "explicit"\ndt_s = 1e-30\n')), "--out",
                str(tmp_path / "o"), "--no-cost-limits", "--ranks", "1", "-q",
                env={"REGOMECH_LIGGGHTS": "/bin/false"})
    assert "too expensive" not in proc.stderr and "is not LIGGGHTS" in proc.stderr  # past the caps, stopped later
