"""Sweeps run for real on tiny beds (~200 grains, fill only): local pool, shared beds, SIGKILL
and resume, a failing case, and the same sweep through the local Slurm cluster."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from regomech.engine import processes

from regomech.execution import runner, slurm_submit, status
from regomech.cli.main import main
from regomech.engine.liggghts import Engine
from regomech.execution.layout import CASE_JSON, case_dir
from regomech.execution.local import run_local
from regomech.execution.results import load_study
from regomech.execution.slurm import slurm_available
from regomech.study.sweep import load_sweep

from conftest import STUDIES

# engine tests are marked by the fixtures they use (conftest.pytest_collection_modifyitems)

TINY = STUDIES / "sweep_tiny.toml"  # 4 cases: contact.friction x gravity, ~200 grains each
SLURM_WAIT_S = 600.0  # a loaded 2-core machine took over 240 s for the 4 tiny cases


def _study(tmp_path: Path, sweep: str, name: str = "t") -> Path:
    """The tiny study with another [sweep] section."""
    text = TINY.read_text().split("[sweep]")[0]
    path = tmp_path / f"{name}.toml"
    path.write_text(text + sweep)
    return path


def _records(out: Path) -> dict[str, dict]:
    return {p.parent.name: json.loads(p.read_text()) for p in sorted((out / "cases").glob(f"*/{CASE_JSON}"))}


def _engine_pids_in(directory: Path) -> list[int]:
    """Processes (LIGGGHTS, mpirun) whose working directory is inside ``directory``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            comm = (entry / "comm").read_text().strip()
            cwd = Path(os.readlink(entry / "cwd"))
        except OSError:
            continue
        if comm in processes.ENGINE_PROCESS_NAMES and (cwd == directory or directory in cwd.parents):
            found.append(int(entry.name))
    return found


# ---------------------------------------------------------------- local pool
@pytest.fixture(scope="module")
def local_run(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, pd.DataFrame]:
    out = tmp_path_factory.mktemp("local") / "study"
    t0 = time.monotonic()
    assert main(["sweep", str(TINY), "--out", str(out), "--executor", "local", "--jobs", "2", "-q"]) == 0
    wall = time.monotonic() - t0
    assert main(["collect", str(TINY), "--out", str(out)]) == 0
    df = load_study(out)
    df.attrs["wall_s"] = wall
    return out, df


def test_local_four_cases(local_run: tuple[Path, pd.DataFrame]) -> None:
    out, df = local_run
    plan = load_sweep(TINY)
    assert list(df["case_id"]) == [c.case_id for c in plan.cases]
    assert (df["state"] == "done").all()
    assert list(df["contact.friction"]) == [0.3, 0.3, 0.5, 0.5]
    assert list(df["gravity"]) == ["earth", "moon", "earth", "moon"]
    assert df["fill.n_grains"].between(150, 300).all()
    assert (df["fill.lost_grains"] == 0).all()
    assert df["fill.bulk_density_kgm3"].between(1300, 1800).all()
    assert df["fill.settled"].all()
    assert df["run_s"].notna().all()
    # saved tables read back as the same table
    back = pd.read_parquet(out / "results.parquet")
    pd.testing.assert_frame_equal(back, df, check_dtype=False)
    assert len(pd.read_csv(out / "results.csv")) == 4
    # layout: one bed per fill key, a resolved study and a record per case
    for case in plan.cases:
        cdir = case_dir(out, case.case_id)
        assert json.loads((cdir / "study.json").read_text())["contact"]["friction"] == case.params["contact.friction"]
        rec = json.loads((cdir / CASE_JSON).read_text())
        assert rec["state"] == "done" and rec["host"] and rec["started_at"] and rec["finished_at"]
        assert rec["outputs"]["fill"] == f"../../beds/{case.fill_key}/fill/bed.json"
        fill_dir = out / "beds" / case.fill_key / "fill"
        assert (fill_dir / "bed.restart").is_file() and (fill_dir / "provenance.json").is_file()
    assert len(list((out / "beds").iterdir())) == 4


