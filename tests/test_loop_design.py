"""Design size and multi-fidelity screening of the loop (issue 15 item 8), no engine.

The design size changes the planned run counts as documented (regomech.calibration.design); bad
values are refused before anything runs; the cheap fidelity has the documented cuts; the screen
confirms only the top candidates. The screened loop runs on a stand-in wheel model
(:class:`StandInWheel`: torque and sinkage analytic in friction, cohesion and rolling friction,
with a small bed-length and bed-seed term), on data made by it with cohesion.
"""
from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
import pandas as pd
import pytest

from regomech.calibration.criteria import CONFOUND_MARGIN_BIC, MAX_ROUNDS
from regomech.calibration.design import DESIGNS, LEVEL_FRACTIONS, Design, design_magnitudes, make_design
from regomech.calibration.evaluator import Evaluator, RunOutput
from regomech.calibration.fidelity import CHEAP, Fidelity, cheap_measured, cheap_study_dict, choose_screened
from regomech.calibration.loop import LoopRun, run_loop
from regomech.calibration.measured import Measured, load_measured
from regomech.calibration.model import model_study_dict
from regomech.calibration.plan import plan_loop
from regomech.calibration.progress import CostEntry, CostLedger, role_effect
from regomech.errors import ConfigError
from regomech.study.load import read_study_dict

REPO = Path(__file__).resolve().parent.parent
MEASURED = REPO / "studies" / "measured"
BASE = read_study_dict(MEASURED / "base_wheel.toml")
RIG = MEASURED / "wheel_rig_torque.toml"
WHEEL4 = ["rig_friction_torque", "cohesion", "rolling_resistance", "bed_compaction"]


def _lp(m: Measured, candidates: list[str] | None, design: Design | None = None, screen: Fidelity | None = None) -> LoopRun:
    return LoopRun(m, BASE, cast(Evaluator, None), candidates, lambda msg: None, MAX_ROUNDS, True, design=design,
                   screen=screen)


# ---------------------------------------------------------------- the design size
def test_presets_and_the_standard_design_is_the_loops_old_one() -> None:
    assert DESIGNS["standard"] == Design("standard", 3, 3, 2) and DESIGNS["standard"].fractions == (0.1, 0.9)
    assert DESIGNS["small"] == Design("small", 2, 1, 1) and DESIGNS["full"] == Design("full", 5, 5, 3)
    assert all(len(f) == n - 1 for n, f in LEVEL_FRACTIONS.items())
    assert design_magnitudes((0.35, 0.8), 2) == (0.35, 0.8)
    assert design_magnitudes((0.35, 0.8), 1) == (0.8,)
    assert design_magnitudes((0.4, 1.0), 3) == pytest.approx((0.4, 0.7, 1.0))
    assert make_design("small", replicates=1) is DESIGNS["small"]
    d = make_design("small", replicates=0)
    assert (d.name, d.levels, d.replicates, d.candidate_runs) == ("small (custom)", 2, 0, 1)


