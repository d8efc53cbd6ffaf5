"""`regomech run` guards: one runner per output directory, no engine outlives its runner."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import STUDIES

TINY = STUDIES / "sweep_tiny.toml"


def _fill_study(tmp_path: Path, settle_max_s: float = 1.0, name: str = "t") -> Path:
    """The tiny sweep study without its [sweep] (a ~200-grain fill)."""
    text = TINY.read_text().split("[sweep]")[0].replace("settle_max_s = 1.0", f"settle_max_s = {settle_max_s}")
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def _cli(*args: str, env: dict[str, str] | None = None, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    full = dict(os.environ)
    full.update(env or {})
    return subprocess.run([sys.executable, "-m", "regomech.cli.main", *args], capture_output=True, text=True,
                          env=full, timeout=timeout)


def _start(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    full = dict(os.environ)
    full.update(env or {})
    return subprocess.Popen([sys.executable, "-m", "regomech.cli.main", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=full)


def _wait_for(path: Path, timeout_s: float = 60.0) -> None:
    t_end = time.monotonic() + timeout_s
    while not path.exists():
        if time.monotonic() > t_end:
            raise AssertionError(f"{path} did not appear within {timeout_s} s")
        time.sleep(0.05)


def _liggghts_in(directory: Path) -> list[int]:
    """LIGGGHTS processes whose working directory is inside ``directory``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            comm = (entry / "comm").read_text().strip()
            cwd = Path(os.readlink(entry / "cwd"))
        except OSError:
            continue
        if comm == "liggghts" and (cwd == directory or directory in cwd.parents):
            found.append(int(entry.name))
    return found


def _wait_for_engine(directory: Path, timeout_s: float = 60.0) -> list[int]:
    t_end = time.monotonic() + timeout_s
    while not (pids := _liggghts_in(directory)):
        if time.monotonic() > t_end:
            raise AssertionError(f"no LIGGGHTS started in {directory} within {timeout_s} s")
        time.sleep(0.02)
    return pids


@pytest.mark.engine
def test_second_run_on_same_out_is_refused(engine, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    study = _fill_study(tmp_path)
    out = tmp_path / "out"
    first = _start("run", str(study), "--out", str(out), "-q")
    try:
        pids = _wait_for_engine(out)
        for pid in pids:  # hold the first run inside its engine run while the second tries
            os.kill(pid, signal.SIGSTOP)
        try:
            second = _cli("run", str(study), "--out", str(out), "-q", "--resume")
        finally:
            for pid in pids:
                os.kill(pid, signal.SIGCONT)
        assert second.returncode == 1, second.stderr
        line = second.stderr.strip()
        assert "\n" not in line and line.startswith("regomech: ")
        assert f"pid {first.pid}" in line and "on host" in line and "started" in line
        _, err = first.communicate(timeout=120)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0, err[-2000:]
    bed = json.loads((out / "fill" / "bed.json").read_text())
    assert bed["lost_grains"] == 0 and (out / "fill" / "step_done.json").is_file()
    # the lock died with its holder: the next run takes it over
    again = _cli("run", str(study), "--out", str(out), "-q", "--resume")
    assert again.returncode == 0, again.stderr


def test_run_and_sweep_share_the_lock(tmp_path: Path) -> None:
    """A directory held by one runner (here this test) refuses `run` without running anything."""
    from regomech.execution.locks import study_lock

    study = _fill_study(tmp_path)
    out = tmp_path / "out"
    with study_lock(out):
        proc = _cli("run", str(study), "--out", str(out), "-q")
    assert proc.returncode == 1
    assert f"pid {os.getpid()}" in proc.stderr and "in use by another runner" in proc.stderr
    assert not (out / "fill").exists()


def test_stale_lock_file_is_taken_over(tmp_path: Path) -> None:
    """A lock file left by a dead holder (its text says who) does not block the next run."""
    from regomech.execution.locks import study_lock

    out = tmp_path / "out"
    out.mkdir()
    (out / ".lock").write_text("otherhost 999999 2020-01-01T00:00:00+0000\n")

    lock = study_lock(out)
    assert lock.acquire()
    assert str(os.getpid()) in lock.holder()
    lock.release()


# ---------------------------------------------------------------- no orphan engines
FAKE_FORKER = """#!/bin/bash
# a fake engine: prints the banner, leaves a setsid grandchild behind, then {end}
echo "LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0, fake)"
case " $* " in *" -h "*) exit 0 ;; esac
setsid sleep 300 < /dev/null > /dev/null 2>&1 &
{end}
"""


def _fake(tmp_path: Path, end: str) -> Path:
    exe = tmp_path / "fake_liggghts"
    exe.write_text(FAKE_FORKER.format(end=end))
    exe.chmod(0o755)
    return exe


def _gone(pids: list[int], timeout_s: float = 15.0) -> bool:
    from regomech.engine.processes import process_alive as _alive

    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if not any(_alive(p) for p in pids):
            return True
        time.sleep(0.1)
    return False


def test_setsid_grandchild_of_an_engine_is_stopped(tmp_path: Path) -> None:
    """An engine that detaches a grandchild and exits: the grandchild does not survive the run."""
    from regomech.engine.liggghts import Engine
    from regomech.errors import EngineError
    from regomech.engine.processes import engine_processes_in

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "x.in").write_text("# nothing\n")
    eng = Engine(executable=str(_fake(tmp_path, "exit 0")))
    try:
        eng.run(run_dir / "x.in")
    except EngineError:
        pass
    assert engine_processes_in(run_dir) == []


