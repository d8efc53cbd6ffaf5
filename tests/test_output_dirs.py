"""Output directory problems: a file, read-only, unwritable, full disk -> one line, exit 1."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from regomech.engine.liggghts import Engine
from regomech.errors import EngineError, OutputError
from regomech.util import ensure_output_dir

from conftest import STUDIES

BASE = STUDIES / "sweep_tiny.toml"


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "regomech.cli.main", *args], capture_output=True, text=True, timeout=120)


def _base(tmp_path: Path) -> Path:
    path = tmp_path / "base.toml"
    path.write_text(BASE.read_text().split("[sweep]")[0])
    return path


def _one_line(proc: subprocess.CompletedProcess[str]) -> str:
    line = proc.stderr.strip()
    assert "Traceback" not in proc.stderr and "\n" not in line, proc.stderr
    assert line.startswith("regomech: ")
    return line


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[callable]:  # type: ignore[valid-type]
    """Mount small tmpfs file systems (root only; skipped elsewhere)."""
    mounted: list[Path] = []

    def mount(name: str, options: str) -> Path:
        point = tmp_path / name
        point.mkdir()
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)], capture_output=True)
        if proc.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.decode().strip()}")
        mounted.append(point)
        return point

    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    yield mount
    for point in mounted:
        subprocess.run(["umount", "-l", str(point)], capture_output=True)


@pytest.mark.parametrize("command", ["run", "render", "sweep"])
def test_out_that_is_a_file(tmp_path: Path, command: str) -> None:
    afile = tmp_path / "afile"
    afile.write_text("x")
    proc = _cli(command, str(_base(tmp_path)), "--out", str(afile))
    assert proc.returncode == 1
    assert str(afile) in _one_line(proc) and "not a directory" in proc.stderr


def test_out_below_a_file(tmp_path: Path) -> None:
    afile = tmp_path / "afile"
    afile.write_text("x")
    proc = _cli("render", str(_base(tmp_path)), "--out", str(afile / "sub"))
    assert proc.returncode == 1 and str(afile / "sub") in _one_line(proc)


@pytest.mark.parametrize("command", ["run", "render", "sweep"])
def test_read_only_out(tmpfs, tmp_path: Path, command: str) -> None:  # type: ignore[no-untyped-def]
    ro = tmpfs("ro", "ro,size=1m")
    proc = _cli(command, str(_base(tmp_path)), "--out", str(ro / "x"))
    assert proc.returncode == 1
    assert str(ro / "x") in _one_line(proc) and "Read-only" in proc.stderr


def test_read_only_existing_out(tmpfs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    ro = tmpfs("ro", "ro,size=1m")
    proc = _cli("run", str(_base(tmp_path)), "--out", str(ro))
    assert proc.returncode == 1 and "not writable" in _one_line(proc) and str(ro) in proc.stderr


def test_full_disk_is_refused_before_running(tmpfs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    small = tmpfs("small", "size=140k")
    proc = _cli("run", str(_base(tmp_path)), "--out", str(small / "x"))
    assert proc.returncode == 1
    assert "full disk" in _one_line(proc) and str(small / "x") in proc.stderr
    assert not (small / "x" / "fill").exists()


@pytest.mark.engine
def test_disk_filling_up_during_a_run_is_an_engine_error(engine, tmpfs) -> None:  # type: ignore[no-untyped-def]
    """LIGGGHTS reports no failed write; the full disk is found after the run and nothing is marked done."""
    small = tmpfs("small", "size=120k")
    deck = small / "x.in"
    deck.write_text(
        "atom_style granular\natom_modify map array\nboundary f f f\nnewton off\ncommunicate single vel yes\n"
        "units si\nregion box block 0 0.1 0 0.1 0 0.1 units box\ncreate_box 1 box\n"
        "neighbor 0.002 bin\nneigh_modify delay 0\n"
        "fix m1 all property/global youngsModulus peratomtype 5e6\n"
        "fix m2 all property/global poissonsRatio peratomtype 0.3\n"
        "fix m3 all property/global coefficientRestitution peratomtypepair 1 0.3\n"
        "fix m4 all property/global coefficientFriction peratomtypepair 1 0.5\n"
        "pair_style gran model hertz tangential history\npair_coeff * *\n"
        "lattice sc 0.004\ncreate_atoms 1 region box\nset group all diameter 0.002 density 2600\n"
        "timestep 1e-6\nfix integr all nve/sphere\n"
        "dump d all custom 1 big.dump id type x y z vx vy vz fx fy fz radius\nrun 20\n"
    )
    with pytest.raises(EngineError, match="is full"):
        Engine(executable=engine.executable).run(deck)
    assert not (small / "provenance.json.tmp").exists()


def test_ensure_output_dir_api(tmp_path: Path) -> None:
    assert ensure_output_dir(tmp_path / "a" / "b").is_dir()
    (tmp_path / "f").write_text("")
    with pytest.raises(OutputError, match="not a directory"):
        ensure_output_dir(tmp_path / "f")
