"""Attribution by residual signature (regomech.calibration.signature), no engine.

Residuals and candidate changes are built by hand on the comparison bins of shipped measurements;
the decision is attribution.decide, and one candidate goes through attribution.evaluate_candidate
with a stub loop.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from regomech.calibration.attribution import decide, evaluate_candidate
from regomech.calibration.criteria import CONFOUND_MARGIN_BIC, Score
from regomech.calibration.effects import get_effect
from regomech.calibration.evaluator import RunOutput
from regomech.calibration.measured import load_measured
from regomech.calibration.points import comparison_for
from regomech.calibration.signature import ranking_score, signature, signature_markdown, signature_plots

MEASURED = Path(__file__).resolve().parent.parent / "studies" / "measured"


def _comp(name: str) -> Any:
    comp = comparison_for(load_measured(MEASURED / f"{name}.toml"))
    comp.model_var = 0.25 * comp.sigma2  # some model noise, as the replicates give
    return comp


def _ser(comp: Any, channel: str, group: float | None = None) -> list[Any]:
    return [s for s in comp.series if s.channel == channel and (group is None or s.group == group)]


def _sl(s: Any) -> slice:
    return slice(s.offset, s.offset + len(s.meas))


def _wheel_case() -> tuple[Any, np.ndarray, np.ndarray, np.ndarray]:
    """A crust-like residual: torque too low at the start (the crust's extra resistance, falling with
    depth) plus a constant part, and sinkage too deep later (the crust holds the wheel up). Returns the
    comparison, the current model and two candidate models: a constant torque offset, a structured change."""
    comp = _comp("wheel_crust")
    sig = np.sqrt(comp.sigma2 + comp.model_var)
    r = np.zeros(comp.size)
    (tq,), (sk,) = _ser(comp, "torque_Nm"), _ser(comp, "sinkage_m")
    u = np.linspace(0.0, 1.0, len(tq.meas))
    r[_sl(tq)] = sig[_sl(tq)] * (6.0 + 8.0 * (1.0 - u))  # level 6 sigma + a depth structure of up to 8 sigma
    r[_sl(sk)] = -sig[_sl(sk)] * 6.0 * u  # sinkage: grows along the dig
    y_cur = comp.meas - r
    level = np.zeros(comp.size)
    w = 1.0 / (comp.sigma2 + comp.model_var)
    level[_sl(tq)] = np.sum(w[_sl(tq)] * r[_sl(tq)]) / np.sum(w[_sl(tq)])
    y_offset = y_cur + level  # the rig torque: the torque's weighted mean residual, no shape
    y_struct = y_cur + 0.8 * (r - level)  # the crust: most of the structure, none of the level
    return comp, y_cur, y_offset, y_struct


def test_constant_offset_and_depth_structured_change_are_told_apart() -> None:
    comp, y_cur, y_off, y_str = _wheel_case()
    s_off, s_str = signature(comp, y_cur, y_off, 1), signature(comp, y_cur, y_str, 2)
    # the split is exact: the total chi2 gain is level + structure
    for s in (s_off, s_str):
        assert s["gain_total"] == pytest.approx(s["gain_level"] + s["gain_structured"], rel=1e-9, abs=1e-9)
    assert s_off["gain_structured"] == pytest.approx(0.0, abs=1e-9) and s_off["gain_level"] > 50
    assert s_off["verdict"] == "level" and not s_off["structured"]
    assert {x["channel"]: x["verdict"] for x in s_off["series"]} == {"torque_Nm": "level only", "sinkage_m": "level only"}
    assert s_str["structured"] and s_str["verdict"] == "structured"
    assert s_str["structured_explained"] == pytest.approx(1 - 0.2**2, rel=1e-6)
    per = {x["channel"]: x for x in s_str["series"]}
    assert per["torque_Nm"]["verdict"] == "shape" and per["torque_Nm"]["shape_correlation"] == pytest.approx(1.0)
    assert per["sinkage_m"]["verdict"] == "shape"
    # the offset explains more of the total chi2 here, so the total alone would name it
    assert s_off["gain_total"] > s_str["gain_total"]


def _result(name: str, delta_bic: float, sig: dict[str, Any] | None, drop: float = 0.35) -> dict[str, Any]:
    return {"name": name, "significant": True, "bic": 100.0 + delta_bic, "delta_bic": delta_bic, "error_drop": drop,
            "status": "significant", **({"signature": sig} if sig is not None else {})}


def _sig(gain_level: float, gain_structured: float) -> dict[str, Any]:
    return {"gain_level": gain_level, "gain_structured": gain_structured, "structured": gain_structured > 20}


def test_structure_beats_a_larger_total_made_of_level() -> None:
    """The wheel_crust situation: the offset ahead by 16 in BIC, all of it level; the crust's structure wins."""
    rig = _result("rig_friction_torque", -135.0, _sig(140.0, 2.0))
    crust = _result("crust", -119.0, _sig(60.0, 70.0))
    chosen, info = decide([rig, crust], get_effect, None, ["wheel"])
    assert info is None and chosen is not None and chosen["name"] == "crust"
    assert ranking_score(crust) == pytest.approx(-189.0) and ranking_score(rig) == pytest.approx(-137.0)


