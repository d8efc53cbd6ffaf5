"""Issue 13 item 10: ``regomech loop`` checks its inputs before the first DEM run.

``[free]`` bounds outside the field's allowed range, torque in N mm and time in ms are refused
(exit 2) naming the field or the column and the likely unit, with a guard engine proving no
DEM run started; ``--dry-run`` validates everything, prints the first batch of DEM runs with
their estimated cost and runs nothing.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from regomech.cli.main import main
from regomech.calibration.checks import field_bounds

REPO = Path(__file__).resolve().parent.parent
MEASURED = REPO / "studies" / "measured"
STUDY = MEASURED / "base_wheel.toml"
GUARD = """#!/bin/sh
case " $* " in *" -h "*) echo "LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0, guard)"; exit 0 ;; esac
touch "$REGOMECH_TEST_GUARD"
exit 1
"""
CANDIDATES = "rig_friction_torque,rolling_resistance,bed_compaction"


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


def _sidecar(where: Path, *, column: str = "", factor: float = 1.0, free: str = "", wheel: str = "") -> Path:
    """A copy of the wheel_rig_torque measurement with one column scaled, other [free] bounds
    or extra [conditions.wheel] lines."""
    where.mkdir(parents=True, exist_ok=True)
    lines = (MEASURED / "wheel_rig_torque.csv").read_text().splitlines()
    header = next(i for i, ln in enumerate(lines) if not ln.startswith("#"))
    names = lines[header].split(",")
    out = lines[: header + 1]
    for ln in lines[header + 1:]:
        cells = ln.split(",")
        if column and ln.strip():
            k = names.index(column)
            cells[k] = repr(float(cells[k]) * factor)
        out.append(",".join(cells))
    (where / "m.csv").write_text("\n".join(out) + "\n")
    text = (MEASURED / "wheel_rig_torque.toml").read_text().replace('data = "wheel_rig_torque.csv"', 'data = "m.csv"')
    if wheel:
        text = text.replace("[conditions.wheel]\n", f"[conditions.wheel]\n{wheel}", 1)
    if free:
        head, _, rest = text.partition("[free]\n")
        rest = rest.split("\n[", 1)
        text = head + "[free]\n" + free + ("\n[" + rest[1] if len(rest) > 1 else "")
    (where / "m.toml").write_text(text)
    return where / "m.toml"


def _loop(sidecar: Path, out: Path, *extra: str) -> int:
    return main(["loop", str(sidecar), "--study", str(STUDY), "--out", str(out), "--candidates", CANDIDATES, "-q",
                 "--jobs", "1", *extra])


@pytest.mark.parametrize("kwargs, needles", [
    ({"free": '"contact.friction" = [0.3, 5.0]\n'},
     ["free.contact.friction = [0.3, 5]", "outside the allowed range of contact.friction", "<= 2"]),
    ({"free": '"contact.restitution" = [0.0, 0.5]\n'}, ["free.contact.restitution", "> 0.05"]),
    ({"column": "torque_Nm", "factor": 1000.0}, ["column 'torque_Nm'", "is it in N mm?"]),
    ({"column": "time_s", "factor": 1000.0, "wheel": "dig_s = 1.0\n"}, ["column 'time_s'", "is it in ms?", "dig_s = 1"]),
])
def test_loop_input_refused_before_any_dem_run(kwargs: dict, needles: list[str], guard: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    sidecar = _sidecar(tmp_path / "m", **kwargs)
    for extra in ((), ("--dry-run",)):
        rc = _loop(sidecar, tmp_path / "out", *extra)
        err = capsys.readouterr().err
        assert rc == 2, err
        assert err.startswith("regomech: ") and "Traceback" not in err, err
        for needle in needles:
            assert needle in err, err
        assert not guard.exists(), "a DEM run started before the input was refused"
        assert not (tmp_path / "out" / "loop").exists()


def test_good_measurement_passes_the_checks(guard: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The shipped measurement in seconds and N m with its dig declared passes (no false alarm)."""
    sidecar = _sidecar(tmp_path / "m", wheel="dig_s = 3.0\n")
    assert _loop(sidecar, tmp_path / "out", "--dry-run") == 0, capsys.readouterr().err


def test_dry_run_lists_the_first_batch_and_runs_nothing(guard: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    rc = _loop(MEASURED / "wheel_rig_torque.toml", tmp_path / "out", "--dry-run")
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "inputs valid; free contact.friction [0.3, 0.7]" in captured.out
    assert "batch 1: 10 DEM run(s)" in captured.out  # the default 3 replicates (bed seed + 1 .. + 3)
    for role in ("reference", "baseline-design", "replicate", "replicate-2", "replicate-3", "design:rolling_resistance",
                 "design:bed_compaction"):
        assert role in captured.out
    assert "core-hours" in captured.out and "nothing was run" in captured.out
    assert not guard.exists() and not (tmp_path / "out").exists()


def test_field_bounds_come_from_the_study_model() -> None:
    assert field_bounds("contact.friction") == [("ge", 0.0), ("le", 2.0)]
    assert ("gt", 0.05) in field_bounds("contact.restitution")
    assert field_bounds("no.such.field") == []
