"""Contention (regomech.calibration.contention) and the surrogate's interaction term, no engine.

A round with two or more significant candidates, one of them a DEM effect, scores each under its
own realisation scatter. The stand-in's runs report a stated response (a test of the loop's
arithmetic and decision, not of any physics): a cohesion whose realisations scatter in level ten
times more than the plain bed's, against a rig torque that only shifts the torque.
"""
from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from regomech.calibration.evaluator import RunOutput
from regomech.calibration.loop import LoopRun
from regomech.calibration.measured import load_measured
from regomech.calibration.progress import role_effect
from regomech.calibration.realisations import is_replicate, replicate_index, replicate_role
from regomech.calibration.surrogate import Surrogate, build_increments, build_interactions
from regomech.study.load import read_study_dict
from stand_in import StandIn
from test_curve_states import DT, SETTLE

REPO = Path(__file__).resolve().parent.parent
BASE_WHEEL = REPO / "studies" / "measured" / "base_wheel.toml"
T_KEY, C_KEY = "crust:thickness_m", "crust:cohesion_energy_density_Jm3"


# ---------------------------------------------------------------- roles
def test_an_effects_replicate_role_keeps_its_seed_and_names_its_effect() -> None:
    assert replicate_role(2, "crust") == "replicate-2:crust" and replicate_role(1, "crust") == "replicate:crust"
    assert [replicate_index(r) for r in ("replicate:crust", "replicate-3:crust", "refine:crust")] == [1, 3, 0]
    assert is_replicate("replicate-2:crust") and not is_replicate("refine:crust")
    assert [role_effect(r) for r in ("replicate-2:crust", "refine:crust", "replicate", "replicate-2")] == [
        "crust", "crust", "baseline", "baseline"]
    m = load_measured(REPO / "studies" / "measured" / "wheel_crust.toml")
    lp = LoopRun(m, read_study_dict(BASE_WHEEL), None, [], lambda msg: None, 1, True)  # type: ignore[arg-type]
    ref = lp.reference_params()
    seed = int(lp.study_for(ref, "reference")["bed"]["seed"])
    assert int(lp.study_for(ref, "replicate-2:crust")["bed"]["seed"]) == seed + 2


# ---------------------------------------------------------------- the interaction of a joint design
def _run(cid: str, f: float, t: float, c: float, role: str = "design:crust") -> RunOutput:
    return RunOutput(cid, {"contact.friction": f, T_KEY: t, C_KEY: c}, {}, role, True)


def _bilinear(f: float, t: float, c: float) -> np.ndarray:
    """A response with a strong thickness x cohesion interaction (a crust: no cohesion, no effect)."""
    x = np.linspace(0.0, 1.0, 6)
    return 0.3 + 0.5 * f + (t * 1e2) * (c / 1e5) * (0.2 + x) + 0.05 * (t * 1e2) - 0.01 * (c / 1e5) * x


def test_the_interaction_makes_a_factorial_exact_at_its_four_corners() -> None:
    runs = [_run("a", 0.5, 0.012, 1.4e5), _run("b", 0.5, 0.024, 1.4e5), _run("c", 0.5, 0.012, 3.2e5),
            _run("d", 0.5, 0.024, 3.2e5), _run("e", 0.34, 0.012, 1.4e5, "baseline-design")]
    vecs = {r.case_id: _bilinear(r.params["contact.friction"], r.params[T_KEY], r.params[C_KEY]) for r in runs}
    anchor = runs[0]
    inc = build_increments(runs, vecs, ["contact.friction", T_KEY, C_KEY], anchor)
    sur = Surrogate(anchor, vecs["a"], inc)
    far = {"contact.friction": 0.5, T_KEY: 0.024, C_KEY: 3.2e5}
    miss = np.abs(sur(far) - vecs["d"]).max()
    assert miss > 0.1  # the additive surrogate cannot hold the interaction
    sur.interactions = build_interactions(sur, runs, vecs, [(T_KEY, C_KEY)])
    assert len(sur.interactions) == 1
    for r in runs:
        np.testing.assert_allclose(sur(r.params), vecs[r.case_id], atol=1e-12)
    mid = {"contact.friction": 0.42, T_KEY: 0.018, C_KEY: 2.3e5}  # bilinear in the pair: exact inside the rectangle
    np.testing.assert_allclose(sur(mid), _bilinear(0.42, 0.018, 2.3e5), atol=1e-12)
    # no far corner, no interaction
    assert build_interactions(Surrogate(anchor, vecs["a"], inc), runs[:3], vecs, [(T_KEY, C_KEY)]) == []


