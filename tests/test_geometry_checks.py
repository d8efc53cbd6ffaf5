"""Issue 13 item 5: geometry checked before the fill.

A user STL that is missing, empty, garbage, open, non-manifold, flipped, NaN, in millimetres
or off the axle, and a wheel too large for the bed or the domain, are refused by ``run`` and
``render`` with exit 2 before any engine runs (a guard engine proves it). A relative
``stl_file`` resolves against the study file's folder.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from regomech.cli.main import main
from regomech.study.load import load_study
from regomech.experiments.geometry_checks import check_study_geometry

from conftest import STUDIES

# the tiny fill-only base with a wheel step (its soft grains overlap more under the default wheel)
BASE = (STUDIES / "sweep_tiny.toml").read_text().split("[sweep]")[0].replace(
    'steps = ["fill"]', 'steps = ["fill", "wheel"]') + "[overlap]\nwarn_ratio = 0.4\nmax_ratio = 0.4\n"
GUARD = """#!/bin/sh
case " $* " in *" -h "*) echo "LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0, guard)"; exit 0 ;; esac
touch "$REGOMECH_TEST_GUARD"
exit 1
"""
# a unit cube's corners and its 12 outward-wound triangles
_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float) - 0.5
_T = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
               [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])


def _ascii_stl(points: np.ndarray, tris: np.ndarray) -> str:
    lines = ["solid t"]
    for t in tris:
        lines += ["facet normal 0 0 0", "outer loop"] + [f"vertex {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in points[t]]
        lines += ["endloop", "endfacet"]
    return "\n".join(lines + ["endsolid t", ""])


def _cube(side: float = 0.02, shift: tuple[float, float, float] = (0, 0, 0), tris: np.ndarray = _T) -> str:
    return _ascii_stl(_V * side + np.asarray(shift), tris)


def _nan_cube() -> str:
    text = _cube()
    return text.replace("vertex -0.01 -0.01 -0.01", "vertex nan -0.01 -0.01", 1)


STLS = {
    "empty": ("", "contains no triangles"),
    "garbage": (b"\x80\xa2\x13garbage\xff" * 40, "wheel.stl_file: mesh file"),
    "open": (_cube(tris=_T[:-1]), "boundary edge"),
    "nonmanifold": (_cube(tris=np.vstack([_T, [[0, 1, 6]]])), "non-manifold"),
    "flipped": (_cube(tris=np.vstack([_T[:-2], _T[-2:, ::-1]])), "inconsistent winding"),
    "inside-out": (_cube(tris=_T[:, ::-1]), "wound inside out"),
    "nan": (_nan_cube(), "non-finite"),
    "mm": (_cube(side=20.0), "looks like millimetres"),
    "offset": (_cube(shift=(0.03, 0.0, 0.0)), "not centred on the axle"),
}


@pytest.fixture
def guard(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    exe = tmp_path / "guard" / "liggghts"
    exe.parent.mkdir()
    exe.write_text(GUARD)
    exe.chmod(0o755)
    marker = tmp_path / "ENGINE_RAN"
    monkeypatch.setenv("REGOMECH_LIGGGHTS", str(exe))
    monkeypatch.setenv("REGOMECH_TEST_GUARD", str(marker))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    return marker


def _write(where: Path, extra: str, stl: str | bytes | None = None, stl_name: str = "w.stl") -> Path:
    where.mkdir(parents=True, exist_ok=True)
    (where / "base.toml").write_text(BASE)
    if stl is not None:
        (where / stl_name).write_bytes(stl.encode() if isinstance(stl, str) else stl)
    (where / "s.toml").write_text(f'extends = "base.toml"\n{extra}')
    return where / "s.toml"


def _refused(study: Path, out: Path, marker: Path, needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    for command in ("run", "render"):
        argv = [command, str(study), "--out", str(out / command)] + (["-q"] if command == "run" else [])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2, err
        assert err.startswith("regomech: ") and "Traceback" not in err, err
        assert needle in err, err
        assert not marker.exists(), "the engine ran before the geometry was refused"
        assert not (out / command / "fill" / "fill.in").exists()


@pytest.mark.parametrize("kind", sorted(STLS))
def test_bad_user_stl_is_refused_before_the_fill(kind: str, guard: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    stl, needle = STLS[kind]
    study = _write(tmp_path / "row", '[wheel]\nstl_file = "w.stl"\n', stl)
    _refused(study, tmp_path / "out", guard, needle, capsys)


@pytest.mark.parametrize("kind", ["missing", "traversal"])
def test_missing_stl_is_refused_before_the_fill(kind: str, guard: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    name = "nope.stl" if kind == "missing" else "../../../../../../../../etc/hostname.stl"
    study = _write(tmp_path / "row", f'[wheel]\nstl_file = "{name}"\n')
    _refused(study, tmp_path / "out", guard, "wheel.stl_file: mesh file", capsys)


def test_testbed_stl_is_checked_too(guard: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    extra = ('steps = ["fill", "testbed"]\n[testbed]\nstl_file = "w.stl"\ntravel_m = 0.01\n')
    study = _write(tmp_path / "row", extra, STLS["offset"][0])
    _refused(study, tmp_path / "out", guard, "testbed.stl_file", capsys)


@pytest.mark.parametrize("extra, needle", [
    ("[wheel.geometry]\ndiameter_m = 0.5\n", "wheel.geometry: the wheel (outer diameter 0.514 m) is too large for bed.length_m"),
    ("[wheel]\neffective_mass_kg = 0.1\n[wheel.geometry]\ndiameter_m = 0.03\nwidth_m = 0.05\ngrouser_count = 0\nmesh_size_m = 0.01\n",
     "is too wide for bed.width_m"),
    ("[bed]\nlength_m = 0.3\nwidth_m = 0.3\n[wheel.geometry]\ndiameter_m = 0.1\nwidth_m = 0.05\nmesh_size_m = 0.02\n",
     "needs a domain at least"),
])
def test_wheel_too_large_for_the_bed_is_refused_before_the_fill(
    extra: str, needle: str, guard: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    study = _write(tmp_path / "row", extra)
    _refused(study, tmp_path / "out", guard, needle, capsys)


def test_relative_stl_resolves_against_the_study_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    study_path = _write(tmp_path / "deep" / "row", '[wheel]\nstl_file = "meshes/w.stl"\n')
    (tmp_path / "deep" / "row" / "meshes").mkdir()
    (tmp_path / "deep" / "row" / "meshes" / "w.stl").write_text(_cube())
    monkeypatch.chdir(tmp_path)  # not the study's folder
    study = load_study(os.path.relpath(study_path, tmp_path))
    assert study.wheel.stl_file == str((tmp_path / "deep" / "row" / "meshes" / "w.stl").resolve())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_study_geometry(study)  # a good, centred 2 cm cube fits the tiny bed


def test_stl_in_a_base_study_resolves_against_the_base_folder(tmp_path: Path) -> None:
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "w.stl").write_text(_cube())
    (tmp_path / "lib" / "wheel_base.toml").write_text(BASE + '\n[wheel]\nstl_file = "w.stl"\n')
    (tmp_path / "s.toml").write_text('extends = "lib/wheel_base.toml"\n')
    assert load_study(tmp_path / "s.toml").wheel.stl_file == str((tmp_path / "lib" / "w.stl").resolve())


def test_fill_only_study_ignores_the_wheel(tmp_path: Path) -> None:
    text = BASE.replace('steps = ["fill", "wheel"]', 'steps = ["fill"]')
    (tmp_path / "s.toml").write_text(text + '\n[wheel.geometry]\ndiameter_m = 1.0\n')
    check_study_geometry(load_study(tmp_path / "s.toml"))


def test_shipped_studies_pass() -> None:
    for path in sorted(STUDIES.glob("*.toml")):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            check_study_geometry(load_study(path))




def test_sweep_case_too_large_is_refused_before_the_fill(guard: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """`plan` and `sweep` check every case, not only the base: the shipped testbed study once
    filled its bed before each of its ten cases failed the domain-height check."""
    extra = '[sweep]\nmode = "grid"\n[sweep.parameters]\n"wheel.geometry.diameter_m" = [0.5, 0.6]\n'
    study = _write(tmp_path / "row", extra)
    for argv in (["plan", str(study)], ["sweep", str(study), "--out", str(tmp_path / "out"), "-q"]):
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2, err
        assert "case 0 (c-" in err and "wheel.geometry: the wheel (outer diameter 0.514 m)" in err, err
    assert not guard.exists(), "the engine ran before the geometry was refused"
    assert not (tmp_path / "out" / "beds").exists()


def test_shipped_sweeps_pass_case_by_case() -> None:
    from regomech.study.sweep import load_sweep

    for path in sorted(STUDIES.glob("*.toml")):
        if "[sweep]" not in path.read_text():
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for case in load_sweep(path).cases:
                check_study_geometry(case.study)