def test_rerun_skips_complete_cases(local_run: tuple[Path, pd.DataFrame]) -> None:
    out, _ = local_run
    before = {p: p.read_bytes() for p in out.glob("**/*.json") if p.name in ("case.json", "state.json", "bed.json")}
    outcome = run_local(load_sweep(TINY), out, jobs=2)
    assert outcome.ran == [] and outcome.filled == []
    assert outcome.counts()["done"] == 4
    assert {p: p.read_bytes() for p in before} == before


def test_status_cli(local_run: tuple[Path, pd.DataFrame], capsys: pytest.CaptureFixture[str]) -> None:
    out, df = local_run
    assert main(["status", str(out)]) == 0
    text = capsys.readouterr().out
    assert "4 done, 0 running, 0 failed, 0 pending" in text
    for cid in df["case_id"]:
        assert any(cid in line and " done " in line for line in text.splitlines())


def test_non_fill_parameter_fills_once(engine: Engine, tmp_path: Path) -> None:
    study = _study(tmp_path, '[sweep]\nmode = "list"\n[sweep.parameters]\n"engine.walltime_s" = [3600.0, 7200.0, 10800.0]\n')
    out = tmp_path / "out"
    outcome = run_local(load_sweep(study), out, jobs=2)
    assert outcome.ok and len(outcome.ran) == 3
    assert len(outcome.filled) == 1
    assert len(list((out / "beds").iterdir())) == 1
    fills = [p for p in out.rglob("provenance.json") if json.loads(p.read_text())["inputs"].get("step") == "fill"]
    assert len(fills) == 1, "the engine ran one fill"
    assert len(list(out.rglob("fill.in"))) == 1
    df = load_study(out)
    assert list(df["engine.walltime_s"]) == [3600.0, 7200.0, 10800.0]
    assert df["fill.bulk_density_kgm3"].nunique() == 1 and df["fill.n_grains"].nunique() == 1


def test_case_command_without_shared_bed(engine: Engine, tmp_path: Path) -> None:
    """`regomech case DIR` alone runs the whole study (its own fill) in the case directory."""
    study = _study(tmp_path, '[sweep]\nmode = "list"\n[sweep.parameters]\n"bed.seed" = [7]\n')
    plan = load_sweep(study)
    out = tmp_path / "out"
    runner.prepare(plan, out)
    cdir = case_dir(out, plan.cases[0].case_id)
    assert main(["case", str(cdir)]) == 0
    rec = json.loads((cdir / CASE_JSON).read_text())
    assert rec["state"] == "done" and rec["outputs"] == {"fill": "fill/bed.json"}
    assert (cdir / "fill" / "bed.restart").is_file()
    assert load_study(out)["fill.n_grains"].iloc[0] > 100
    assert main(["case", str(cdir)]) == 0  # complete: nothing is run again
    assert json.loads((cdir / CASE_JSON).read_text()) == rec


