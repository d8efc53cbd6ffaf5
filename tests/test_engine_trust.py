"""Engines are trusted configuration: the environment or the user's engine.toml, never a study."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from regomech.study.models import EngineConfig
from regomech.study.load import study_from_dict
from regomech.engine.liggghts import Engine
from regomech.engine.settings import check_mpirun_args, engine_settings
from regomech.errors import ConfigError, EngineError

from conftest import STUDIES

BASE = STUDIES / "sweep_tiny.toml"


def _cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    full = dict(os.environ)
    full.update(env or {})
    return subprocess.run([sys.executable, "-m", "regomech.cli.main", *args], capture_output=True, text=True, env=full,
                          timeout=120)


def _study(tmp_path: Path, engine_lines: str) -> Path:
    text = BASE.read_text().split("[sweep]")[0].replace('executable = "liggghts"\n', engine_lines)
    path = tmp_path / "s.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("line, key, var", [
    ('executable = "/usr/bin/touch"\n', "executable", "REGOMECH_LIGGGHTS"),
    ('executable = "/bin/sh"\n', "executable", "REGOMECH_LIGGGHTS"),
    ('mpirun = "/tmp/fake_mpirun"\n', "mpirun", "REGOMECH_MPIRUN"),
    ('mpirun_args = ["--mca", "plm_rsh_agent=/tmp/x"]\n', "mpirun_args", "REGOMECH_MPIRUN_ARGS"),
])
def test_a_study_cannot_choose_programs(tmp_path: Path, line: str, key: str, var: str) -> None:
    proc = _cli("run", str(_study(tmp_path, line)), "--out", str(tmp_path / "o"), "-q")
    assert proc.returncode == 2, proc.stderr
    assert f"engine.{key}" in proc.stderr and var in proc.stderr and "engine.toml" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_default_values_in_a_study_are_harmless() -> None:
    study = study_from_dict({"engine": {"executable": "liggghts", "mpirun": "mpirun", "mpirun_args": [], "ranks": 2}})
    assert study.engine.ranks == 2


def test_a_sweep_cannot_vary_the_executable(tmp_path: Path) -> None:
    path = tmp_path / "sw.toml"
    path.write_text(BASE.read_text().split("[sweep]")[0]
                    + '[sweep]\nmode = "list"\n[sweep.parameters]\n"engine.executable" = ["/bin/sh"]\n')
    proc = _cli("plan", str(path))
    assert proc.returncode == 2 and "engine.executable" in proc.stderr and "REGOMECH_LIGGGHTS" in proc.stderr


@pytest.mark.parametrize("exe", ["/bin/false", "/bin/true", "/usr/bin/touch"])
def test_an_executable_that_is_not_liggghts_is_refused_before_running(tmp_path: Path, exe: str) -> None:
    proc = _cli("run", str(BASE), "--out", str(tmp_path / "o"), "-q", env={"REGOMECH_LIGGGHTS": exe})
    assert proc.returncode == 3, proc.stderr
    line = proc.stderr.strip()
    assert "\n" not in line and f"{exe} is not LIGGGHTS" in line and "version banner" in line
    assert not (tmp_path / "o").exists()  # refused before anything was written


def test_user_config_file(tmp_path: Path) -> None:
    conf = tmp_path / "regomech" / "engine.toml"
    conf.parent.mkdir()
    conf.write_text('mpirun_args = ["--bind-to", "core", "--mca", "btl", "self,vader"]\n')
    s = engine_settings({"XDG_CONFIG_HOME": str(tmp_path)})
    assert s.mpirun_args == ("--bind-to", "core", "--mca", "btl", "self,vader") and s.sources["mpirun_args"] == str(conf)
    conf.write_text('executable = "liggghts"\nranks = 4\n')
    with pytest.raises(ConfigError, match="unknown key.*ranks"):
        engine_settings({"XDG_CONFIG_HOME": str(tmp_path)})


@pytest.mark.parametrize("args", [
    ["--mca", "plm_rsh_agent", "/tmp/evil"],
    ["--mca", "plm_rsh_agent=/tmp/evil"],
    ["-x", "LD_PRELOAD=/tmp/evil.so"],
    ["--prefix", "/tmp"],
    ["--hostfile", "/etc/passwd"],
    ["--mca", "orte_launch_agent", "sh"],
    ["--bind-to"],
    ["--bind-to", "core;id"],
])
def test_mpirun_args_outside_the_allow_list_are_refused(args: list[str]) -> None:
    with pytest.raises(ConfigError, match="REGOMECH_MPIRUN_ARGS"):
        check_mpirun_args(args, "REGOMECH_MPIRUN_ARGS")
    with pytest.raises(ConfigError):
        engine_settings({"REGOMECH_MPIRUN_ARGS": " ".join(args), "XDG_CONFIG_HOME": "/nonexistent"})


def test_mpirun_args_on_the_allow_list_pass() -> None:
    ok = ["--bind-to", "core", "--map-by", "socket", "--report-bindings", "--mca", "btl_tcp_if_include", "eth0"]
    assert check_mpirun_args(ok, "x") == tuple(ok)


@pytest.mark.parametrize("ranks", [0, -1, 4097, 100000])
def test_ranks_bound(ranks: int, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="1-4096"):
        Engine.from_config(EngineConfig(), ranks=ranks, environ={})
    proc = _cli("run", str(BASE), "--out", str(tmp_path / "o"), "--ranks", str(ranks))
    assert proc.returncode == 2 and "--ranks" in proc.stderr and "1-4096" in proc.stderr


def test_env_executable_with_arguments_is_not_a_program() -> None:
    eng = Engine.from_config(EngineConfig(), environ={"REGOMECH_LIGGGHTS": "/bin/sh -c id", "XDG_CONFIG_HOME": "/x"})
    with pytest.raises(EngineError, match="does not exist"):
        eng.version()
