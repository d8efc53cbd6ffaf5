"""The loop consumes a sidecar's [priors] and [ties] (issue 15 item 3), and a crust's joint design, no engine.

The measurement and the stand-in model are tests/test_loop_slip.py's: the reference slip curve,
made at contact friction TRUE_FRICTION, served by RecordedEvaluator (drawbar pull linear in friction).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import cast

import pandas as pd
import pytest

from regomech.calibration.criteria import MAX_ROUNDS
from regomech.calibration.evaluator import Evaluator
from regomech.calibration.loop import LoopRun, run_loop
from regomech.calibration.measured import Measured, load_measured
from regomech.errors import ConfigError
from regomech.study.load import read_study_dict
from regomech.util import get_dotted

from test_loop_slip import CURVE, DP_PER_FRICTION, STUDY, TRUE_FRICTION, RecordedEvaluator

ROLL = "rolling_resistance:rolling_friction"


def _measurement(tmp: Path, extra: str = "", noise: float = 0.3) -> Measured:
    ref = pd.read_csv(CURVE)
    data = ref[["slip", "slip_angle_deg", "drawbar_pull_N", "drawbar_pull_N_se", "sinkage_m", "sinkage_m_se"]].copy()
    data["drawbar_pull_N"] += DP_PER_FRICTION * (TRUE_FRICTION - 0.5)
    data.to_csv(tmp / "curve.csv", index=False)
    (tmp / "curve.toml").write_text('kind = "slip_curve"\ndata = "curve.csv"\n[free]\n"contact.friction" = [0.3, 0.8]\n'
                                    f"[noise]\ndrawbar_pull_N = {noise}\n{extra}")
    return load_measured(tmp / "curve.toml")


def _loop(m: Measured, candidates: list[str]) -> LoopRun:
    return LoopRun([m], [read_study_dict(STUDY)], cast(Evaluator, None), candidates, lambda msg: None, MAX_ROUNDS, False)


@pytest.mark.parametrize("value, designs", [(0.1, [0.18, 0.3]), (0.2, [0.28, 0.4])])
def test_a_prior_keeps_the_candidate_and_its_designs_start_from_the_prior(tmp_path: Path, value: float,
                                                                          designs: list[float]) -> None:
    """rolling friction 0.1 +- 0.05: still a candidate; the model holds 0.1, the design runs head from
    0.1 toward the far end of the prior's bounds [0, 0.3] (without the prior: [0.26, 0.5])."""
    m = _measurement(tmp_path, f'[priors]\n"contact.rolling_friction" = {{ value = {value}, sd = 0.05 }}\n')
    lp = _loop(m, ["rolling_resistance"])
    assert [e.name for e in lp.cands] == ["rolling_resistance"] and lp.not_applicable == []
    ref = lp.reference_params()
    assert get_dotted(lp.study_for(ref), "contact.rolling_friction") == value
    reqs, des = lp.batch1_requests(ref)
    assert [d[ROLL] for d in des["rolling_resistance"]] == pytest.approx(designs)
    spec = lp.effect_specs(lp.cands[0], lp.study_for(ref))[0]
    assert (spec.lo, spec.hi) == pytest.approx((max(0.0, value - 0.2), value + 0.2))
    # no prior: the same candidate's designs as the loop always made them
    _, plain = _loop(_measurement(tmp_path), ["rolling_resistance"]).batch1_requests(ref)
    assert [d[ROLL] for d in plain["rolling_resistance"]] == pytest.approx([0.26, 0.5])


def test_a_fixed_prior_or_a_tie_removes_the_candidate_with_its_reason(tmp_path: Path) -> None:
    m = _measurement(tmp_path, '[priors]\n"contact.rolling_friction" = { value = 0.1, fixed = true }\n'
                               '"sinkage_offset:offset_m" = { value = 0.0, sd = 0.0 }\n'
                               '[ties]\n"walls.friction" = "contact.friction"\n')
    lp = _loop(m, ["rolling_resistance", "wall_friction", "sinkage_offset", "cohesion"])
    assert [e.name for e in lp.cands] == ["cohesion"]
    why = {n["name"]: n["reason"] for n in lp.not_applicable}
    assert "contact.rolling_friction is fixed by its prior (sd = 0)" in why["rolling_resistance"]
    assert "contact.wall_friction is tied to contact.friction" in why["wall_friction"]
    assert "sinkage_offset:offset_m is fixed by its prior" in why["sinkage_offset"]
    assert get_dotted(lp.study_for(lp.reference_params()), "contact.rolling_friction") == 0.1