# ---------------------------------------------------------------- faults
def test_sigkill_mid_sweep_then_resume(engine: Engine, tmp_path: Path) -> None:
    study = _study(tmp_path, '[sweep]\nmode = "grid"\n[sweep.parameters]\n'
                             '"contact.friction" = [0.3, 0.4]\n"bed.seed" = [5, 6]\n')
    out = tmp_path / "out"
    log = open(tmp_path / "runner.out", "wb")  # noqa: SIM115
    proc = subprocess.Popen(
        [sys.executable, "-m", "regomech.cli.main", "sweep", str(study), "--out", str(out), "--jobs", "1"],
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )
    try:
        t_end = time.monotonic() + 90
        while time.monotonic() < t_end:  # one case done and the next fill under way
            recs = _records(out) if (out / "cases").is_dir() else {}
            beds = [json.loads(p.read_text()) for p in out.glob("beds/*/state.json")]
            if any(r["state"] == "done" for r in recs.values()) and any(b["state"] == "running" for b in beds):
                break
            assert proc.poll() is None, (tmp_path / "runner.out").read_text()
            time.sleep(0.05)
        else:
            pytest.fail("no case finished in time")
        time.sleep(0.4)  # let LIGGGHTS get going
        # a second runner on the same directory is refused, and changes nothing
        assert main(["sweep", str(study), "--out", str(out), "--jobs", "1"]) == 1
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        log.close()

    # nothing torn: every record parses; the killed fill is 'running' with nobody holding it
    killed = _records(out)
    done_before = {cid: (case_dir(out, cid) / CASE_JSON).read_bytes() for cid, r in killed.items() if r["state"] == "done"}
    assert 1 <= len(done_before) < 4
    for p in out.rglob("*.json"):
        json.loads(p.read_text())
    statuses = {s.case_id: s for s in status.study_status(out)}
    assert all(statuses[cid].state == "done" for cid in done_before)
    assert all(s.state == "pending" for cid, s in statuses.items() if cid not in done_before)

    outcome = run_local(load_sweep(study), out, jobs=2)
    assert outcome.ok
    assert set(outcome.ran) == set(statuses) - set(done_before), "only the missing cases ran"
    for cid, raw in done_before.items():
        assert (case_dir(out, cid) / CASE_JSON).read_bytes() == raw, "a done case was touched"
    df = load_study(out)
    assert len(df) == 4 and df["case_id"].is_unique and (df["state"] == "done").all()
    assert (df["fill.lost_grains"] == 0).all() and df["fill.n_grains"].between(150, 300).all()
    assert not _engine_pids_in(out.resolve()), "a LIGGGHTS run was left behind"