def test_close_scores_with_different_signatures_are_confounded() -> None:
    """A structural lead of 16 + a little (within the margin of the total gap): confounded, named, neither added."""
    rig = _result("rig_friction_torque", -135.0, _sig(137.0, 0.0))
    crust = _result("crust", -119.0, _sig(100.0, 16.0 + 0.5 * CONFOUND_MARGIN_BIC))
    chosen, info = decide([rig, crust], get_effect, None, ["wheel"])
    assert chosen is None and info is not None and set(info["effects"]) == {"crust", "rig_friction_torque"}
    assert "score delta BIC - structured gain" in info["message"] and "no measurement kind separates them" in info["message"]
    assert info["score"]["crust"] == pytest.approx(-138.0)


def test_a_large_total_lead_is_not_overturned_by_a_little_structure() -> None:
    """wheel_rig_torque-like: the offset far ahead in total; a soil effect with some structure does not take it."""
    rig = _result("rig_friction_torque", -454.0, _sig(460.0, 3.0))
    coh = _result("cohesion", -60.0, _sig(20.0, 45.0), drop=0.2)
    chosen, info = decide([rig, coh], get_effect, None, ["wheel"])
    assert info is None and chosen is not None and chosen["name"] == "rig_friction_torque"


def test_without_signatures_the_ranking_is_the_bic() -> None:
    a, b = _result("cohesion", -50.0, None), _result("bed_compaction", -50.0 + 2 * CONFOUND_MARGIN_BIC, None)
    chosen, info = decide([b, a], get_effect, None, ["wheel"])
    assert info is None and chosen is not None and chosen["name"] == "cohesion"


def test_structure_across_confining_pressures_is_structure() -> None:
    """Triaxial: the level is one constant per channel over all sigma3, so a strength gain that falls with
    sigma3 (friction absorbed the mean: residual + at low sigma3, - at high) is structure, and a
    constant deviator offset is level."""
    comp = _comp("triax_cohesion")
    groups = sorted({s.group for s in comp.series})
    assert len(groups) >= 2
    r = np.zeros(comp.size)
    sig = np.sqrt(comp.sigma2 + comp.model_var)
    for i, g in enumerate(groups):
        for s in _ser(comp, "deviator_stress_Pa", g):
            r[_sl(s)] = sig[_sl(s)] * 8.0 * (1.0 if i == 0 else -1.0)
    y_cur = comp.meas - r
    s_c = signature(comp, y_cur, y_cur + 0.9 * r, 1)
    assert s_c["structured"] and s_c["structured_explained"] > 0.9
    assert all(x["verdict"] == "shape" for x in s_c["series"] if x["channel"] == "deviator_stress_Pa")
    over, wrong = signature(comp, y_cur, y_cur + 2.5 * r, 1), signature(comp, y_cur, y_cur - 0.5 * r, 1)
    assert {x["verdict"] for x in over["series"] if x["channel"] == "deviator_stress_Pa"} == {"overshoots"}
    assert {x["verdict"] for x in wrong["series"] if x["channel"] == "deviator_stress_Pa"} == {"against"}
    off = np.zeros(comp.size)
    for s in _ser(comp, "deviator_stress_Pa"):
        off[_sl(s)] = 5.0 * sig[_sl(s)].mean()
    s_o = signature(comp, y_cur, y_cur + off, 1)
    assert not s_o["structured"] and all(x["verdict"] == "level only" for x in s_o["series"])


