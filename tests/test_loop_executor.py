"""The loop's executors without the engine: progress lines with an ETA inside a batch, core-hours per
role and per effect, `regomech loop`'s early option errors, and --resume running only what is unfinished.

A fake executor stands in for ``run_local``: it writes the case and bed records a real runner writes
(``case.json`` with ``run_s``, ``state.json``) and emits the Event objects the executors emit."""
from __future__ import annotations

import copy
import json
import os
from pathlib import Path
from typing import Any

import pytest

from regomech.calibration import evaluator as evaluator_mod
from regomech.calibration.evaluator import Evaluator, LoopExecutor
from regomech.calibration.progress import BatchProgress, CostEntry, CostLedger, batch_eta, format_duration, role_effect
from regomech.errors import ConfigError, ExecutorError
from regomech.execution import local
from regomech.execution.layout import BED_STATE_JSON, CASE_JSON, Event, bed_root, case_dir, now_iso
from regomech.execution.local import SweepOutcome
from regomech.study.load import read_study_dict

REPO = Path(__file__).resolve().parent.parent
STUDY = REPO / "studies" / "measured" / "base_triaxial.toml"


# ---------------------------------------------------------------- progress lines and ETA
def test_progress_lines_give_the_batch_eta() -> None:
    lines: list[str] = []
    p = BatchProgress(4, 2, lines.append)
    p(Event("bed", "k1", "running"))
    p(Event("case", "c-a", "running"))
    p(Event("bed", "k1", "done", "3.0 s"))
    p(Event("case", "c-a", "done", "40.0 s"))
    p(Event("case", "c-a", "done", "40.0 s"))  # run_slurm reports every case again at the end
    p(Event("case", "c-b", "failed", "EngineError: lost atoms\nmore"))
    p(Event("case", "c-c", "done", "80.0 s"))
    p(Event("case", "c-d", "done", "200.0 s"))
    assert lines == [
        "  fill k1 done (3.0 s)",
        # mean 40 s x 3 left / 2 slots = 60 s
        "  run 1/4 done (c-a, 40 s); batch ETA 60 s",
        # the failed run's wall time (from its detail: none) does not enter the mean
        "  run 2/4 failed (c-b: EngineError: lost atoms); batch ETA 40 s",
        # mean 60 s x 1 left / min(2 slots, 1 left) = 60 s
        "  run 3/4 done (c-c, 80 s); batch ETA 60 s",
        "  run 4/4 done (c-d, 3 min)",  # 90 s and over in minutes
    ]


def test_progress_reads_the_wall_time_from_the_record_and_says_when_eta_is_unknown() -> None:
    lines: list[str] = []
    p = BatchProgress(3, 1, lines.append, wall_of={"c-a": 600.0, "c-b": None}.get)
    p(Event("case", "c-b", "failed", "timeout"))
    p(Event("case", "c-a", "done", "1.0 s"))  # the record's run_s wins over the detail
    assert lines == ["  run 1/3 failed (c-b: timeout); batch ETA unknown (no run done yet)",
                     "  run 2/3 done (c-a, 10 min); batch ETA 10 min"]


def test_eta_and_durations() -> None:
    assert batch_eta([], 3, 2) is None
    assert batch_eta([10.0, 30.0], 0, 2) == 0.0
    assert batch_eta([10.0, 30.0], 6, 2) == pytest.approx(60.0)
    assert batch_eta([10.0, 30.0], 6, 0) == pytest.approx(120.0)  # at least one slot
    assert [format_duration(s) for s in (41.4, 120.0, 5400.0, -1.0)] == ["41 s", "2 min", "1.5 h", "?"]


# ---------------------------------------------------------------- core-hours
def test_roles_group_by_effect() -> None:
    assert [role_effect(r) for r in ("reference", "baseline-design", "replicate", "baseline-confirm",
                                     "design:rig_friction_torque", "confirm:bed_compaction", "screen:x",
                                     "predict:triaxial")] == [
        "baseline", "baseline", "baseline", "baseline", "rig_friction_torque", "bed_compaction", "x", "baseline"]


