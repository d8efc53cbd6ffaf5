"""`regomech loop --resume` after the loop was killed mid-batch (real engine, local executor).

The tiny triaxial loop (triax_plain on base_triaxial.toml, one candidate, one round, no prediction)
is started as its own process group and SIGKILLed, with its engines, once two runs of its first
batch are done and others are running: the killed runs' records still say ``running``, nobody holds
their locks. The rerun with the same ``--out`` (``--resume``) reads the finished runs back (their
records untouched) and runs only the others.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent
MEASURED = REPO / "studies" / "measured"


def _records(cache: Path) -> dict[str, dict[str, Any]]:
    out = {}
    for p in (cache / "cases").glob("*/case.json"):
        try:
            out[p.parent.name] = json.loads(p.read_text())
        except ValueError:  # being replaced: read again at the next poll
            continue
    return out


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_resume_after_a_kill_runs_only_the_unfinished_runs(engine: Any, tmp_path: Path) -> None:
    out = tmp_path / "out"
    cache = out / "loop" / "runs"
    argv = [sys.executable, "-m", "regomech.cli.main", "loop", str(MEASURED / "triax_plain.toml"),
            "--study", str(MEASURED / "base_triaxial.toml"), "--out", str(out),
            "--candidates", "rolling_resistance", "--max-rounds", "1", "--no-predict", "--jobs", "2"]
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    log1 = (tmp_path / "first.log").open("w")
    proc = subprocess.Popen(argv, stdout=log1, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None:
            recs = _records(cache)
            if sum(r.get("state") == "done" for r in recs.values()) >= 2 and any(
                    r.get("state") == "running" for r in recs.values()):
                break
            time.sleep(0.5)
        assert proc.poll() is None, (tmp_path / "first.log").read_text()
        os.killpg(proc.pid, signal.SIGKILL)  # the loop and its engines, with no chance to record anything
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log1.close()
    before = _records(cache)
    done = {cid: r for cid, r in before.items() if r.get("state") == "done"}
    left = {cid for cid, r in before.items() if r.get("state") != "done"}
    assert len(done) >= 2 and any(r.get("state") == "running" for r in before.values())
    assert not (out / "loop" / "summary.json").exists()

    res = subprocess.run([*argv, "--resume"], capture_output=True, text=True, env=env, timeout=800)
    assert res.returncode == 0, res.stderr[-3000:]
    err = res.stderr
    assert f"resuming on {cache}: {len(done)} run(s) done" in err
    assert f"{len(done)} from the cache" in err, err  # batch 1 asked again for all six, ran only the others
    after = _records(cache)
    for cid, rec in done.items():  # read back, not run again
        assert after[cid]["finished_at"] == rec["finished_at"] and after[cid]["attempts"] == rec["attempts"]
    for cid in left:  # the killed runs ran once more
        assert after[cid]["state"] == "done" and after[cid]["attempts"] == before[cid].get("attempts", 0) + 1
    summary = json.loads((out / "loop" / "summary.json").read_text())
    assert summary["dem_runs_cached"] == len(done)
    assert summary["dem_runs"] == summary["dem_evaluations"] - len(done)
    # the ledger counts requests: every resumed run is a cached request, and so is a later request
    # of this loop for a run it already made (a confirming fit on a design point, data-dependent)
    cached = summary["cost"]["by_effect"]["baseline"]["cached"] + summary["cost"]["by_effect"].get(
        "rolling_resistance", {}).get("cached", 0)
    assert cached >= len(done)
    assert sum(g["runs"] for g in summary["cost"]["by_effect"].values()) == summary["dem_runs"]