def test_sidecar_priors_are_checked_against_free(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="free.contact.friction is fixed by its prior"):
        _measurement(tmp_path, '[priors]\n"contact.friction" = { value = 0.5, sd = 0.0 }\n')
    with pytest.raises(ConfigError, match=r"\[priors\] \"contact.bogus\""):
        _measurement(tmp_path, '[priors]\n"contact.bogus" = { value = 0.5, sd = 0.1 }\n')


def test_a_tie_holds_in_every_study_the_loop_runs(tmp_path: Path) -> None:
    """wall friction = 0.8 x grain friction, grain friction free: every study of every batch (reference,
    star design, replicate, candidate designs, confirmations) has the tie; the report lists it."""
    m = _measurement(tmp_path, '[ties]\n"contact.wall_friction" = { to = "contact.friction", factor = 0.8 }\n')
    ev = RecordedEvaluator(tmp_path / "cache")
    s = run_loop(m, read_study_dict(STUDY), tmp_path / "out", evaluator=ev, predict=False,  # type: ignore[arg-type]
                 candidates=["rolling_resistance", "wall_friction"], max_rounds=1)
    studies = [sd for batch in ev.batches for sd in batch]
    frictions = {sd["contact"]["friction"] for sd in studies}
    assert len(frictions) >= 4  # the target is varied ...
    assert all(sd["contact"]["wall_friction"] == pytest.approx(0.8 * sd["contact"]["friction"]) for sd in studies)  # ... and followed
    assert any(ROLL in r["params"] for r in s["runs"])  # candidate design runs are among them
    assert s["priors"] == [{"measurement": m.name, "priors": [], "ties": ["contact.wall_friction = 0.8 x contact.friction"]}]
    assert [n["name"] for n in s["not_applicable"]] == ["wall_friction"]
    report = (tmp_path / "out" / "loop" / "report.md").read_text()
    assert "## Priors and ties" in report and "contact.wall_friction = 0.8 x contact.friction" in report


def test_a_tight_prior_pulls_a_weakly_measured_fit_to_it(tmp_path: Path) -> None:
    """Noise of 30 N on drawbar pull (the stand-in moves it 20 N per unit friction): without a prior the
    fit still finds the data's optimum (TRUE_FRICTION); with friction 0.35 +- 0.02 it lands near 0.35,
    not at the narrowed bound 0.43 (what bounds alone would give), and its chi2 holds the prior's term."""
    base = read_study_dict(STUDY)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    plain = run_loop(_measurement(tmp_path / "a", noise=30.0), base, tmp_path / "a" / "out", candidates=[],
                     evaluator=RecordedEvaluator(tmp_path / "a" / "c"), predict=False)  # type: ignore[arg-type]
    prior = run_loop(_measurement(tmp_path / "b", '[priors]\n"contact.friction" = { value = 0.35, sd = 0.02 }\n', noise=30.0),
                     base, tmp_path / "b" / "out", candidates=[], evaluator=RecordedEvaluator(tmp_path / "b" / "c"),  # type: ignore[arg-type]
                     predict=False)
    assert plain["free_parameters"]["contact.friction"]["value"] == pytest.approx(TRUE_FRICTION, abs=0.03)
    fr = prior["free_parameters"]["contact.friction"]
    assert fr["bounds"] == pytest.approx([0.3, 0.43])
    assert fr["value"] == pytest.approx(0.35, abs=0.02)
    assert prior["final"]["chi2"] >= ((fr["value"] - 0.35) / 0.02) ** 2
    assert prior["priors"][0]["priors"] == ["contact.friction = 0.35 +- 0.02"]


