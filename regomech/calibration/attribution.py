"""Attribution: each candidate's evaluation, and the decision of a round, confounding said out loud.

Each candidate carries its **residual signature** (:mod:`regomech.calibration.signature`): its chi2
gain split into a channel's constant level and the residual's structure. A candidate is
significant when ``delta BIC <`` :data:`~regomech.calibration.criteria.DELTA_BIC_MAX` and either
its total error drops by :data:`~regomech.calibration.criteria.MIN_ERROR_DROP` or its signature is
structured (the structured part alone passes both thresholds): a small total drop does not hide a
clear signature. A round adds the significant candidate with the lowest score ``delta BIC -
structured gain`` (:func:`~regomech.calibration.signature.ranking_score`: a constant level, which
an offset, any mean shift and the bed's own realisation error all make, counts half as much as
structure) -- unless another significant candidate's score is within
:data:`~regomech.calibration.criteria.CONFOUND_MARGIN_BIC`
(6: "strong" evidence on Kass & Raftery's scale) of it. Then the data do not tell them apart:
the round names them, says "confounded", adds **neither**, and the loop stops. In a joint loop
the likelihood already holds every measurement, so "another measurement decides" is the same
rule: a pair that one measurement alone confounds is decided when the joint BIC gap reaches the
margin.

What would separate them (``separated_by``):

- the measurement kinds one effect acts on and the other does not (the effects' ``kinds``):
  "a triaxial measurement would separate them" -- flagged when the loop has no such measurement;
- where their fitted predictions differ most on the data at hand: the series (measurement,
  channel, group) with the largest (y_a - y_b)^T C^-1 (y_a - y_b) over its bins (C: noise + model
  noise, with the series' common level),
  i.e. the measurement and channel that a more precise or longer measurement would use.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from regomech.calibration.compare import Comparison
from regomech.calibration.criteria import CONFOUND_MARGIN_BIC, DELTA_BIC_MAX, MIN_ERROR_DROP, Score, fmt_value
from regomech.calibration.effects import Effect
from regomech.calibration.progress import EFFECT_ROLES
from regomech.calibration.signature import ranking_score, signature

if TYPE_CHECKING:  # the loop calls these; they only read its state
    from regomech.calibration.loop import LoopRun, LoopState

__all__ = ["evaluate_candidate", "fitted_values", "decide", "separation", "confounded_with_free"]


def evaluate_candidate(lp: LoopRun, state: LoopState, e: Effect, fit: Mapping[str, Any]) -> dict[str, Any]:
    """A candidate's best DEM-evaluated run against the current state: its scores and whether it is significant."""
    effects = (*state.effects, e.name)
    fam = lp.family(lp._dem_effects(effects))
    base = {"name": e.name, "kind": "apparatus" if not e.soil else "soil", "needs_dem": e.needs_dem,
            "description": e.description}
    roles = tuple(f"{head}:{e.name}" for head in EFFECT_ROLES)
    failed = [r for r in lp.runs if not r.ok and r.role in roles]
    if not fam:
        why = failed[0].reason.splitlines()[0] if failed else "no run"
        status = "failed" if failed else "screened out"
        out = {**base, "status": status, "significant": False, "reason": why if failed else fit.get("screen", ""),
               "dem_runs": len(failed)}
        if fit.get("predicted") is not None:
            out.update(fit["predicted"])
        return out
    sc = lp.best(fam, lp._output_effects(effects), lp._k(effects))
    assert sc is not None
    cur = state.score
    d_bic = sc.bic - cur.bic
    drop = 1.0 - sc.total / cur.total if cur.total > 0 else 0.0
    explained = 1.0 - sc.errors["ss"] / cur.errors["ss"] if cur.errors["ss"] > 0 else 0.0
    sig = signature(lp.comp, cur.y, sc.y, sc.k - cur.k)
    significant = d_bic < DELTA_BIC_MAX and (drop >= MIN_ERROR_DROP or sig["structured"])
    status = ("significant" if drop >= MIN_ERROR_DROP else
              f"significant by its signature (error drop below {MIN_ERROR_DROP:.0%}; structured part delta BIC "
              f"{sig['delta_bic_structured']:+.1f}, {sig['structured_explained']:.0%} of it explained)") if significant else (
        "not significant: " + ("error drop below {:.0%}".format(MIN_ERROR_DROP) if d_bic < DELTA_BIC_MAX else
                               f"delta BIC {d_bic:+.1f} not below {DELTA_BIC_MAX:g}"))
    runs_used = [r for r in lp.runs if r.role in roles]
    return {**base, "status": status, "significant": significant, **fitted_values(lp, e.name, sc),
            "error": sc.total, "channels": sc.errors["channels"], "chi2": sc.chi2, "bic": sc.bic, "aic": sc.aic,
            "delta_bic": d_bic, "error_drop": drop, "explained_fraction": explained, "signature": sig,
            "run": sc.run.case_id, "dem_runs": len({r.case_id for r in runs_used}),
            "bed": sc.run.bed, "_score": sc}