def test_failing_case_is_recorded_others_complete(engine: Engine, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The middle case's engine is stopped by its wall-time limit (0.3 s: the tiny fill needs
    # about a second), the way a real run dies on a cluster; its friction differs so that it
    # has its own bed. (Physically explosive inputs, e.g. SJKR cohesion beyond the grains'
    # stiffness, are refused when the study is read, so they cannot be the failing case.)
    param = "contact.friction"
    study = _study(
        tmp_path,
        '[sweep]\nmode = "zip"\n[sweep.parameters]\n'
        f'"{param}" = [0.0, 0.3, 0.5]\n"engine.walltime_s" = [14400.0, 0.3, 14400.0]\n',
    )
    out = tmp_path / "out"
    assert main(["sweep", str(study), "--out", str(out), "--jobs", "2"]) == 3
    df = load_study(out).set_index(param)
    assert list(df["state"]) == ["done", "failed", "done"]
    bad = json.loads((case_dir(out, df.loc[0.3, "case_id"]) / CASE_JSON).read_text())
    assert "LIGGGHTS run" in bad["reason"] and "wall-time limit" in bad["reason"]
    assert "last lines]" in bad["excerpt"]  # the engine's own output is quoted
    assert df.loc[[0.0, 0.5], "fill.n_grains"].between(100, 300).all()
    capsys.readouterr()
    assert main(["status", str(study), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2 done, 0 running, 1 failed, 0 pending" in text and "LIGGGHTS run" in text

    bed_state = out / "beds" / bad["fill_key"] / "state.json"
    attempts = json.loads(bed_state.read_text())["attempts"]
    outcome = run_local(load_sweep(study), out, jobs=2)  # failed cases stay failed ...
    assert outcome.ran == [] and outcome.filled == []
    assert json.loads(bed_state.read_text())["attempts"] == attempts
    outcome = run_local(load_sweep(study), out, jobs=2, retry_failed=True)  # ... unless retried
    assert outcome.filled == [bad["fill_key"]]
    assert json.loads(bed_state.read_text())["attempts"] == attempts + 1
    assert outcome.counts() == {"done": 2, "running": 0, "failed": 1, "pending": 0}


# ---------------------------------------------------------------- Slurm
@pytest.mark.slurm
def test_slurm_matches_local(local_run: tuple[Path, pd.DataFrame], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    if not slurm_available():
        pytest.skip("no Slurm cluster: sinfo is missing or shows no idle node (run .ci/slurm_up.sh as root)")
    _, local = local_run
    out = tmp_path / "slurm_study"
    assert main(["sweep", str(TINY), "--out", str(out), "--executor", "slurm", "--no-wait",
                 "--time", "00:10:00", "--mem", "500M", "--sbatch-line", "#SBATCH --comment=regomech-test"]) == 0
    t_end = time.monotonic() + SLURM_WAIT_S
    while time.monotonic() < t_end:
        counts = status.status_counts(status.study_status(out))
        if counts["done"] + counts["failed"] == 4:
            break
        time.sleep(1.0)
    capsys.readouterr()
    assert main(["status", str(TINY), "--out", str(out)]) == 0
    assert "4 done, 0 running, 0 failed, 0 pending" in capsys.readouterr().out

    # scripts and task lists are kept; tasks use this interpreter and absolute paths
    sub = out / "slurm" / "001"
    fills = (sub / "fills-r1.txt").read_text().splitlines()
    assert len(fills) == 4 and all(f"{sys.executable} -m regomech.cli.main bed {out}/beds/" in ln for ln in fills)
    case_lines = [ln for p in sorted(sub.glob("cases-*.txt")) for ln in p.read_text().splitlines()]
    assert len(case_lines) == 4 and all(f"{sys.executable} -m regomech.cli.main case {out}/cases/c-" in ln for ln in case_lines)
    assert all("--comment=regomech-test" in p.read_text() for p in sub.glob("*.sbatch"))
    submission = json.loads((sub / "submission.json").read_text())
    assert all(group["dependency"] for group in submission["cases"])  # each case array waits for its fill
    assert all(r["slurm_job"] for r in _records(out).values())

    df = load_study(out)
    assert list(df["case_id"]) == list(local["case_id"])
    assert (df["state"] == "done").all()
    metrics = [c for c in local.columns if c.startswith("fill.") and not c.endswith("wall_s")]
    for col in metrics:
        if pd.api.types.is_numeric_dtype(local[col]) and not pd.api.types.is_bool_dtype(local[col]):
            pd.testing.assert_series_equal(df[col].astype(float), local[col].astype(float), rtol=1e-9, check_names=False)
        else:
            assert list(df[col]) == list(local[col]), col

    # nothing left to do: a second submission submits nothing
    outcome = slurm_submit.run_slurm(load_sweep(TINY), out, slurm_submit.SlurmSettings(time_limit="00:10:00"))
    assert outcome.job_ids == [] and outcome.ok


# ---------------------------------------------------------------- no engine, no cluster
def _fake_study_dir(out: Path) -> None:
    """A study directory as a sweep leaves it, written by hand: two cases, one bed."""
    cases = [
        {"index": 0, "case_id": "c-000000000001", "params": {"wheel.spin_rate_rads": 0.3, "gravity": "mars"}, "fill_key": "k1"},
        {"index": 1, "case_id": "c-000000000002", "params": {"wheel.spin_rate_rads": 0.6, "gravity": 3.71}, "fill_key": "k1"},
    ]
    (out / "beds" / "k1" / "fill").mkdir(parents=True)
    (out / "beds" / "k1" / "fill" / "bed.json").write_text(json.dumps(
        {"n_grains": 200, "bulk_density_kgm3": 1550.5, "layers": [{"n_grains": 200}], "liggghts_version": "3.8",
         "measurement_region_m": {"x": [0, 1], "grid_spacing_m": 0.001}, "target": None, "settled": True}))
    (out / "beds" / "k1" / "fill" / "bed.restart").write_text("x")
    (out / "sweep.json").write_text(json.dumps({"cases": cases}))
    for i, c in enumerate(cases):
        cdir = case_dir(out, c["case_id"])
        (cdir / "wheel").mkdir(parents=True)
        done = i == 0
        rec = {"state": "done" if done else "failed", "run_s": 1.5, "attempts": 1, "reason": None if done else "boom",
               "fill_key": "k1", "outputs": {"fill": "../../beds/k1/fill/bed.json", "wheel": "wheel/summary.json"}}
        (cdir / CASE_JSON).write_text(json.dumps(rec))
        if done:
            (cdir / "wheel" / "summary.json").write_text(json.dumps(
                {"steady_torque_mean_Nm": 1.25, "spin_rate_rads": c["params"]["wheel.spin_rate_rads"],
                 "peak": {"torque_Nm": 2.0, "at": {"time_s": 0.5}}, "series": [1, 2, 3]}))
            (cdir / "wheel" / "timeseries.csv").write_text("time_s,torque_Nm\n0.0,0.1\n0.1,0.2\n")
            (cdir / "triaxial").mkdir()
            (cdir / "triaxial" / "strength.json").write_text(json.dumps({"peak": {"friction_angle_deg": 31.5}}))


def test_results_table_flattening(tmp_path: Path) -> None:
    from regomech.execution.results import collect, load_timeseries

    out = tmp_path / "study"
    _fake_study_dir(out)
    df, parquet, csv = collect(out)
    assert list(df["case_id"]) == ["c-000000000001", "c-000000000002"]
    assert list(df["state"]) == ["done", "failed"]
    assert list(df["gravity"]) == ["mars", "3.71"]  # mixed text and numbers -> text (Parquet needs one type)
    assert df.loc[0, "fill.n_grains"] == 200 and df.loc[1, "fill.n_grains"] == 200  # failed case, bed fine
    assert str(df["fill.n_grains"].dtype) == "Int64"
    assert df.loc[0, "fill.measurement_region_m.grid_spacing_m"] == 0.001
    assert df.loc[0, "wheel.peak.at.time_s"] == 0.5 and df.loc[0, "triaxial.peak.friction_angle_deg"] == 31.5
    assert pd.isna(df.loc[1, "wheel.steady_torque_mean_Nm"])
    for absent in ("fill.layers", "fill.liggghts_version", "fill.target", "wheel.series", "fill.measurement_region_m.x"):
        assert absent not in df.columns
    # the summary's echo of a swept parameter does not duplicate its column
    assert list(df.columns).count("wheel.spin_rate_rads") == 1 and "wheel.spin_rate_rads.summary" not in df.columns
    assert df["reason"].tolist()[1] == "boom" and df["run_s"].tolist() == [1.5, 1.5]
    pd.testing.assert_frame_equal(pd.read_parquet(parquet), df, check_dtype=False)
    assert list(pd.read_csv(csv)["case_id"]) == list(df["case_id"])
    ts = load_timeseries(out, step="wheel", file="timeseries.csv")
    assert list(ts.columns[:3]) == ["case_id", "wheel.spin_rate_rads", "gravity"]
    assert list(ts["case_id"]) == ["c-000000000001"] * 2 and list(ts["torque_Nm"]) == [0.1, 0.2]
    assert load_timeseries(out, step="triaxial", file="curve.csv").empty


def test_slurm_submission_layout_without_cluster(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Scripts, task lists, dependencies and records of a submission (sbatch faked)."""
    from regomech.execution import slurm
    from regomech.execution import local  # select_work looks _slurm_states up there

    submitted: list[tuple[Path, tuple[str, ...], str]] = []

    def fake_submit(script: Path, array: str | None = None, dependency=(), dependency_type="afterok") -> str:  # noqa: ANN001
        submitted.append((Path(script), tuple(dependency), dependency_type))
        return str(500 + len(submitted))

    monkeypatch.setattr(slurm, "submit", fake_submit)
    monkeypatch.setattr(local, "_slurm_states", lambda ids: {})
    study = _study(tmp_path, '[sweep]\nmode = "grid"\n[sweep.parameters]\n'
                             '"contact.friction" = [0.3, 0.5]\n"engine.walltime_s" = [3600.0, 7200.0]\n')
    plan = load_sweep(study)
    out = tmp_path / "out"
    settings = slurm_submit.SlurmSettings(partition="debug", time_limit="00:20:00", mem_per_task="1G", account="proj",
                                       extra_sbatch_lines=("#SBATCH --qos=short",))
    outcome = slurm_submit.submit_slurm(plan, out, settings, python="/opt/py/bin/python")
    assert len(plan.beds()) == 2 and len(submitted) == 3  # one fill array, one case array per bed
    fill_script, deps, _ = submitted[0]
    assert fill_script.name == "fills-r1.sbatch" and deps == ()
    assert {d for _, d, _ in submitted[1:]} == {("501_0",), ("501_1",)}
    assert all(t == "afterok" for _, _, t in submitted)
    text = fill_script.read_text()
    for line in ("#SBATCH --partition=debug", "#SBATCH --time=00:20:00", "#SBATCH --account=proj",
                 "#SBATCH --mem-per-cpu=1024M", "#SBATCH --qos=short", "#SBATCH --ntasks=1", "#SBATCH --array=0-1"):
        assert line in text.splitlines()
    tasks = (fill_script.parent / "fills-r1.txt").read_text().splitlines()
    assert all("/opt/py/bin/python -m regomech.cli.main bed " + str(out.absolute() / "beds") in t for t in tasks)
    for case in plan.cases:
        rec = json.loads((case_dir(out, case.case_id) / CASE_JSON).read_text())
        assert rec["state"] == "pending" and rec["slurm_job"].startswith(("502_", "503_"))
    beds = [json.loads(p.read_text()) for p in out.glob("beds/*/state.json")]
    assert sorted(b["slurm_job"] for b in beds) == ["501_0", "501_1"]
    sub = json.loads((out / "slurm" / "001" / "submission.json").read_text())
    assert [g["job"] for g in sub["cases"]] == ["502", "503"] and outcome.job_ids == ["501", "502", "503"]
    # queued jobs are not submitted twice
    monkeypatch.setattr(local, "_slurm_states", lambda ids: {i: "PENDING" for i in ids})
    again = slurm_submit.submit_slurm(plan, out, settings, python="/opt/py/bin/python")
    assert again.job_ids == [] and len(submitted) == 3


@pytest.mark.slurm
@pytest.mark.engine
@pytest.mark.slow
def test_shipped_wheel_sweep_on_slurm(tmp_path: Path) -> None:
    """studies/sweep_friction_gravity.toml on the real cluster: 6 wheel digs, one table in pandas,
    and the gravity trend it exists to show: torque falls with the weight (Earth > Mars > Moon,
    about in proportion), and the wheel sinks less under its static load on the Moon than on
    Earth. Finer sinkage orderings are not asserted: each case pours its own bed at its own
    gravity, and at friction 0.7 these small beds gave Mars 17.7 mm vs Earth 17.2 mm of static
    sinkage, and after the 0.5 s dig (mostly excavation) Moon 34.5 mm vs Earth 33.4 mm."""
    if not slurm_available():
        pytest.skip("no Slurm cluster: sinfo is missing or shows no idle node (run .ci/slurm_up.sh as root)")
    import regomech

    study = STUDIES / "sweep_friction_gravity.toml"
    out = tmp_path / "sweep"
    assert main(["sweep", str(study), "--out", str(out), "--executor", "slurm", "--time", "00:20:00"]) == 0
    df = regomech.load_study(out)
    assert len(df) == 6 and (df["state"] == "done").all()
    assert {"contact.friction", "gravity", "wheel.steady_torque_mean_Nm", "wheel.final_sinkage_m"} <= set(df.columns)
    assert (out / "results.parquet").is_file() or main(["collect", str(study), "--out", str(out)]) == 0
    for mu, grp in df.groupby("contact.friction"):
        by_g = grp.set_index("gravity")
        torque = by_g["wheel.steady_torque_mean_Nm"]
        assert torque["moon"] < torque["mars"] < torque["earth"], mu
        static = by_g["wheel.sinkage_at_spin_start_m"]
        assert static["moon"] < static["earth"], mu
    ts = regomech.execution.results.load_timeseries(out, step="wheel", file="timeseries.csv")
    assert {"case_id", "time_s", "torque_Nm"} <= set(ts.columns) and ts["case_id"].nunique() == 6