def test_crust_design_runs_are_joint(tmp_path: Path) -> None:
    """A crust acts only with a thickness and a cohesion: each design run sets both, non-zero, on a
    2 x 2 factorial; its studies hold a cohesive crust layer; the loop fits and confirms it."""
    lp = _loop(_measurement(tmp_path), ["crust"])
    ref = lp.reference_params()
    _, des = lp.batch1_requests(ref)
    pts = [(d["crust:thickness_m"], d["crust:cohesion_energy_density_Jm3"]) for d in des["crust"]]
    assert len(pts) == 4 and all(t > 0 and k > 0 for t, k in pts)
    assert len({t for t, _ in pts}) == 2 and len({k for _, k in pts}) == 2 and len(set(pts)) == 4
    for d in des["crust"]:
        layers = get_dotted(lp.study_for(d), "bed.layers")
        crust = next(ly for ly in layers if ly["name"] == "crust")
        assert crust["contact"]["cohesion_energy_density_Jm3"] == d["crust:cohesion_energy_density_Jm3"]
    s = run_loop(_measurement(tmp_path), read_study_dict(STUDY), tmp_path / "out", candidates=["crust"],
                 evaluator=RecordedEvaluator(tmp_path / "c"), predict=False, model_noise=False)  # type: ignore[arg-type]
    (c,) = s["rounds"][0]["candidates"]
    assert c["name"] == "crust" and c["dem_runs"] == 5  # 4 design runs and one confirmation
    confirm = next(r for r in s["runs"] if r["role"] == "confirm:crust")
    assert all(not math.isnan(confirm["params"][k]) and confirm["params"][k] > 0
               for k in ("crust:thickness_m", "crust:cohesion_energy_density_Jm3"))



def test_joint_loop_priors_are_shared_or_per_measurement(tmp_path: Path) -> None:
    """A shared soil field has one prior (two different ones are refused); an apparatus effect's own
    prior is its measurement's only; each leg's studies carry its own ties."""
    from regomech.calibration.joint import key_prior
    from test_loop_joint import _curve

    a, b = _curve(tmp_path, "straight", 0.0, "[0.3, 0.8]", None), _curve(tmp_path, "yawed", 30.0, "[0.4, 0.9]", None, 0.2)
    a.write_text(a.read_text() + '[priors]\n"contact.friction" = { value = 0.5, sd = 0.1 }\n'
                                 '"sinkage_offset:offset_m" = { value = 0.001, sd = 0.002 }\n')
    b.write_text(b.read_text() + '[priors]\n"contact.friction" = { value = 0.6, sd = 0.1 }\n'
                                 '[ties]\n"walls.friction" = "contact.friction"\n')
    base = read_study_dict(STUDY)
    ma, mb = load_measured(a), load_measured(b)
    with pytest.raises(ConfigError, match="a shared parameter has one prior"):
        LoopRun([ma, mb], [base, base], cast(Evaluator, None), [], lambda msg: None, MAX_ROUNDS, False)
    b.write_text(b.read_text().replace("value = 0.6", "value = 0.5"))
    lp = LoopRun([ma, load_measured(b)], [base, base], cast(Evaluator, None), ["sinkage_offset"], lambda msg: None,
                 MAX_ROUNDS, False)
    assert lp.priors.prior("contact.friction") is not None and lp.priors.prior("sinkage_offset:offset_m") is None
    assert key_prior("sinkage_offset@straight:offset_m", lp.legs, lp.priors) is not None
    assert key_prior("sinkage_offset@yawed:offset_m", lp.legs, lp.priors) is None
    ref = lp.reference_params()
    sa, sb = lp.study_for({**ref, "contact.friction": 0.7}, leg=0), lp.study_for({**ref, "contact.friction": 0.7}, leg=1)
    assert sb["contact"]["wall_friction"] == 0.7 and sa["contact"].get("wall_friction") != 0.7
    assert lp.penalty({"contact.friction": 0.7, "sinkage_offset@straight:offset_m": 0.003}) == pytest.approx(4.0 + 1.0)