def fitted_values(lp: LoopRun, effect: str, sc: Score) -> dict[str, dict[str, Any]]:
    """A candidate's fitted values as its record keeps them: ``values``, the effect's parameters (its
    DEM keys and its fitted outputs), and ``free``, the free parameters at the same run."""
    values = {k.split(":", 1)[1]: v for k, v in sc.run.params.items() if k.startswith(effect + ":")}
    values.update(sc.outputs.get(effect, {}))
    return {"values": values, "free": {s.key: sc.run.params.get(s.key) for s in lp.free}}


def _kinds(e: Effect) -> set[str]:
    return set(e.kinds)


def separation(a: Mapping[str, Any], b: Mapping[str, Any], effect: Callable[[str], Effect], comp: Comparison | None,
               kinds_present: Sequence[str]) -> dict[str, Any]:
    """What would tell candidates ``a`` and ``b`` (round results) apart (see the module doc)."""
    ea, eb = effect(a["name"]), effect(b["name"])
    kinds = []
    for kind in sorted(_kinds(ea) ^ _kinds(eb)):
        acts, not_ = (ea.name, eb.name) if kind in ea.kinds else (eb.name, ea.name)
        kinds.append({"kind": kind, "acts": acts, "does_not": not_, "in_this_loop": kind in kinds_present})
    out: dict[str, Any] = {"kinds": kinds}
    ya, yb = a.get("_score"), b.get("_score")
    if comp is not None and ya is not None and yb is not None:
        diff = np.asarray(ya.y - yb.y, dtype=float)
        per = []
        for s in comp.series:
            only = np.zeros_like(diff)
            only[s.offset:s.offset + len(s.meas)] = diff[s.offset:s.offset + len(s.meas)]
            v = comp.quad(only)  # the series' bins alone, with its common level
            leg_at = getattr(comp, "leg_at", None)
            per.append({"channel": s.channel, "group": s.group, "delta_chi2": v,
                        **({"measurement": leg_at(s.offset)} if leg_at is not None else {})})
        out["series"] = sorted(per, key=lambda r: -r["delta_chi2"])[:3]
    return out


def _say(group: Sequence[Mapping[str, Any]], sep: Mapping[str, Any]) -> str:
    names = " and ".join(r["name"] for r in group)
    bics = ", ".join(f"{r['name']} {r['delta_bic']:+.1f}" for r in group)
    if any(r.get("signature") for r in group):
        bics += "; score delta BIC - structured gain " + ", ".join(f"{r['name']} {ranking_score(r):+.1f}" for r in group)
    msg = (f"confounded: {names} explain the data equally well (delta BIC {bics}, within {CONFOUND_MARGIN_BIC:g}); "
           "neither is added")
    missing = [k for k in sep["kinds"] if not k["in_this_loop"]]
    if missing:
        msg += "; " + "; ".join(f"a {k['kind']} measurement would separate them ({k['acts']} acts on it, "
                                f"{k['does_not']} does not)" for k in missing)
    elif not sep["kinds"]:
        msg += "; no measurement kind separates them by what they act on"
    if sep.get("series"):
        top = sep["series"][0]
        where = f"{top['measurement']}/" if top.get("measurement") else ""
        msg += (f"; their fits differ most in {where}{top['channel']} (group {top['group']:g}, delta chi2 "
                f"{top['delta_chi2']:.3g}): more precise or longer data there would tell")
    return msg