class _StubLoop:
    """What evaluate_candidate reads of a LoopRun: the comparison, one family run per candidate, scores."""

    def __init__(self, comp: Any, y_cand: np.ndarray) -> None:
        self.comp, self.y_cand, self.runs, self.free = comp, y_cand, [], []

    def score_of(self, name: str, y: np.ndarray, k: int) -> Score:
        run = RunOutput(name, {}, {}, "", True)
        return Score(run, self.comp.chi2(y), k, self.comp.size, self.comp.errors(y), {}, y)

    def family(self, effects: set[str]) -> list[str]:
        return ["candidate"]

    def _dem_effects(self, effects: Any) -> set[str]:
        return set(effects)

    def _output_effects(self, effects: Any) -> list[str]:
        return []

    def _k(self, effects: Any) -> int:
        return 1 + len(effects)

    def best(self, fam: Any, outs: Any, k: int) -> Score:
        return self.score_of("candidate", self.y_cand, k)


def test_a_small_total_drop_does_not_hide_a_clear_signature() -> None:
    """The level dominates the error (a realisation shift no effect fixes); the candidate explains the
    structure only: its total error drops by less than 30 %, yet it is significant by its signature."""
    comp = _comp("wheel_crust")
    sig = np.sqrt(comp.sigma2 + comp.model_var)
    (tq,), (sk,) = _ser(comp, "torque_Nm"), _ser(comp, "sinkage_m")
    u = np.linspace(-1.0, 1.0, len(tq.meas))
    r = np.zeros(comp.size)
    r[_sl(tq)] = sig[_sl(tq)] * (40.0 + 6.0 * u)
    r[_sl(sk)] = sig[_sl(sk)] * (40.0 - 6.0 * u)
    y_cur = comp.meas - r
    structure = np.zeros(comp.size)
    structure[_sl(tq)] = sig[_sl(tq)] * 6.0 * u
    structure[_sl(sk)] = -sig[_sl(sk)] * 6.0 * u
    lp = _StubLoop(comp, y_cur + structure)
    state = SimpleNamespace(effects=(), score=lp.score_of("current", y_cur, 1))
    out = evaluate_candidate(lp, state, get_effect("cohesion"), {})  # type: ignore[arg-type]
    assert out["error_drop"] < 0.30 and out["delta_bic"] < -10
    assert out["signature"]["structured"] and out["significant"]
    assert out["status"].startswith("significant by its signature")
    chosen, _ = decide([out], get_effect, comp, ["wheel"])
    assert chosen is out
    # the same change without its shape (a constant of the same size) is not significant
    flat = np.zeros(comp.size)
    for s in (tq, sk):
        flat[_sl(s)] = np.sqrt(np.mean(structure[_sl(s)] ** 2))
    out2 = evaluate_candidate(_StubLoop(comp, y_cur + flat), state, get_effect("cohesion"), {})  # type: ignore[arg-type]
    assert not out2["significant"] and not out2["signature"]["structured"]


def test_null_change_adds_nothing() -> None:
    """Noise only: a candidate whose change is within the noise is neither significant nor structured."""
    comp = _comp("wheel_plain")
    rng = np.random.default_rng(3)
    sig = np.sqrt(comp.sigma2 + comp.model_var)
    y_cur = comp.meas - rng.normal(0.0, 1.0, comp.size) * sig
    lp = _StubLoop(comp, y_cur + 0.3 * rng.normal(0.0, 1.0, comp.size) * sig)
    state = SimpleNamespace(effects=(), score=lp.score_of("current", y_cur, 1))
    out = evaluate_candidate(lp, state, get_effect("crust"), {})  # type: ignore[arg-type]
    assert not out["significant"] and not out["signature"]["structured"]
    assert decide([out], get_effect, comp, ["wheel"]) == (None, None)


def test_signature_record_plot_and_report(tmp_path: Path) -> None:
    comp, y_cur, y_off, y_str = _wheel_case()
    rounds = [{"round": 1, "candidates": [
        {**_result("rig_friction_torque", -20.0, signature(comp, y_cur, y_off, 1))},
        {**_result("crust", -15.0, signature(comp, y_cur, y_str, 2))},
        {"name": "cohesion", "status": "failed", "significant": False}]}]
    json.dumps(rounds)  # the record is plain JSON
    plots = signature_plots(rounds, tmp_path, "time (s)")
    assert sorted(plots) == ["signature_r1_crust", "signature_r1_rig_friction_torque"]
    assert all((tmp_path / f).stat().st_size > 1000 for f in plots.values())
    md = "\n".join(signature_markdown({"rounds": rounds}, plots))
    assert "## Residual signatures" in md and "![signature crust](signature_r1_crust.png)" in md
    assert "level only" in md and "structured" in md
    rec = rounds[0]["candidates"][1]["signature"]["series"][0]
    assert {"explained_fraction", "structured_explained", "shape_correlation", "verdict"} <= set(rec)
    assert not math.isnan(rec["explained_fraction"])