def test_a_joint_effect_is_fitted_around_a_run_that_has_it(tmp_path: Path) -> None:
    """The surrogate of a crust fit is anchored on a run with the crust: the anchor plus the crust where
    one exists, else the crust's first design run; never on a run without it (other effects: unchanged)."""
    import numpy as np

    from regomech.calibration.evaluator import RunOutput
    from regomech.calibration.loop_priors import joint_anchor

    lp = _loop(_measurement(tmp_path), ["crust", "bed_compaction"])
    crust = {"crust:thickness_m": 0.02, "crust:cohesion_energy_density_Jm3": 1e5}

    def add(cid: str, params: dict[str, float], role: str) -> RunOutput:
        r = RunOutput(cid, {"contact.friction": 0.55, **params}, lp.legs[0].model, role, True)
        lp.runs.append(r)
        lp.vectors[cid] = np.zeros(lp.comp.size)
        return r

    ref = add("ref", {}, "reference")
    design = add("d1", crust, "design:crust")
    comp = add("c1", {"bed_compaction:pour_friction": 0.2}, "confirm:bed_compaction")
    assert joint_anchor(lp, ref, ["crust"]) is design
    assert joint_anchor(lp, comp, ["bed_compaction"]) is comp
    assert joint_anchor(lp, comp, ["bed_compaction", "crust"]) is design  # no run with both: the crust's own
    both = add("s1", {"bed_compaction:pour_friction": 0.2, **crust}, "screen:crust")
    assert joint_anchor(lp, comp, ["bed_compaction", "crust"]) is both
    assert joint_anchor(lp, design, ["crust"]) is design


def test_the_dry_run_plan_lists_priors_and_ties(tmp_path: Path) -> None:
    """``regomech loop --dry-run`` shows what the loop will believe before any run: each prior and tie."""
    from regomech.calibration.plan import plan_loop

    m = _measurement(tmp_path, '[priors]\n"contact.rolling_friction" = { value = 0.1, sd = 0.05 }\n'
                               '[ties]\n"walls.friction" = "contact.friction"\n')
    plan = plan_loop(m, read_study_dict(STUDY), candidates=["rolling_resistance"], model_noise=False)
    (name,) = plan["measurements"]
    assert any(p.startswith("contact.rolling_friction = 0.1 +- 0.05") for p in plan["priors"][name])
    assert plan["ties"][name] == ["contact.wall_friction = contact.friction"]  # the alias, resolved


def test_an_effect_parameter_prior_is_charged_while_the_effect_is_off(tmp_path: Path) -> None:
    """A drawbar-pull offset believed 0.5 +- 0.25 N: the baseline (no offset, so 0 N) pays
    ((0 - 0.5) / 0.25)^2 = 4; the effect at its prior's value pays nothing. Leaving a believed
    apparatus effect out is not free."""
    m = _measurement(tmp_path, '[priors]\n"drawbar_pull_offset:offset_N" = { value = 0.5, sd = 0.25 }\n')
    lp = _loop(m, ["drawbar_pull_offset"])
    (e,) = lp.cands
    ref = lp.reference_params()
    assert e.key("offset_N") not in ref
    assert lp.penalty(ref) == pytest.approx(4.0)
    assert lp.penalty({**ref, e.key("offset_N"): 0.5}) == pytest.approx(0.0)
    assert lp.penalty({**ref, e.key("offset_N"): 1.0}) == pytest.approx(4.0)
    assert _loop(_measurement(tmp_path), ["drawbar_pull_offset"]).penalty(ref) == 0.0  # no prior: as before


def test_fixing_an_effect_parameter_away_from_its_off_value_is_refused(tmp_path: Path) -> None:
    """A fixed effect parameter drops the effect, so a fixed rig offset of 0.3 N would be ignored
    without a word: refused, naming the key, the off value and the way out."""
    with pytest.raises(ConfigError, match=r"drawbar_pull_offset:offset_N.*fixing .* at 0.3 is not supported.*off value 0"):
        _measurement(tmp_path, '[priors]\n"drawbar_pull_offset:offset_N" = { value = 0.3, fixed = true }\n')
    _measurement(tmp_path, '[priors]\n"drawbar_pull_offset:offset_N" = { value = 0.0, fixed = true }\n')  # at off: fine