@pytest.mark.parametrize(("kw", "message"), [
    ({"name": "huge"}, "--design 'huge' is not a design size: one of small, standard, full"),
    ({"levels": 1}, "--levels = 1 is out of range: 2 to 5 levels per free parameter"),
    ({"levels": 6}, "--levels = 6 is out of range"),
    ({"replicates": -1}, "--replicates = -1 is out of range: 0 to 8"),
    ({"candidate_runs": 0}, "--candidate-runs = 0 is out of range: 1 to 3"),
])
def test_a_bad_design_value_is_refused_naming_the_option(kw: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        make_design(**kw)


@pytest.mark.parametrize(("design", "batch1", "per_candidate", "round1"), [
    # reference + star + replicates + 2 runs x 3 DEM candidates (bed_compaction 1 param, cohesion, rolling)
    # round 1: + the baseline's confirmation + one per candidate (the apparatus one's at its fit's friction)
    ("standard", 1 + 2 + 3 + 3 * 2, 3, 1 + 2 + 3 + 6 + 1 + 4),
    ("small", 1 + 1 + 1 + 3 * 1, 2, 1 + 1 + 1 + 3 + 1 + 4),
    ("full", 1 + 4 + 5 + 3 * 3, 4, 1 + 4 + 5 + 9 + 1 + 4),
])
def test_the_design_size_sets_the_planned_run_counts(design: str, batch1: int, per_candidate: int, round1: int) -> None:
    m = load_measured(RIG)
    plan = plan_loop(m, BASE, candidates=WHEEL4, design=make_design(design))
    pl = plan["planned"]
    assert len(plan["runs"]) == pl["batch1"] == pl["batch1_full"] == batch1 and pl["batch1_cheap"] == 0
    assert pl["per_candidate"]["rig_friction_torque"]["design"] == 0  # apparatus: no design run
    assert all(pl["per_candidate"][c]["total"] == per_candidate for c in ("cohesion", "rolling_resistance", "bed_compaction"))
    r = make_design(design).replicates
    # contention at most: each DEM candidate's points (design + best) replicated and a refined fit with its
    # replicates; the rig torque's best run replicated
    contention = 3 * (per_candidate * r + 1 + r) + r
    assert pl["contention"]["max"] == contention
    assert pl["round1"] == {"min": round1, "max": round1, "max_with_contention": round1 + contention}
    roles = [r["role"] for r in plan["runs"]]
    assert roles.count("baseline-design") == make_design(design).levels - 1
    assert sum(r.startswith("replicate") for r in roles) == make_design(design).replicates


def test_zero_replicates_is_said_not_measured() -> None:
    lp = _lp(load_measured(RIG), ["cohesion"], make_design("small", replicates=0))
    assert lp.n_replicates == 0
    assert any("0 replicates: model noise not measured" in n for n in lp.notes())
    assert not any(r.startswith("replicate") for _, r in lp.batch1_requests(lp.reference_params())[0])


# ---------------------------------------------------------------- the cheap fidelity
def test_the_cheap_fidelity_has_the_documented_cuts() -> None:
    m = load_measured(RIG)
    full = model_study_dict(BASE, m)
    cm = cheap_measured(m, CHEAP)
    t_end = float(m.frame["time_s"].iloc[-1])
    assert cm.compare.t_max_s == pytest.approx(m.spin_start_s + 0.6 * (t_end - m.spin_start_s), rel=1e-5)
    cheap = cheap_study_dict(full, cm, CHEAP)
    assert cheap["bed"]["length_m"] == pytest.approx(0.6 * full["bed"]["length_m"])
    assert cheap["wheel"]["dig_s"] < 0.65 * full["wheel"]["dig_s"]
    assert cheap["wheel"]["dig_s"] >= cm.compare.t_max_s - m.spin_start_s
    assert {k: v for k, v in cheap["bed"].items() if k != "length_m"} == {k: v for k, v in full["bed"].items() if k != "length_m"}
    assert CHEAP.as_json()["cost_factor"] == pytest.approx(0.36)
    # the loop's cheap model is that study; its candidates are the DEM ones, its roles prefixed
    lp = _lp(m, WHEEL4, make_design("small"), CHEAP)
    assert lp.cheap is not None and lp.cheap.model["bed"]["length_m"] == cheap["bed"]["length_m"]
    assert [e.name for e in lp.cheap.cands] == ["cohesion", "rolling_resistance", "bed_compaction"]
    assert lp.cheap.n_replicates == 0 and lp.cheap.role_prefix == "cheap/"


def test_the_cheap_bed_is_long_enough_for_every_candidates_grains() -> None:
    """Elongated clumps are larger than the spheres: the wheel needs a longer bed for them, so the
    cheap bed is lengthened for every cheap run (and said), not left to fail in the engine."""
    lp = _lp(load_measured(RIG), ["elongated_grains", "crust"], make_design("small"), CHEAP)
    assert lp.cheap is not None and 0.144 < lp.cheap.model["bed"]["length_m"] < 0.16
    assert any("the cheap bed is" in n and "elongated_grains" in n for n in lp.notes())
    assert any("crust (a joint design) get(s) one point" in n for n in lp.notes())
    from regomech.experiments.geometry_checks import check_study_geometry
    from regomech.study.load import study_from_dict

    for params, role in lp.cheap.batch1_requests(lp.reference_params())[0]:
        check_study_geometry(study_from_dict(copy.deepcopy(lp.cheap.cases(params, role)[1][0][0])))


def test_screen_refusals_before_anything_runs() -> None:
    with pytest.raises(ConfigError, match="--screen-bed = 0.2 is out of range"):
        Fidelity(bed_fraction=0.2)
    with pytest.raises(ConfigError, match="--screen-top = 0 is out of range"):
        Fidelity(top=0)
    with pytest.raises(ConfigError, match="--screen: triax_plain is a triaxial measurement"):
        plan_loop(load_measured(MEASURED / "triax_plain.toml"), read_study_dict(MEASURED / "base_triaxial.toml"),
                  screen=CHEAP)
    with pytest.raises(ConfigError, match="not a valid study.*--screen-bed"):  # a bed too short for the wheel
        plan_loop(load_measured(RIG), BASE, screen=Fidelity(bed_fraction=0.3))


def test_the_screened_plan_counts_cheap_runs_and_the_top_candidates() -> None:
    plan = plan_loop(load_measured(RIG), BASE, candidates=WHEEL4, design=make_design("small"), screen=CHEAP)
    pl = plan["planned"]
    # full: reference, one star run, one replicate; cheap: reference, star, one run per DEM candidate
    assert (pl["batch1_full"], pl["batch1_cheap"]) == (3, 2 + 3)
    assert sum(r["role"].startswith("cheap/") for r in plan["runs"]) == 5
    assert pl["round1"]["min"] == 8 + 1 + 1 and pl["round1"]["max"] == 8 + 1 + 1 + 2
    cheap_cost = [r["cost"].core_hours for r in plan["runs"] if r["role"] == "cheap/reference"][0]
    full_cost = [r["cost"].core_hours for r in plan["runs"] if r["role"] == "reference"][0]
    assert cheap_cost < 0.8 * full_cost


def test_the_rule_confirms_the_top_and_those_within_the_margin() -> None:
    rows = [{"name": "a", "delta_bic": -40.0, "error_drop": 0.5}, {"name": "b", "delta_bic": -40.0 + CONFOUND_MARGIN_BIC / 2,
                                                                     "error_drop": 0.4},
            {"name": "c", "delta_bic": -20.0, "error_drop": 0.6}, {"name": "d", "delta_bic": -60.0, "error_drop": 0.05},
            {"name": "e", "delta_bic": None, "error_drop": None}]
    assert choose_screened(rows, 1) == ["a", "b"]  # d: error drop below half the rule; b within the margin
    assert choose_screened(rows, 3) == ["a", "b", "c"]
    assert choose_screened([{"name": "x", "delta_bic": -3.0, "error_drop": 0.9}], 1) == []  # nothing passes: nothing run


def test_cost_splits_screen_and_full() -> None:
    led = CostLedger()
    led.add(CostEntry("a", "cheap/design:cohesion", 360.0, 1))
    led.add(CostEntry("b", "design:cohesion", 720.0, 1))
    led.add(CostEntry("c", "reference", 720.0, 1))
    s = led.summary()
    assert s["by_fidelity"]["screen"]["core_hours"] == pytest.approx(0.1)
    assert s["by_fidelity"]["full"]["core_hours"] == pytest.approx(0.4)
    assert s["by_effect"]["cohesion"]["runs"] == 2 and role_effect("cheap/reference") == "baseline"


# ---------------------------------------------------------------- a screened loop on a stand-in model
def _model(sd: dict[str, Any], t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Torque and sinkage of the stand-in wheel at dig time ``t`` (s from the spin start)."""
    c = sd["contact"]
    mu, coh, roll = float(c["friction"]), float(c.get("cohesion_energy_density_Jm3", 0.0)) / 1e5, float(c.get("rolling_friction", 0.0))
    bed = 0.01 * (0.24 - float(sd["bed"]["length_m"])) + 0.002 * (int(sd["bed"]["seed"]) % 7 - 3)
    rise = 1.0 - np.exp(-t / 0.05)
    torque = (0.05 + 0.3 * mu + 0.06 * coh) * rise + 0.4 * roll * t + bed
    sink = (0.004 + 0.004 * mu - 0.0006 * coh + 0.004 * roll) * np.sqrt(t / 0.5)
    return torque, sink


class StandInWheel:
    """Serves wheel cases from :func:`_model`; records every request's role and study."""

    backend = "stand-in"
    jobs = 1

    def __init__(self, cache_dir: Path) -> None:
        self.cache_dir = cache_dir
        self.requests: list[tuple[str, dict[str, Any]]] = []

    @property
    def counts(self) -> dict[str, int]:
        return {"dem_runs": len(self.requests), "cached": 0, "failed": 0, "batches": 0}

    def evaluate(self, requests: Sequence[tuple[dict[str, float], dict[str, Any], str]]) -> list[RunOutput]:
        out = []
        for params, sd, role in requests:
            self.requests.append((role, copy.deepcopy(sd)))
            settle, dig = float(sd["wheel"]["settle_s"]), float(sd["wheel"]["dig_s"])
            t = np.arange(0.0, dig + 1e-9, 0.0025)
            torque, sink = _model(sd, t)
            raw = pd.DataFrame({"time_s": settle + t, "torque_Nm": torque, "sinkage_m": sink, "force_z_N": 5.0,
                                "phase": "dig"})
            cid = "c-" + hashlib.sha256(json.dumps(sd, sort_keys=True).encode()).hexdigest()[:12]
            n = int(round(1500 * float(sd["bed"]["length_m"]) / 0.24))
            out.append(RunOutput(cid, dict(params), sd, role, True, summary={"dt_s": 1e-5}, bed={"n_grains": n}, raw=raw))
        return out


def _cohesive_data(tmp: Path) -> Measured:
    """A dig made by the stand-in at friction 0.45, cohesion 2e5 J/m3 (bed seed 7004), with a little noise."""
    t = np.arange(0.0, 0.6, 0.004)
    sd = {"contact": {"friction": 0.45, "cohesion_energy_density_Jm3": 2e5}, "bed": {"length_m": 0.24, "seed": 7004}}
    torque, sink = _model(sd, np.maximum(t - 0.1, 0.0))
    rng = np.random.default_rng(3)
    pd.DataFrame({"time_s": t, "torque_Nm": torque + rng.normal(0, 0.003, t.size),
                  "sinkage_m": sink + rng.normal(0, 5e-5, t.size)}).to_csv(tmp / "dig.csv", index=False)
    (tmp / "dig.toml").write_text('kind = "wheel"\ndata = "dig.csv"\nspin_start_s = 0.1\n[noise]\ntorque_Nm = 0.003\n'
                                  'sinkage_m = 5e-5\n[free]\n"contact.friction" = [0.3, 0.7]\n[compare]\nbin_s = 0.05\n')
    return load_measured(tmp / "dig.toml")


def test_screening_confirms_only_the_top_candidate(tmp_path: Path) -> None:
    m = _cohesive_data(tmp_path)
    ev = StandInWheel(tmp_path / "cache")
    s = run_loop(m, BASE, tmp_path / "out", evaluator=ev, predict=False, max_rounds=1,  # type: ignore[arg-type]
                 candidates=["cohesion", "rolling_resistance", "rig_friction_torque"], design=make_design("small"),
                 screen=CHEAP)
    roles = [r for r, _ in ev.requests]
    scr = s["screening"]
    assert scr["confirmed"] == ["cohesion"] and scr["candidates"][0]["name"] == "cohesion"
    assert "cheap/design:rolling_resistance" in roles and "cheap/design:cohesion" in roles
    assert "design:cohesion" in roles and "confirm:cohesion" in roles
    assert not any(r in ("design:rolling_resistance", "confirm:rolling_resistance") for r in roles)
    cheap = [sd for r, sd in ev.requests if r.startswith("cheap/")]
    assert all(sd["bed"]["length_m"] == pytest.approx(0.144) for sd in cheap)
    assert all(sd["bed"]["length_m"] == pytest.approx(0.24) for r, sd in ev.requests if not r.startswith("cheap/"))
    assert scr["cuts"]["grains"] == [1500, 900] and scr["fidelity"]["bed_fraction"] == 0.6
    cands = {c["name"]: c for c in s["candidates"]} if isinstance(s["candidates"], list) else s["candidates"]
    assert cands["rolling_resistance"]["status"] == "screened out"
    assert "cheap screen" in cands["rolling_resistance"]["reason"]
    assert [e["name"] for e in s["effects_added"]] == ["cohesion"]
    assert s["design"]["name"] == "small" and s["design"]["replicates_run"] == 1
    # the plan said as much before anything ran
    pl = plan_loop(m, BASE, candidates=["cohesion", "rolling_resistance", "rig_friction_torque"],
                   design=make_design("small"), screen=CHEAP)["planned"]
    # both candidates passed (rig torque and cohesion): the contention's runs come on top, within the plan's bound
    extra = [r for r in roles if r.startswith("refine:") or (r.startswith("replicate") and ":" in r)]
    assert len(ev.requests) - len(extra) == pl["round1"]["max"], " ".join(roles)
    assert len(ev.requests) <= pl["round1"]["max_with_contention"] and pl["contention"]["max"] > 0
    assert any("screened on a cheap fidelity" in n for n in s["notes"])


# ---------------------------------------------------------------- on the engine
def test_screened_small_loop_on_the_engine(engine: Any, tmp_path: Path) -> None:
    """wheel_rig_torque, 4 candidates, with the small design and the cheap screen: the cheap runs are on the shorter
    bed and cost less each, only the screen's choice gets full design runs, the rig torque is named."""
    cands = WHEEL4
    m = load_measured(RIG)
    ev = Evaluator(tmp_path / "cache", jobs=1)
    s = run_loop(m, BASE, tmp_path / "out", evaluator=ev, candidates=cands, predict=False, max_rounds=1,
                 design=make_design("small"), screen=CHEAP)
    scr = s["screening"]
    assert scr["cuts"]["bed_length_m"] == [0.24, pytest.approx(0.144)]
    assert scr["cuts"]["grains"][1] < 0.7 * scr["cuts"]["grains"][0]
    full_designs = {r["role"].split(":", 1)[1] for r in s["runs"] if r["role"].startswith("design:")}
    assert full_designs == set(scr["confirmed"]) and len(scr["confirmed"]) <= 2
    fid = s["cost"]["by_fidelity"]
    assert fid["screen"]["runs"] == 5 and fid["screen"]["core_hours"] / 5 < fid["full"]["core_hours"] / fid["full"]["runs"]
    plan = plan_loop(m, BASE, candidates=cands, design=make_design("small"), screen=CHEAP)["planned"]
    assert plan["round1"]["min"] <= s["dem_runs"] <= plan["round1"]["max"] <= 12
    assert [e["name"] for e in s["effects_added"]] == ["rig_friction_torque"]
