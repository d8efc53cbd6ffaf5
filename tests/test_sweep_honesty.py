"""Sweep honesty: unfinished cases give a non-zero exit and a marked table; no silent reuse of --out."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from regomech.execution import layout, locks, runner
from regomech.errors import ExecutorError
from regomech.study.sweep import check_out_dir_reuse, load_sweep

from conftest import STUDIES

TINY = STUDIES / "sweep_tiny.toml"


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "regomech.cli.main", *args], capture_output=True, text=True,
                          timeout=120, env=dict(os.environ))


def _study(tmp_path: Path, values: str, name: str) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(TINY.read_text().split("[sweep]")[0]
                    + f'[sweep]\nmode = "list"\n[sweep.parameters]\n"contact.friction" = [{values}]\n')
    return path


def _running_elsewhere(out: Path, study: Path) -> locks.FileLock:
    """Prepare the sweep and make its only case 'running' in another runner (this test holds its lock)."""
    plan = load_sweep(study)
    runner.prepare(plan, out)
    cdir = layout.case_dir(out, plan.cases[0].case_id)
    lock = locks.FileLock(cdir / locks.LOCK_NAME)
    assert lock.acquire()
    rec = json.loads((cdir / layout.CASE_JSON).read_text())
    rec.update(state="running", host="elsewhere")
    (cdir / layout.CASE_JSON).write_text(json.dumps(rec))
    return lock


def test_sweep_with_a_case_running_elsewhere_exits_4(tmp_path: Path) -> None:
    study = _study(tmp_path, "0.3", "one")
    out = tmp_path / "out"
    lock = _running_elsewhere(out, study)
    try:
        proc = _cli("sweep", str(study), "--out", str(out), "--jobs", "1")
        assert proc.returncode == 4, proc.stdout + proc.stderr
        assert "1 case(s) not finished (1 running elsewhere, 0 pending)" in proc.stderr
        assert not list(out.glob("beds/*/fill/screen.txt")), "nothing was run"
        col = _cli("collect", str(out))
        assert col.returncode == 0, col.stderr
        assert "warning: the table includes 1 unfinished case(s) (1 running)" in col.stderr
        marker = out / "results.UNFINISHED.txt"
        assert marker.is_file() and "running" in marker.read_text()
    finally:
        lock.release()


def test_reusing_out_for_another_sweep_is_refused(tmp_path: Path) -> None:
    first = _study(tmp_path, "0.3", "first")
    other = _study(tmp_path, "0.6", "other")
    out = tmp_path / "out"
    runner.prepare(load_sweep(first), out)
    before = (out / "sweep.json").read_bytes()
    proc = _cli("sweep", str(other), "--out", str(out), "--jobs", "1")
    assert proc.returncode == 1
    line = proc.stderr.strip()
    assert "\n" not in line and "holds another sweep" in line and "--replace-sweep" in line
    assert (out / "sweep.json").read_bytes() == before
    with pytest.raises(ExecutorError, match="0 in common"):
        check_out_dir_reuse(load_sweep(other), out)


def test_extending_a_sweep_is_not_reuse(tmp_path: Path) -> None:
    out = tmp_path / "out"
    runner.prepare(load_sweep(_study(tmp_path, "0.3", "first")), out)
    check_out_dir_reuse(load_sweep(_study(tmp_path, "0.3, 0.6", "more")), out)  # adds a case: accepted
    check_out_dir_reuse(load_sweep(_study(tmp_path, "0.3", "same")), out)