def decide(results: list[dict[str, Any]], effect: Callable[[str], Effect], comp: Comparison | None,
           kinds_present: Sequence[str]) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """The candidate a round adds (None: none) and, when the best are confounded, what the round
    says about them (``effects``, ``margin``, ``separated_by``, ``message``). Marks the confounded
    candidates' ``status``."""
    sig = sorted((r for r in results if r["significant"]), key=lambda r: (ranking_score(r), r["bic"]))
    if not sig:
        return None, None
    best = sig[0]
    close = [r for r in sig[1:] if ranking_score(r) - ranking_score(best) < CONFOUND_MARGIN_BIC]
    if not close:
        return best, None
    group = [best, *close]
    seps = {r["name"]: separation(best, r, effect, comp, kinds_present) for r in close}
    sep = seps[close[0]["name"]]
    for r in group:
        others = [x["name"] for x in group if x is not r]
        r["status"] = f"confounded with {', '.join(others)} (score within {CONFOUND_MARGIN_BIC:g}): not added"
        r["confounded"] = True
    info = {"effects": [r["name"] for r in group], "margin": CONFOUND_MARGIN_BIC,
            "bic": {r["name"]: r["bic"] for r in group}, "score": {r["name"]: ranking_score(r) for r in group},
            "separated_by": seps, "message": _say(group, sep)}
    return None, info


def confounded_with_free(lp: LoopRun, final: LoopState, rounds: Sequence[Mapping[str, Any]],
                         unc: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Effects the data do not exclude and the free parameters cannot be told from.

    In the last round (where nothing was added), a candidate that is not significant but whose best
    fit is as good as the current model within the realisations' noise -- its chi2 within the larger of
    :data:`~regomech.calibration.criteria.CONFOUND_MARGIN_BIC` and the spread of chi2 over the
    reference's realisations (the same model on other beds), only not better -- while a free parameter sits
    there outside that parameter's interval: the interval holds only if the effect is absent, which
    the data do not say. Each such pair is reported as confounded, with the span of the parameter
    over both fits and what would separate them (the effect's ``separated_by``), and the parameter's
    uncertainty record says so. Nothing is added: the data cannot ask for the effect."""
    if not rounds or rounds[-1].get("added") is not None:
        return []
    # how far the bed's realisation alone moves chi2: the reference and its replicates, one model
    spread = 0.0
    if len(lp.realisations) >= 2:
        chis = [lp.comp.chi2(y) for y in lp.realisations]
        spread = float(max(chis) - min(chis))
    margin = max(CONFOUND_MARGIN_BIC, spread)
    out = []
    for c in rounds[-1]["candidates"]:
        if c.get("significant") or c.get("chi2") is None or not c.get("free"):
            continue
        d_chi2 = float(c["chi2"]) - final.score.chi2
        if abs(d_chi2) >= margin:
            continue
        moved: dict[str, dict[str, Any]] = {}
        for key, v in c["free"].items():
            iv = (unc.get(key) or {}).get("interval") or (unc.get(key) or {}).get("range")
            if v is None or not iv or iv[0] <= v <= iv[1]:
                continue
            moved[key] = {"with_effect": float(v), "without": final.params.get(key), "interval": list(iv),
                          "span": [min(float(iv[0]), float(v)), max(float(iv[1]), float(v))]}
        if not moved:
            continue
        e = lp.effect(c["name"])
        hint = e.separated_by
        values = ", ".join(f"{k} {fmt_value(v)}" for k, v in (c.get("values") or {}).items())
        msg = (f"confounded: {c['name']} and {', '.join(moved)} on this data: {c['name']}'s best fit ({values}; "
               + ", ".join(f"{k} = {fmt_value(m['with_effect'])}" for k, m in moved.items())
               + f") is within {margin:.3g} of the current model in chi2 ({d_chi2:+.1f}; delta BIC "
               f"{c['delta_bic']:+.1f} with its parameters), so the data do not exclude it, and "
               + "; ".join(f"{k}'s interval [{fmt_value(m['interval'][0])}, {fmt_value(m['interval'][1])}] holds only "
                           f"without it (over both: [{fmt_value(m['span'][0])}, {fmt_value(m['span'][1])}])"
                           for k, m in moved.items())
               + "; neither is decided" + (f"; {hint} would separate them" if hint else ""))
        out.append({"effect": c["name"], "free": moved, "delta_chi2": d_chi2, "delta_bic": c["delta_bic"],
                    "margin": margin, "realisation_chi2_spread": spread, "separated_by": hint, "message": msg})
    return out