def test_runner_sigkill_stops_fake_engine_and_grandchild(tmp_path: Path) -> None:
    from regomech.engine.processes import engine_processes_in

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "x.in").write_text("# nothing\n")
    exe = _fake(tmp_path, "sleep 300")
    code = (f"from pathlib import Path\nfrom regomech.engine.liggghts import Engine\n"
            f"Engine(executable={str(exe)!r}).run(Path({str(run_dir / 'x.in')!r}))\n")
    runner = subprocess.Popen([sys.executable, "-c", code])
    t_end = time.monotonic() + 30
    while len(engine_processes_in(run_dir)) < 3 and time.monotonic() < t_end:  # supervisor, bash, sleep
        time.sleep(0.05)
    pids = engine_processes_in(run_dir)
    assert len(pids) >= 3, pids
    runner.kill()
    runner.wait()
    assert _gone(pids), [p for p in pids if Path(f"/proc/{p}").exists()]


@pytest.mark.engine
def test_resume_stops_a_leftover_engine_first(engine, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A process still marked as an engine of --out (left by some earlier runner) is ended first."""
    from regomech.engine.settings import ENV_ENGINE_DIR

    study = _fill_study(tmp_path)
    out = tmp_path / "out"
    (out / "fill").mkdir(parents=True)
    env = dict(os.environ)
    env[ENV_ENGINE_DIR] = str((out / "fill").resolve())
    orphan = subprocess.Popen(["sleep", "300"], env=env, start_new_session=True, cwd=out / "fill")
    try:
        proc = _cli("run", str(study), "--out", str(out), "-q", "--resume")
        assert proc.returncode == 0, proc.stderr
        assert orphan.wait(timeout=15) != 0
    finally:
        if orphan.poll() is None:
            orphan.kill()


@pytest.mark.engine
def test_sigkilled_runner_leaves_no_liggghts_and_resume_completes(engine, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    study = _fill_study(tmp_path)
    out = tmp_path / "out"
    runner = _start("run", str(study), "--out", str(out), "-q")
    pids = _wait_for_engine(out)
    runner.kill()  # SIGKILL, the runner only: nothing of it can clean up
    runner.communicate()
    assert _gone(pids), "LIGGGHTS outlived its SIGKILLed runner"
    assert _liggghts_in(out) == []
    assert not (out / "fill" / "step_done.json").exists()
    done = _cli("run", str(study), "--out", str(out), "-q", "--resume")
    assert done.returncode == 0, done.stderr
    assert json.loads((out / "fill" / "bed.json").read_text())["lost_grains"] == 0