def test_ledger_core_hours() -> None:
    led = CostLedger()
    led.add(CostEntry("c1", "reference", 3600.0, 2))
    led.add(CostEntry("k1", "reference", 360.0, 2, kind="fill"))
    led.add(CostEntry("c2", "design:wall_friction", 1800.0, 4))
    led.add(CostEntry("c2", "confirm:wall_friction", 1800.0, 4, cached=True))
    s = led.summary()
    assert s["core_hours"] == pytest.approx(2.0 + 0.2 + 2.0)
    assert s["fill_core_hours"] == pytest.approx(0.2)
    assert s["by_effect"] == {"baseline": {"core_hours": pytest.approx(2.2), "runs": 1, "cached": 0, "fills": 1},
                              "wall_friction": {"core_hours": pytest.approx(2.0), "runs": 1, "cached": 1, "fills": 0}}
    assert s["by_role"]["confirm:wall_friction"] == {"core_hours": 0.0, "runs": 0, "cached": 1, "fills": 0}


class FakeRunLocal:
    """``run_local`` as the Evaluator calls it: records like a runner's, events like the pool's."""

    def __init__(self, walls: dict[int, float], fill_s: float = 6.0, done: bool = True) -> None:
        self.walls = walls  # case index in the plan -> run_s (missing: 100 s)
        self.fill_s = fill_s
        self.done = done
        self.calls: list[list[str]] = []

    def __call__(self, plan: Any, out_dir: Path, *, jobs: int | None = None, retry_failed: bool = False,
                 on_event: Any = None, **_: Any) -> SweepOutcome:
        out_dir = Path(out_dir)
        self.calls.append([c.case_id for c in plan.cases])
        filled = []
        for key in plan.beds():
            root = bed_root(out_dir, key)
            root.mkdir(parents=True, exist_ok=True)
            (root / BED_STATE_JSON).write_text(json.dumps({"state": "done", "run_s": self.fill_s}))
            filled.append(key)
            if on_event:
                on_event(Event("bed", key, "done", f"{self.fill_s:.1f} s"))
        for case in plan.cases:
            cdir = case_dir(out_dir, case.case_id)
            (cdir / "triaxial").mkdir(parents=True, exist_ok=True)
            (cdir / "triaxial" / "summary.json").write_text("{}")
            wall = self.walls.get(case.index, 100.0)
            state = "done" if self.done else "running"
            (cdir / CASE_JSON).write_text(json.dumps({
                "state": state, "run_s": wall, "finished_at": now_iso(),
                "outputs": {"triaxial": "triaxial/summary.json"}}))
            if on_event and self.done:
                on_event(Event("case", case.case_id, "done", f"{wall:.1f} s"))
        return SweepOutcome(out_dir, {c.case_id: "done" for c in plan.cases}, ran=[c.case_id for c in plan.cases],
                            filled=filled)


def _study(friction: float) -> dict[str, Any]:
    sd = copy.deepcopy(read_study_dict(STUDY))
    sd["contact"]["friction"] = friction
    sd["engine"]["ranks"] = 2
    return sd


