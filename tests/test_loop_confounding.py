"""Confounding said out loud (regomech.calibration.attribution.decide), no engine.

Round results are built by hand (what evaluate_candidate returns); the effects are the catalogue's.
"""
from __future__ import annotations

from typing import Any

from pathlib import Path

import numpy as np
import pytest

from regomech.calibration.attribution import decide
from regomech.calibration.criteria import CONFOUND_MARGIN_BIC, DELTA_BIC_MAX, Score
from regomech.calibration.effects import get_effect
from regomech.calibration.evaluator import RunOutput
from regomech.calibration.measured import load_measured


def _result(name: str, delta_bic: float, significant: bool = True, y: np.ndarray | None = None) -> dict[str, Any]:
    r: dict[str, Any] = {"name": name, "significant": significant, "bic": 100.0 + delta_bic, "delta_bic": delta_bic,
                         "status": "significant" if significant else "not significant"}
    if y is not None:
        run = RunOutput(name, {}, {}, "", True)
        r["_score"] = Score(run, 0.0, 1, len(y), {"total": 0.0, "channels": {}, "series": [], "ss": 0.0}, {}, y)
    return r


def test_two_passing_candidates_within_the_margin_are_confounded_and_neither_is_added() -> None:
    results = [_result("cohesion", -104.0), _result("rig_friction_torque", -104.0 + 0.5 * CONFOUND_MARGIN_BIC),
               _result("rolling_resistance", -3.0, significant=False)]
    chosen, info = decide(results, get_effect, None, ["wheel"])
    assert chosen is None and info is not None
    assert info["effects"] == ["cohesion", "rig_friction_torque"] and info["margin"] == CONFOUND_MARGIN_BIC
    assert "confounded" in info["message"] and "neither is added" in info["message"]
    # the kind that separates them, from what each effect acts on: a triaxial cell has no drive torque
    assert "a triaxial measurement would separate them (cohesion acts on it, rig_friction_torque does not)" in info["message"]
    assert all(r.get("confounded") for r in results[:2]) and not results[2].get("confounded")
    assert results[0]["status"].startswith("confounded with rig_friction_torque")


def test_a_clear_winner_is_added() -> None:
    results = [_result("cohesion", -104.0), _result("rig_friction_torque", -104.0 + 2 * CONFOUND_MARGIN_BIC)]
    chosen, info = decide(results, get_effect, None, ["wheel"])
    assert info is None and chosen is not None and chosen["name"] == "cohesion"
    assert decide([_result("cohesion", DELTA_BIC_MAX + 1, significant=False)], get_effect, None, ["wheel"]) == (None, None)


def test_same_kinds_are_separated_by_where_their_fits_differ() -> None:
    """Compaction and rolling resistance act on the same kinds: the loop names the series where their
    fitted predictions differ most (here the second half of the bins)."""
    from regomech.calibration.compare import Comparison

    m = load_measured(Path(__file__).resolve().parent.parent / "studies" / "measured" / "wheel_compaction.toml")
    comp = Comparison(m)
    ya = comp.meas.copy()
    yb = comp.meas.copy()
    sink = next(s for s in comp.series if s.channel == "sinkage_m")
    yb[sink.offset:sink.offset + len(sink.meas)] += 5 * np.sqrt(sink.sigma**2).max()
    results = [_result("bed_compaction", -40.0, y=ya), _result("rolling_resistance", -38.0, y=yb)]
    chosen, info = decide(results, get_effect, comp, ["wheel"])
    assert chosen is None and info is not None
    sep = info["separated_by"]["rolling_resistance"]
    assert sep["series"][0]["channel"] == "sinkage_m" and sep["series"][0]["delta_chi2"] > 0
    assert "their fits differ most in sinkage_m" in info["message"]
    assert not [k for k in sep["kinds"] if k["kind"] in ("wheel", "triaxial")]