# ---------------------------------------------------------------- the stand-in loop
TRUE_FRICTION, TRUE_COHESION = 0.5, 2.0e5
DATA_LEVEL = 0.05  # the data's own realisation: its torque level, for a cohesive bed


def _torque(f: float, c: float, t: np.ndarray) -> np.ndarray:
    """Cohesion adds a level and a rise that friction's shape does not have."""
    return 0.2 + 0.6 * f * (1.0 - np.exp(-t / 0.2)) + 0.05 * (c / 1e5) * (1.0 + 0.4 * (1.0 - np.exp(-t / 0.2)) ** 2)


def _sink(f: float, t: np.ndarray) -> np.ndarray:
    return 0.004 + 0.01 * t * (1.2 - f)


def _level(seed: int, f: float, c: float) -> float:
    """A realisation's torque level: the plain bed's small and set by its seed; a cohesive bed's
    large, and chaotic in its parameters too (a new realisation at every point, as a crust's)."""
    chaos = np.random.default_rng([seed, int(round(c)), int(round(f * 1e4))]).uniform(-1.0, 1.0)
    return 0.003 * ((seed % 3) - 1) + 0.06 * (c / 1e5) * chaos


def _measurement(tmp_path: Path) -> Path:
    t = np.arange(0.0, 1.0 + 1e-9, 0.01)
    pd.DataFrame({"time_s": t, "torque_Nm": _torque(TRUE_FRICTION, TRUE_COHESION, t) + DATA_LEVEL,
                  "sinkage_m": _sink(TRUE_FRICTION, t)}).to_csv(tmp_path / "dig.csv", index=False)
    side = tmp_path / "dig.toml"
    side.write_text(f'kind = "wheel"\ndata = "dig.csv"\nspin_start_s = 0.0\nstudy = "{BASE_WHEEL}"\n'
                    '[noise]\ntorque_Nm = 0.02\nsinkage_m = 0.0003\n'
                    '[free]\n"contact.friction" = [0.3, 0.7]\n[compare]\nbin_s = 0.1\n')
    return side


def _response(cid: str, params: dict[str, float], sd: dict[str, Any], role: str) -> RunOutput:
    f = float(sd["contact"]["friction"])
    c = float(sd["contact"].get("cohesion_energy_density_Jm3", 0.0))
    seed = int(sd["bed"]["seed"])
    t = np.arange(0.0, 1.0 + 1e-9, DT)
    n_settle = int(round(SETTLE / DT))
    time = np.concatenate([np.arange(n_settle) * DT, n_settle * DT + t])
    torque = np.concatenate([np.zeros(n_settle), _torque(f, c, t) + _level(seed, f, c)])
    sink = np.concatenate([np.full(n_settle, 0.004), _sink(f, t) + 1e-5 * ((seed % 3) - 1)])
    raw = pd.DataFrame({"time_s": time, "phase": ["settle"] * n_settle + ["dig"] * len(t), "torque_Nm": torque,
                        "sinkage_m": sink, "force_z_N": 5.9})
    return RunOutput(cid, dict(params), sd, role, True, summary={"dt_s": DT, "sinkage_at_spin_start_m": 0.004}, raw=raw)


@pytest.fixture(scope="module")
def contended(tmp_path_factory: pytest.TempPathFactory) -> LoopRun:
    tmp = tmp_path_factory.mktemp("contention")
    m = load_measured(_measurement(tmp))
    lp = LoopRun(m, read_study_dict(BASE_WHEEL), StandIn(tmp / "c", _response), ["cohesion", "rig_friction_torque"],  # type: ignore[arg-type]
                 lambda msg: None, 2, True)
    lp.result = lp.execute()  # type: ignore[attr-defined]
    return lp