def test_evaluator_accounts_core_hours_per_effect_and_logs_each_run(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeRunLocal({0: 360.0, 1: 720.0, 2: 1080.0})
    monkeypatch.setattr(local, "run_local", fake)
    lines: list[str] = []
    ev = Evaluator(tmp_path / "cache", log=lines.append, executor=LoopExecutor("local", jobs=2))
    a, b, c = _study(0.5), _study(0.6), _study(0.7)
    out = ev.evaluate([({}, a, "reference"), ({"wall_friction:mu": 0.3}, b, "design:wall_friction"),
                       ({}, c, "design:bed_compaction"), ({}, a, "replicate")])  # the last: same case as the first
    assert len(fake.calls) == 1 and len(fake.calls[0]) == 3
    assert [o.cached for o in out] == [False] * 4 and out[3].case_id == out[0].case_id
    runs = [ln for ln in lines if ln.startswith("  run ")]
    # 2 slots, 2 ranks a case: one run at a time; mean 360 s x 2 left = 12 min
    assert runs[0] == f"  run 1/3 done ({out[0].case_id}, 6 min); batch ETA 12 min"
    assert runs[2] == f"  run 3/3 done ({out[2].case_id}, 18 min)"
    by = ev.core_hours_by_effect()
    fill_h = 3 * 6.0 * 2 / 3600  # three beds (the friction is a fill input), each charged to its first request
    assert by["baseline"]["core_hours"] == pytest.approx(360 * 2 / 3600 + fill_h / 3, abs=1e-6)
    assert (by["baseline"]["runs"], by["baseline"]["cached"], by["baseline"]["fills"]) == (1, 1, 1)
    assert by["wall_friction"]["core_hours"] == pytest.approx(720 * 2 / 3600 + fill_h / 3, abs=1e-6)
    assert by["bed_compaction"]["core_hours"] == pytest.approx(1080 * 2 / 3600 + fill_h / 3, abs=1e-6)
    # a second loop on the same Evaluator: its cost (the change of counts["ledger_entries"]) is its own
    mark = ev.counts["ledger_entries"]
    ev.evaluate([({}, _study(0.8), "design:wall_friction")])
    own = ev.cost_of_last(ev.counts["ledger_entries"] - mark)
    assert set(own["by_effect"]) == {"wall_friction"} and own["by_effect"]["wall_friction"]["runs"] == 1
    assert own["core_hours"] == pytest.approx((360.0 + 6.0) * 2 / 3600, abs=1e-6)  # the fake's case 0 and bed
    assert ev.cost["core_hours"] == pytest.approx(own["core_hours"] + (360 + 720 + 1080) * 2 / 3600 + fill_h, abs=1e-5)
    assert ev.cost_of_last(0)["core_hours"] == 0.0 and ev.cost_of_last(0)["by_effect"] == {}
    # a second Evaluator on the same cache: every run is read back, none costs anything
    ev2 = Evaluator(tmp_path / "cache", executor=LoopExecutor("local", jobs=2))
    out2 = ev2.evaluate([({}, b, "confirm:wall_friction"), ({}, a, "reference")])
    assert len(fake.calls) == 2 and all(o.cached for o in out2)
    cost = ev2.cost
    assert cost["core_hours"] == 0.0 and cost["executor"] == "local"
    assert cost["by_effect"]["wall_friction"] == {"core_hours": 0.0, "runs": 0, "cached": 1, "fills": 0}
    assert ev2.counts["cached"] == 2 and ev2.counts["dem_runs"] == 0


def test_a_run_left_unfinished_is_an_error_naming_resume(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(local, "run_local", FakeRunLocal({}, done=False))
    ev = Evaluator(tmp_path / "cache", executor=LoopExecutor("local", jobs=1))
    with pytest.raises(ExecutorError, match="did not finish.*--resume"):
        ev.evaluate([({}, _study(0.5), "reference")])


# ---------------------------------------------------------------- resume: only the unfinished runs run
def test_resume_runs_only_the_cases_a_killed_loop_left_unfinished(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """A case whose record says 'running' but whose lock nobody holds (its runner was killed) is
    chosen again by the execution layer's select_work; done and failed ones are not."""
    fake = FakeRunLocal({})
    monkeypatch.setattr(local, "run_local", fake)
    cache = tmp_path / "cache"
    reqs = [({}, _study(f), "reference") for f in (0.5, 0.6, 0.7)]
    Evaluator(cache, executor=LoopExecutor("local", jobs=1)).evaluate(reqs)
    ids = fake.calls[0]
    # the second case was killed mid-run: its record still says running, with a dead pid
    rec = json.loads((case_dir(cache, ids[1]) / CASE_JSON).read_text())
    rec.update(state="running", run_s=None, pid=2 ** 22 + 7, host=os.uname().nodename)
    (case_dir(cache, ids[1]) / CASE_JSON).write_text(json.dumps(rec))
    # the third failed deterministically: it is read back, not run again
    rec3 = json.loads((case_dir(cache, ids[2]) / CASE_JSON).read_text())
    rec3.update(state="failed", reason="EngineError: lost atoms")
    (case_dir(cache, ids[2]) / CASE_JSON).write_text(json.dumps(rec3))

    from regomech.execution.local import select_work

    seen: list[list[str]] = []
    real_select = select_work

    def checked(plan: Any, out_dir: Path, *a: Any, **kw: Any) -> SweepOutcome:
        seen.append([c.case_id for c in real_select(plan, out_dir, False).cases])
        return fake(plan, out_dir, *a, **kw)

    monkeypatch.setattr(local, "run_local", checked)
    ev = Evaluator(cache, executor=LoopExecutor("local", jobs=1))
    out = ev.evaluate(reqs)
    assert seen == [[ids[1]]]  # the batch held only the killed case, and select_work took it
    assert [o.cached for o in out] == [True, False, True]
    assert not out[2].ok and "lost atoms" in out[2].reason
    assert ev.counts["dem_runs"] == 1


# ---------------------------------------------------------------- CLI: options checked before anything runs
def _cli(argv: list[str]) -> int:
    from regomech.cli.main import main

    return main(argv)


@pytest.mark.parametrize(("extra", "message"), [
    (["--executor", "slurm", "--max-parallel", "0"], "--max-parallel = 0"),
    (["--executor", "slurm", "--time", "1 hour"], "--time"),
    (["--executor", "slurm", "--mem", "lots"], "--mem"),
    (["--executor", "slurm", "--poll", "0"], "--poll"),
    (["--jobs", "0"], "--jobs = 0"),
    (["--replicates", "-1"], "--replicates = -1 is out of range: 0 to 8"),  # 0 is allowed: no model noise, said so
    (["--replicates", "9"], "--replicates = 9 is out of range: 0 to 8"),
    (["--levels", "1"], "--levels = 1 is out of range: 2 to 5"),
    (["--candidate-runs", "4"], "--candidate-runs = 4 is out of range: 1 to 3"),
    (["--design", "huge"], "--design 'huge' is not a design size: one of small, standard, full"),
    (["--screen", "cheap"], "--screen: triax_plain is a triaxial measurement"),
    (["--screen", "fast"], "--screen 'fast' is not a screen: one of cheap"),
    (["--screen", "cheap", "--screen-time", "0.1"], "--screen-time = 0.1 is out of range"),
    (["--screen-top", "2"], "need --screen cheap"),
])
def test_cli_loop_refuses_bad_executor_options(extra: list[str], message: str, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(evaluator_mod.Evaluator, "evaluate", lambda *a, **k: pytest.fail("a DEM run started"))
    rc = _cli(["loop", str(REPO / "studies/measured/triax_plain.toml"), "--study", str(STUDY),
               "--out", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err
    assert rc == 2 and message in err
    assert not (tmp_path / "o").exists()


def test_cli_loop_slurm_without_sbatch_is_refused_early(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    rc = _cli(["loop", str(REPO / "studies/measured/triax_plain.toml"), "--study", str(STUDY),
               "--out", str(tmp_path / "o"), "--executor", "slurm"])
    err = capsys.readouterr().err
    assert rc == 2 and "--executor slurm: sbatch is not on PATH" in err
    assert not (tmp_path / "o").exists()


def test_cli_resume_needs_a_cache_with_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = _cli(["loop", str(REPO / "studies/measured/triax_plain.toml"), "--study", str(STUDY),
               "--out", str(tmp_path / "o"), "--resume"])
    assert rc == 2 and "--resume: no DEM runs in the cache" in capsys.readouterr().err


def test_loop_executor_checks_its_settings(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not beside it"):
        Evaluator(tmp_path, jobs=2, executor=LoopExecutor("local", jobs=1))
    with pytest.raises(ConfigError, match="not one of"):
        LoopExecutor("pbs")
    with pytest.raises(ConfigError, match="jobs"):
        LoopExecutor("local", jobs=0)
    from regomech.execution.slurm_submit import SlurmSettings

    with pytest.raises(ExecutorError, match="max_parallel"):
        LoopExecutor("slurm", slurm=SlurmSettings(max_parallel=0))


def test_record_poller_reports_runs_and_fills_finished_since_the_batch_began(tmp_path: Path) -> None:
    """What the Slurm batch's progress reads while run_slurm waits: the records the tasks write."""
    from regomech.calibration.progress import RecordPoller

    def write(path: Path, **rec: Any) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(rec))

    write(case_dir(tmp_path, "c-old") / CASE_JSON, state="done", run_s=5.0, finished_at="2000-01-01T00:00:00+00:00")
    events: list[Event] = []
    poller = RecordPoller(tmp_path, ["c-old", "c-a", "c-b", "c-c"], events.append, beds=["k1"])
    write(case_dir(tmp_path, "c-a") / CASE_JSON, state="done", run_s=12.5, finished_at=now_iso())
    write(case_dir(tmp_path, "c-b") / CASE_JSON, state="failed", reason="lost atoms", finished_at=now_iso())
    write(case_dir(tmp_path, "c-c") / CASE_JSON, state="running")
    write(bed_root(tmp_path, "k1") / BED_STATE_JSON, state="done", run_s=3.0, finished_at=now_iso())
    poller.poll()
    assert events == [Event("bed", "k1", "done", "3.0 s"), Event("case", "c-a", "done", "12.5 s"),
                      Event("case", "c-b", "failed", "lost atoms")]  # c-old finished before the batch
    assert poller.max_running == 1
