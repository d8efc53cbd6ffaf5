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
from regomech.calibration.criteria import CONFOUND_MARGIN_BIC, DELTA_BIC_MAX, MIN_ERROR_DROP
from regomech.calibration.effects import Effect
from regomech.calibration.signature import ranking_score, signature

if TYPE_CHECKING:  # the loop calls these; they only read its state
    from regomech.calibration.loop import LoopRun, LoopState

__all__ = ["evaluate_candidate", "decide", "separation"]


def evaluate_candidate(lp: LoopRun, state: LoopState, e: Effect, fit: Mapping[str, Any]) -> dict[str, Any]:
    """A candidate's best DEM-evaluated run against the current state: its scores and whether it is significant."""
    effects = (*state.effects, e.name)
    fam = lp.family(lp._dem_effects(effects))
    base = {"name": e.name, "kind": "apparatus" if not e.soil else "soil", "needs_dem": e.needs_dem,
            "description": e.description}
    roles = (f"design:{e.name}", f"confirm:{e.name}", f"screen:{e.name}", f"refine:{e.name}")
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
    values = {k.split(":", 1)[1]: v for k, v in sc.run.params.items() if k.startswith(e.name + ":")}
    values.update(sc.outputs.get(e.name, {}))
    status = ("significant" if drop >= MIN_ERROR_DROP else
              f"significant by its signature (error drop below {MIN_ERROR_DROP:.0%}; structured part delta BIC "
              f"{sig['delta_bic_structured']:+.1f}, {sig['structured_explained']:.0%} of it explained)") if significant else (
        "not significant: " + ("error drop below {:.0%}".format(MIN_ERROR_DROP) if d_bic < DELTA_BIC_MAX else
                               f"delta BIC {d_bic:+.1f} not below {DELTA_BIC_MAX:g}"))
    runs_used = [r for r in lp.runs if r.role in roles]
    return {**base, "status": status, "significant": significant, "values": values,
            "free": {s.key: sc.run.params.get(s.key) for s in lp.free},
            "error": sc.total, "channels": sc.errors["channels"], "chi2": sc.chi2, "bic": sc.bic, "aic": sc.aic,
            "delta_bic": d_bic, "error_drop": drop, "explained_fraction": explained, "signature": sig,
            "run": sc.run.case_id, "dem_runs": len({r.case_id for r in runs_used}),
            "bed": sc.run.bed, "_score": sc}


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