def test_contenders_are_scored_under_their_own_scatter(contended: LoopRun) -> None:
    """Both candidates pass under the plain bed's scatter; under its own the cohesion's level scatter
    is paid in ln det C, not as misfit, and it is added; its record keeps the shared-C one."""
    lp = contended
    r1 = lp.result["rounds"][0]  # type: ignore[attr-defined]
    rec = r1["contention"]
    assert set(rec["contenders"]) == {"cohesion", "rig_friction_torque"}
    coh = next(c for c in r1["candidates"] if c["name"] == "cohesion")
    rig = next(c for c in r1["candidates"] if c["name"] == "rig_friction_torque")
    assert coh["shared"]["significant"] and rig["shared"]["significant"]
    assert coh["own_scatter"]["realisations"] == lp.n_replicates + 1
    # replicates of the cohesion's points were run at bed seeds + 1 .. + N, under its name
    reps = [r for r in lp.runs if r.role.endswith(":cohesion") and is_replicate(r.role)]
    assert reps and {replicate_index(r.role) for r in reps} == set(range(1, lp.n_replicates + 1))
    assert any(r.role == "refine:cohesion" for r in lp.runs)
    # under the plain bed's scatter the rig wins; under their own the cohesion does
    assert rig["shared"]["score"] < coh["shared"]["score"]
    assert r1["added"] == "cohesion"
    assert lp.result["final"].effects == ("cohesion",)  # type: ignore[attr-defined]


def _dense(comp: Any) -> np.ndarray:
    c = np.diag(comp.variance())
    for a, b, var in comp.levels:
        c[a:b, a:b] += var
    return c


def test_an_own_score_is_the_dense_gaussian_deviance(contended: LoopRun) -> None:
    """The cohesion's median realisation: its delta BIC recomputed from a dense covariance (its
    point's realisations, as set_model_noise splits them) and slogdet, against the current model's
    chi2 and ln det under the plain bed's scatter."""
    lp = contended
    rec = lp.result["rounds"][0]["contention"]  # type: ignore[attr-defined]
    cand = rec["candidates"]["cohesion"]
    point = next(p for p in cand["points"] if p["case_id"] == cand["chosen"])
    by_seed: dict[int, RunOutput] = {}
    for r in lp.runs:
        if r.ok and r.params == point["params"] and r.case_id in lp.vectors:
            by_seed.setdefault(replicate_index(r.role), r)
    own = copy.deepcopy(lp.comp)
    own.set_model_noise(*[lp.vectors[by_seed[k].case_id] for k in sorted(by_seed)])
    dense = _dense(own)
    assert own.log_det() == pytest.approx(np.linalg.slogdet(dense)[1])
    assert point["log_det"] == pytest.approx(np.linalg.slogdet(dense)[1])
    # the current model's ln det: the plain bed's scatter, the reference and its replicates
    c0 = copy.deepcopy(lp.comp)
    plain = [next(r for r in lp.runs if r.role == role) for role in ("reference", "replicate", "replicate-2", "replicate-3")]
    c0.set_model_noise(*[lp.vectors[r.case_id] for r in plain])
    assert rec["current"]["log_det"] == pytest.approx(np.linalg.slogdet(_dense(c0))[1])
    n = own.size
    res = lp.vectors[point["median_realisation"]] - own.meas
    k = rec["current"]["k"] + 1
    d_bic = (float(res @ np.linalg.solve(dense, res)) + np.linalg.slogdet(dense)[1] + k * math.log(n)
             - (rec["current"]["chi2"] + rec["current"]["log_det"] + rec["current"]["k"] * math.log(n)))
    assert point["delta_bic_median"] == pytest.approx(d_bic, rel=1e-9, abs=1e-9)
    # the median: as many realisations score below it as above (the lower median of an even count)
    scores = sorted(x["score"] for x in point["rows"])
    assert point["score"] == scores[(len(scores) - 1) // 2]


def test_the_report_shows_both_scores(contended: LoopRun) -> None:
    from regomech.calibration.contention import contention_markdown

    rounds = contended.result["rounds"]  # type: ignore[attr-defined]
    text = "\n".join(contention_markdown(rounds))
    assert "## Contention" in text
    rows = [line for line in text.splitlines() if line.startswith("| 1 |")]
    assert {line.split(" | ")[1] for line in rows} == {"cohesion", "rig_friction_torque"}
    coh = next(c for c in rounds[0]["candidates"] if c["name"] == "cohesion")
    assert f"{coh['shared']['score']:+.1f}" in text and f"{coh['own_scatter']['score']:+.1f}" in text
