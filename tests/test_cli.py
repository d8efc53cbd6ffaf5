"""The command line: help, info, exit codes and one-line reasons, the quickstart end to end."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import STUDIES


def _cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess[str]:
    import os

    full_env = dict(os.environ)
    if env:
        full_env.update(env)
    return subprocess.run([sys.executable, "-m", "regomech.cli.main", *args], capture_output=True, text=True, env=full_env)


@pytest.mark.parametrize("cmd", [[], ["run"], ["render"], ["info"]])
def test_help(cmd: list[str]) -> None:
    proc = _cli(*cmd, "--help")
    assert proc.returncode == 0
    assert "usage: regomech" in proc.stdout


def test_info_reports_engine(engine) -> None:  # type: ignore[no-untyped-def]
    proc = _cli("info", "--json")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert "3.8" in info["liggghts_version"]
    assert info["executable"].endswith("liggghts")


def test_missing_engine_is_a_one_line_error(tmp_path: Path) -> None:
    proc = _cli("run", str(STUDIES / "quickstart.toml"), "--out", str(tmp_path / "o"), "-q",
                env={"REGOMECH_LIGGGHTS": "/nonexistent/liggghts"})
    assert proc.returncode == 3
    assert proc.stderr.startswith("regomech: ")
    assert "does not exist" in proc.stderr


def test_bad_ranks() -> None:
    proc = _cli("run", str(STUDIES / "quickstart.toml"), "--out", "/tmp/x", "--ranks", "0")
    assert proc.returncode == 2 and "--ranks" in proc.stderr


@pytest.mark.engine
@pytest.mark.slow
def test_quickstart_end_to_end(engine, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "qs"
    proc = _cli("run", str(STUDIES / "quickstart.toml"), "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    bed = json.loads((out / "fill" / "bed.json").read_text())
    assert bed["lost_grains"] == 0 and bed["settled"]
    assert "fill:" in proc.stdout
    expected = {
        "wheel": ["timeseries.csv", "summary.json", "torque_sinkage.png", "render.png"],
        "triaxial": ["curves.csv", "strength.json", "stress_strain.png", "mohr_coulomb.png", "servo.json"],
    }
    for step_dir, files in expected.items():
        for f in files:
            assert (out / step_dir / f).stat().st_size > 0, f


@pytest.mark.engine
def test_killed_run_resumes(engine, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """SIGKILL the runner during the wheel step; --resume keeps the fill and finishes the dig."""
    import os
    import signal
    import time

    study = tmp_path / "tiny.toml"
    study.write_text(
        'name = "tiny"\nsteps = ["fill", "wheel"]\n'
        '[overlap]\nmax_ratio = 0.15\n'  # soft grains under the wheel: about 6 % mean overlap
        '[grains]\nsize = { kind = "discrete", radii_m = [0.004, 0.005], mass_fractions = [0.5, 0.5] }\n'
        '[bed]\nlength_m = 0.24\nwidth_m = 0.08\nfill_height_m = 0.03\nbox_height_m = 0.17\nseed = 3\n'
        '[wheel]\neffective_mass_kg = 1.0\nspin_rate_rads = 4.0\nsettle_s = 0.1\ndig_s = 0.4\nrender = false\n'
        '[wheel.geometry]\ndiameter_m = 0.08\nwidth_m = 0.04\ngrouser_count = 10\ngrouser_height_m = 0.005\n'
        'grouser_thickness_m = 0.003\nmesh_size_m = 0.006\n'
    )
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "regomech.cli.main", "run", str(study), "--out", str(out), "-q"],
                            start_new_session=True)
    deadline = time.monotonic() + 120
    while not (out / "wheel" / "wheel_raw.txt").exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (out / "fill" / "step_done.json").is_file()
    assert not (out / "wheel" / "step_done.json").exists()
    restart_mtime = (out / "fill" / "bed.restart").stat().st_mtime_ns
    done = _cli("run", str(study), "--out", str(out), "-q", "--resume")
    assert done.returncode == 0, done.stderr[-2000:]
    assert (out / "fill" / "bed.restart").stat().st_mtime_ns == restart_mtime  # the fill was kept
    assert json.loads((out / "wheel" / "summary.json").read_text())["lost_grains"] == 0
    assert (out / "wheel" / "step_done.json").is_file()
    # another dig on the same fill inputs: --resume keeps the bed (its fill key) and digs again
    study.write_text(study.read_text().replace("dig_s = 0.4", "dig_s = 0.2"))
    again = _cli("run", str(study), "--out", str(out), "-q", "--resume")
    assert again.returncode == 0, again.stderr[-2000:]
    assert (out / "fill" / "bed.restart").stat().st_mtime_ns == restart_mtime
    assert json.loads((out / "wheel" / "step_done.json").read_text())["summary"]["dig_s"] == pytest.approx(0.2)