def test_split_stays_exact_with_each_series_level_in_the_covariance() -> None:
    """With the model noise's common level per series, the level gain of a constant offset is one
    error's worth (L^2 / (s_L^2 + v / n)), not n bins' worth, and the split is still exact."""
    comp, y_cur, y_off, y_str = _wheel_case()
    flat = signature(comp, y_cur, y_off, 1)
    (tq,) = _ser(comp, "torque_Nm")
    v = comp.sigma2 + comp.model_var
    comp.levels = [(s.offset, s.offset + len(s.meas), float(np.mean(v[_sl(s)]))) for s in comp.series]
    for y, dk in ((y_off, 1), (y_str, 2)):
        s = signature(comp, y_cur, y, dk)
        assert s["gain_total"] == pytest.approx(s["gain_level"] + s["gain_structured"], rel=1e-9, abs=1e-9)
        assert s["chi2_residual"] == pytest.approx(comp.quad(comp.meas - y_cur), rel=1e-12)
    s_off = signature(comp, y_cur, y_off, 1)
    assert s_off["gain_structured"] == pytest.approx(0.0, abs=1e-9)
    lev = s_off["levels"]["torque_Nm"]["residual"]
    w = 1.0 / v[_sl(tq)]
    s_l = comp.levels[[a for a, _, _ in comp.levels].index(tq.offset)][2]
    assert s_off["gain_level"] == pytest.approx(lev**2 * np.sum(w) / (1.0 + s_l * np.sum(w)), rel=1e-9)
    assert s_off["gain_level"] < flat["gain_level"] / 3  # 5 bins of level: about 1 + n s_L / v times less
    # the structured part does not see the level's variance
    assert signature(comp, y_cur, y_str, 2)["gain_structured"] == pytest.approx(
        signature(SimpleNamespace(**{**vars(comp), "levels": []}, solve=lambda x: x / v, marginal_sd=lambda: np.sqrt(v)),
                  y_cur, y_str, 2)["gain_structured"], rel=1e-9)


def test_round_two_screen_admits_a_structured_signature() -> None:
    """Round >= 2 confirms a candidate whose predicted structured part passes half the thresholds even
    when its predicted total drop does not (the rule admits such a signature)."""
    from regomech.calibration.fidelity import passes_half_rule, passes_half_structured

    comp, y_cur, _, y_str = _wheel_case()
    y = y_cur + 0.6 * (y_str - y_cur)  # half the structure (0.48 of it), none of the level
    sig = signature(comp, y_cur, y, 2)
    drop = 1.0 - comp.errors(y)["total"] / comp.errors(y_cur)["total"]
    assert drop < 0.15  # most of the residual is the level the candidate does not touch
    assert not passes_half_rule(-sig["gain_total"] + 2 * math.log(comp.size), drop)
    dbic = -sig["gain_total"] + 2 * math.log(comp.size)
    assert passes_half_structured(dbic, sig)
    assert not passes_half_structured(dbic, {**sig, "structured_explained": 0.1})
    assert not passes_half_structured(dbic, {**sig, "delta_bic_structured": -4.0})


def test_summary_keeps_a_signature_bins_once() -> None:
    """The flat candidate list of summary.json has the signature's numbers; its bins live under rounds."""
    from regomech.calibration.report import SIGNATURE_BIN_KEYS, _without_bins

    comp, y_cur, y_off, _ = _wheel_case()
    cand = {**_result("rig_friction_torque", -20.0, signature(comp, y_cur, y_off, 1))}
    flat = _without_bins(cand)
    assert flat["signature"]["gain_level"] == cand["signature"]["gain_level"]
    for full, slim in zip(cand["signature"]["series"], flat["signature"]["series"]):
        assert set(SIGNATURE_BIN_KEYS) <= set(full) and not set(SIGNATURE_BIN_KEYS) & set(slim)
        assert slim["verdict"] == full["verdict"]
    assert flat["signature"]["bins_in"] == "rounds[].candidates[].signature"
    assert _without_bins({"name": "x", "status": "failed"}) == {"name": "x", "status": "failed"}