def test_loop_reports_confounded_candidates(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Through the loop: a round whose two best candidates are within the margin adds neither, and
    summary.json and report.md say so (candidate scores stubbed; model outputs recorded)."""
    from regomech.calibration import loop as loop_mod
    from regomech.study.load import read_study_dict
    from test_loop_slip import STUDY, RecordedEvaluator, slip_measurement

    pair = [get_effect("cohesion"), get_effect("rolling_resistance")]
    monkeypatch.setattr(loop_mod, "select_candidates", lambda legs, pool: (pair, []))

    def fake(lp: Any, state: Any, e: Any, fit: Any) -> dict[str, Any]:
        return {**_result(e.name, -60.0 if e.name == "cohesion" else -57.0), "error": 0.01, "error_drop": 0.5,
                "explained_fraction": 0.5, "dem_runs": 0, "_score": state.score}

    monkeypatch.setattr(loop_mod, "evaluate_candidate", fake)
    m = load_measured(slip_measurement.__wrapped__(tmp_path))  # type: ignore[attr-defined]
    s = loop_mod.run_loop(m, read_study_dict(STUDY), tmp_path / "out", evaluator=RecordedEvaluator(tmp_path / "c"),  # type: ignore[arg-type]
                          predict=False)
    assert s["effects_added"] == [] and len(s["rounds"]) == 1 and s["rounds"][0]["added"] is None
    (c,) = s["confounded"]
    assert c["effects"] == ["cohesion", "rolling_resistance"] and c["round"] == 1
    report = (tmp_path / "out" / "loop" / "report.md").read_text()
    assert "Round 1, confounded: cohesion and rolling_resistance" in report
    assert "no measurement kind separates them by what they act on" in report


@pytest.mark.parametrize("gap", [0.0, CONFOUND_MARGIN_BIC - 1e-6])
def test_margin_is_strict(gap: float) -> None:
    chosen, info = decide([_result("cohesion", -50.0), _result("bed_compaction", -50.0 + gap)], get_effect, None, ["wheel"])
    assert chosen is None and info is not None


def _stand_in_loop(chi2: float, params: dict[str, float]) -> tuple[Any, Any]:
    from types import SimpleNamespace

    final = SimpleNamespace(score=SimpleNamespace(chi2=chi2), params=params)
    return SimpleNamespace(effect=get_effect, realisations=[]), final


def _last_round(cand_chi2: float, friction: float, significant: bool = False) -> list[dict[str, Any]]:
    c = {"name": "bed_compaction", "significant": significant, "chi2": cand_chi2, "delta_bic": cand_chi2 - 5.0 + 3.0,
         "values": {"pour_friction": 0.1}, "free": {"contact.friction": friction}}
    return [{"round": 1, "added": None, "candidates": [c]}]


def test_an_effect_the_free_parameter_trades_against_is_said_confounded_with_it() -> None:
    """A candidate as good as the current model within the margin (not better), whose fit moves a
    free parameter outside that parameter's interval: the pair is named, the span over both fits and
    what would separate them are given, and nothing else is claimed."""
    from regomech.calibration.attribution import confounded_with_free

    lp, final = _stand_in_loop(5.0, {"contact.friction": 0.66})
    unc = {"contact.friction": {"interval": [0.555, 0.7]}}
    (c,) = confounded_with_free(lp, final, _last_round(5.0 + 0.5 * CONFOUND_MARGIN_BIC, 0.45), unc)
    assert c["effect"] == "bed_compaction" and c["delta_chi2"] == pytest.approx(0.5 * CONFOUND_MARGIN_BIC)
    m = c["free"]["contact.friction"]
    assert m["with_effect"] == 0.45 and m["without"] == 0.66 and m["span"] == [0.45, 0.7]
    assert c["message"].startswith("confounded: bed_compaction and contact.friction")
    assert "bulk density" in c["message"] and "neither is decided" in c["message"]


@pytest.mark.parametrize("case", ["inside", "worse", "significant", "added"])
def test_no_confounding_is_claimed_where_the_data_decide(case: str) -> None:
    """Not claimed when the candidate's free parameter stays inside the interval, when its chi2 is
    worse by the margin or more (the data exclude it), when it is significant (then it is decided
    elsewhere), or in a round that added an effect."""
    from regomech.calibration.attribution import confounded_with_free

    lp, final = _stand_in_loop(5.0, {"contact.friction": 0.66})
    unc = {"contact.friction": {"interval": [0.555, 0.7]}}
    rounds = {"inside": _last_round(6.0, 0.6), "worse": _last_round(5.0 + CONFOUND_MARGIN_BIC, 0.45),
              "significant": _last_round(6.0, 0.45, significant=True), "added": _last_round(6.0, 0.45)}[case]
    if case == "added":
        rounds[-1]["added"] = "cohesion"
    assert confounded_with_free(lp, final, rounds, unc) == []
