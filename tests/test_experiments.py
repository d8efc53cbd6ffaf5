"""The experiment registry (regomech.experiments.registry): every consumer of step names derives from it.

Pure checks of the registry and of study validation, then the real engine: a sweep whose cases
run ``["fill", "time_scaling"]`` completes and its metrics reach the collected table (it used
to be recorded failed with KeyError), and a test experiment registered here runs through the
same runner, executor and results paths as the shipped ones.
"""
from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from regomech.execution import layout, runner, status

from regomech.experiments import registry as experiments
from regomech.cli.main import main
from regomech.study.load import read_study_dict, study_from_dict
from regomech.engine.liggghts import Engine
from regomech.errors import ConfigError
from regomech.execution.results import load_study as load_results
from regomech.experiments.pipeline import render_study
from regomech.study.sweep import plan_sweep

from conftest import STUDIES

PLUGINS = Path(__file__).resolve().parent / "plugins"


@pytest.fixture
def probe() -> Iterator[experiments.Experiment]:
    """The test experiment, registered for one test only."""
    sys.path.insert(0, str(PLUGINS))
    exp = experiments.register(experiments.Experiment(
        "probe", "probe_experiment", needs_bed=True, summary_file="probe/summary.json",
        templates=("probe.in.j2",), description="test experiment: the bed at rest", stress_scale="fill"))
    try:
        yield exp
    finally:
        experiments.unregister("probe")
        sys.path.remove(str(PLUGINS))


def _tiny(steps: list[str]) -> dict:
    d = read_study_dict(STUDIES / "sweep_tiny.toml")
    d.pop("sweep")
    d["steps"] = steps
    return d


def test_registry_order_and_outputs() -> None:
    assert experiments.names()[:3] == ("fill", "wheel", "triaxial")
    assert {"time_scaling", "testbed"} <= set(experiments.names())
    assert layout.STEP_OUTPUTS["time_scaling"] == "time_scaling/comparison.json"
    assert dict(layout.STEP_OUTPUTS) == {n: experiments.get(n).summary_file for n in experiments.names()}
    with pytest.raises(ConfigError, match="unknown experiment 'plate'.*registered: fill, wheel"):
        experiments.get("plate")


def test_steps_are_validated_against_the_registry(probe: experiments.Experiment) -> None:
    with pytest.raises(ConfigError, match=r"unknown experiment\(s\) \['plate'\]"):
        study_from_dict(_tiny(["fill", "plate"]))
    with pytest.raises(ConfigError, match="in the order fill, wheel, triaxial"):
        study_from_dict(_tiny(["fill", "triaxial", "wheel"]))
    assert study_from_dict(_tiny(["fill", "probe"])).steps == ("fill", "probe")
    assert layout.STEP_OUTPUTS["probe"] == "probe/summary.json"  # a live view


def test_registered_experiment_renders_through_the_runner(probe: experiments.Experiment, tmp_path: Path) -> None:
    written = render_study(study_from_dict(_tiny(["fill", "probe"])), tmp_path)
    deck = tmp_path / "probe" / "probe.in"
    assert deck in written and "read_restart bed.restart" in deck.read_text()
    assert "pair_style gran model hertz" in deck.read_text()  # the package's pieces, included


def test_validating_a_study_imports_no_heavy_library() -> None:
    code = ("import sys; from regomech.study.load import load_study; load_study(sys.argv[1]); "
            "heavy = [m for m in ('meshio', 'gmsh', 'pyvista', 'matplotlib', 'scipy') if m in sys.modules]; "
            "print(heavy); raise SystemExit(1 if heavy else 0)")
    r = subprocess.run([sys.executable, "-c", code, str(STUDIES / "quickstart.toml")], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.engine
def test_registered_experiment_runs_through_executor_and_results(
    probe: experiments.Experiment, engine: Engine, tmp_path: Path
) -> None:
    d = _tiny(["fill", "probe"])
    d["sweep"] = {"mode": "grid", "parameters": {"contact.friction": [0.4]}}
    plan = plan_sweep(study_from_dict(d))
    out = tmp_path / "study"
    runner.prepare(plan, out)
    (case,) = plan.cases
    bed = layout.bed_root(out, case.fill_key)
    runner.run_bed(bed, engine)
    rec = runner.run_case(layout.case_dir(out, case.case_id), engine=engine)
    assert rec["state"] == "done" and rec["outputs"]["probe"] == "probe/summary.json"
    assert status.case_complete(layout.case_dir(out, case.case_id))
    df = load_results(out)
    assert df.loc[0, "state"] == "done"
    # mass conservation through the plugin's own run: every grain of the bed is still there
    assert df.loc[0, "probe.n_before"] == df.loc[0, "probe.n_after"] == df.loc[0, "fill.n_grains"] > 100


@pytest.mark.engine
@pytest.mark.slow
def test_time_scaling_sweep_completes_and_is_collected(tmp_path: Path) -> None:
    d = read_study_dict(STUDIES / "quickstart.toml")
    d.update(name="ts_tiny", steps=["fill", "time_scaling"])
    d["bed"] = {**d["bed"], "length_m": 0.2, "width_m": 0.08, "fill_height_m": 0.04, "box_height_m": 0.16}
    d["wheel"] = {**d["wheel"], "settle_s": 0.05, "dig_s": 0.12, "render": False,
                  "geometry": {**d["wheel"]["geometry"], "diameter_m": 0.07, "width_m": 0.04}}
    d["time_scaling"] = {"factors": [1.0, 2.0]}
    d["sweep"] = {"mode": "grid", "parameters": {"wheel.effective_mass_kg": [0.8]}}
    d.pop("triaxial", None)
    from regomech.calibration.measured import toml_dumps

    path = tmp_path / "ts.toml"
    path.write_text(toml_dumps(d))
    out = tmp_path / "study"
    assert main(["sweep", str(path), "--out", str(out), "--executor", "local", "-q"]) == 0
    assert main(["collect", str(path), "--out", str(out)]) == 0
    df = load_results(out)
    assert list(df["state"]) == ["done"]
    cols = [c for c in df.columns if c.startswith("time_scaling.")]
    assert cols, "no time_scaling metrics in the collected table"
    assert df.loc[0, "fill.lost_grains"] == 0
