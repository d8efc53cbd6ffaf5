"""Contention: when a round's significant candidates include one that changes the DEM, each is scored
under its own realisation scatter before the round decides (issue #15).

Why: the loop measures the model's scatter between bed seeds once, on the reference (the plain bed),
and scores every candidate under it (``C0``). A candidate that changes the DEM may scatter far more:
a cohesive crust of two or three grains breaks in chunks, and its torque's level scatters 5-12 x more
between bed seeds than the plain bed's (``bench/crust_noise.py``, bench/README section 9). Scored under
``C0`` it pays its own realisation noise as misfit, and one run of it says little about where its
optimum lies: its single runs at one point span chi2 23-130. So when a round has two or more
significant candidates and at least one of them needs DEM runs (and the design has replicates):

1. **Ensembles.** Each DEM contender's design runs and its best run, and an output-only
   contender's best run, get the design's ``replicates`` at bed seeds + 1 .. + N (roles
   ``replicate-k:<effect>``; the cache answers those already run). Its fit is redone on the
   ensembles' mean vectors (:meth:`~regomech.calibration.loop.LoopRun.surrogate_fit` with
   ``vectors``; a joint design's 2 x 2 factorial with its interaction,
   :class:`~regomech.calibration.surrogate.Interaction`), and the refit's optimum is run with its
   own replicates (role ``refine:<effect>``).
2. **Own covariance.** Every point with an ensemble -- a DEM contender's design points, best run and
   refined optimum; an output-only contender's best run with its replicates (the reference's are the
   loop's own, already run) -- is scored under the covariance of its own realisations
   (``set_model_noise``: per series a level and per bin the rest, as for ``C0``) by the Gaussian
   deviance. Per realisation ``i`` of the point,
   ``delta BIC_i = chi2_C(y_i) + ln det C + k ln n - (chi2_C0(y_current) + ln det C0 + k_current ln n)``,
   with the structured gain ``g_i`` of its signature under the current model's covariance ``C0``
   (:func:`~regomech.calibration.signature.signature`; why, below). The point's score is the (lower) **median**
   over its realisations of ``delta BIC_i - g_i`` (one run at a noisy point is as likely lucky as
   not; the median is not the selected best), and the candidate's is its best point's. The candidate's
   record takes that realisation's delta BIC and signature, so
   :func:`~regomech.calibration.signature.ranking_score` gives the point's score; the shared-``C0``
   record is kept under ``shared``. A candidate with no ensemble keeps its ``C0`` record.
3. The round then decides as always (:func:`~regomech.calibration.attribution.decide`:
   significance, ranking, the confounding margin), on these records.
4. A candidate added this way brings its covariance: the loop's comparison becomes its point's and
   its realisations the loop's, so the next round, and the intervals, are scored under the model
   the loop now has (:func:`adopt`).

The structure bonus when the covariances differ: the deviance is each candidate's own, but the
structured gain is measured for all of them under the current model's covariance. It says how much
of the residual's structure (data - current model) a candidate explains, and that residual, its
structure and its scatter are the current model's, the same for every contender. Measured under a
candidate's own covariance instead, a candidate with a tight scatter has every chi2 of the residual
inflated and its gain with it: on ``triax_cohesion`` rolling resistance's own structured gain came to
935 against cohesion's 575 (under C0: 336 and 352), and rolling resistance was named for an injected
cohesion.
"""
from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from regomech.calibration.criteria import DELTA_BIC_MAX, MIN_ERROR_DROP, fmt_value
from regomech.calibration.attribution import fitted_values
from regomech.calibration.evaluator import RunOutput
from regomech.calibration.progress import EFFECT_ROLES
from regomech.calibration.realisations import is_replicate, replicate_index, replicate_role
from regomech.calibration.signature import signature, structured

if TYPE_CHECKING:  # the loop calls these; they only read and extend its state
    from regomech.calibration.compare import Comparison
    from regomech.calibration.loop import LoopRun, LoopState

__all__ = ["contenders", "contend", "adopt", "own_comparison", "own_deviance", "contention_markdown"]

REFINE = "refine"


def contenders(lp: LoopRun, results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The significant candidates of a round when contention applies (two or more, one of them a DEM
    effect, and the design has replicates); else none."""
    sig = [r for r in results if r.get("significant") and r.get("_score") is not None]
    if len(sig) < 2 or not any(r.get("needs_dem") for r in sig) or lp.n_replicates < 1:
        return []
    return sig


def _members(lp: LoopRun, run: RunOutput) -> list[RunOutput]:
    """``run`` and the replicates (other bed seeds) of its parameters that came back, one per seed."""
    by_seed: dict[int, RunOutput] = {0: run}
    for r in lp.runs:
        if r.ok and is_replicate(r.role) and r.params == run.params and r.case_id in lp.vectors:
            by_seed.setdefault(replicate_index(r.role), r)
    return [by_seed[k] for k in sorted(by_seed)]


def _replicate_requests(lp: LoopRun, runs: Sequence[RunOutput], effect: str) -> list[tuple[dict[str, float], str]]:
    out = []
    for run in runs:
        have = {replicate_index(m.role) for m in _members(lp, run)}
        out += [(dict(run.params), replicate_role(k, effect)) for k in range(1, lp.n_replicates + 1) if k not in have]
    return out


def _points(lp: LoopRun, state: LoopState, r: Mapping[str, Any]) -> list[RunOutput]:
    """A contender's points to ensemble: its family's design runs of this effect and its best run."""
    best: RunOutput = r["_score"].run
    if not r["needs_dem"]:
        return [best]
    fam = lp.family(lp._dem_effects((*state.effects, r["name"])))
    pts = [x for x in fam if x.role in (f"design:{r['name']}", f"{REFINE}:{r['name']}")]
    return pts + ([best] if all(p.case_id != best.case_id for p in pts) else [])


def own_comparison(comp: Comparison, realisations: Sequence[np.ndarray]) -> Comparison:
    """A copy of ``comp`` whose model noise is these realisations' (bin vectors of one point at
    several bed seeds): the covariance a point is scored under, its own."""
    out = copy.deepcopy(comp)
    out.set_model_noise(*realisations)
    return out


def own_deviance(comp: Comparison, y: np.ndarray, k: int) -> float:
    """The Gaussian deviance of a model vector under ``comp``'s covariance with its normalisation,
    ``chi2 + ln det C + k ln n``: comparable between covariances, as chi2 alone is not."""
    return comp.chi2(y) + comp.log_det() + k * math.log(comp.size)


def _own_comp(lp: LoopRun, members: Sequence[RunOutput]) -> Comparison:
    return own_comparison(lp.comp, [lp.vectors[m.case_id] for m in members])


def _score_point(lp: LoopRun, state: LoopState, name: str, run: RunOutput, d0: float) -> dict[str, Any] | None:
    """A point's own-covariance score (module doc, 2): its realisations' delta BIC and structured gains."""
    members = _members(lp, run)
    if len(members) < 2:
        return None
    comp = _own_comp(lp, members)
    effects = (*state.effects, name)
    outs, k = lp._output_effects(effects), lp._k(effects)
    log_det = comp.log_det()
    rows = []
    for m in members:
        sc = lp.score(m, outs, k, comp)
        d_bic = sc.chi2 - comp.chi2(sc.y) + own_deviance(comp, sc.y, k) - d0  # the priors' penalty kept
        sig = signature(lp.comp, state.score.y, sc.y, k - state.score.k)  # the structure: the current model's covariance
        rows.append({"case_id": m.case_id, "role": m.role, "seed_offset": replicate_index(m.role), "delta_bic": d_bic,
                     "gain_structured": sig["gain_structured"], "score": d_bic - sig["gain_structured"],
                     "_sig": sig, "_sc": sc})
    order = sorted(range(len(rows)), key=lambda i: rows[i]["score"])
    med = rows[order[(len(rows) - 1) // 2]]  # the lower median: one realisation's own numbers
    base = lp.score(run, outs, k, comp)
    return {"case_id": run.case_id, "role": run.role, "params": dict(run.params), "realisations": len(members),
            "log_det": log_det, "score": med["score"], "median_realisation": med["case_id"],
            "delta_bic_median": med["delta_bic"],
            "rows": [{k2: v for k2, v in x.items() if not k2.startswith("_")} for x in rows],
            "_median": med, "_base": base, "_comp": comp, "_members": members}


def contend(lp: LoopRun, state: LoopState, results: list[dict[str, Any]], rnd: int) -> dict[str, Any] | None:
    """Score the round's contenders under their own realisation scatter (module doc); updates their
    records in ``results`` in place and returns the stage's record (None when it does not apply)."""
    group = contenders(lp, results)
    if not group:
        return None
    log = lp.log
    names = [r["name"] for r in group]
    # 1. ensembles of each contender's points
    reqs = [q for r in group for q in _replicate_requests(lp, _points(lp, state, r), r["name"])]
    log(f"  round {rnd}: contention of {', '.join(names)}: each scored under its own realisation scatter; "
        f"{len(reqs)} replicate run(s) of their points")
    if reqs:
        lp.run(reqs)
    # the refit on the ensembles' means, and its optimum with its replicates
    means: dict[str, np.ndarray] = dict(lp.vectors)
    for run in lp.runs:
        if run.ok and not is_replicate(run.role) and run.case_id in lp.vectors:
            ms = _members(lp, run)
            if len(ms) > 1:
                means[run.case_id] = np.mean([lp.vectors[m.case_id] for m in ms], axis=0)
    refine: list[tuple[dict[str, float], str]] = []
    for r in group:
        if not r["needs_dem"]:
            continue
        effects = (*state.effects, r["name"])
        p, _, specs, _, _ = lp.surrogate_fit(state.anchor, effects, state.params, vectors=means)
        if not any(s.effect == r["name"] for s in specs):
            continue
        req = lp.confirm_request(p, effects)
        refine.append((req, f"{REFINE}:{r['name']}"))
        refine += [(dict(req), replicate_role(k, r["name"])) for k in range(1, lp.n_replicates + 1)]
    n_refine = sum(1 for _, role in refine if role.startswith(REFINE))
    if refine:
        log(f"  round {rnd}: contention: {n_refine} refined fit(s) on the ensembles' means, each run with its replicates")
        lp.run(refine)
    # 2. own-covariance scores
    n = lp.comp.size
    d0 = state.score.chi2 - lp.comp.chi2(state.score.y) + own_deviance(lp.comp, state.score.y, state.score.k)
    record: dict[str, Any] = {"round": rnd, "contenders": names,
                              "current": {"chi2": state.score.chi2, "log_det": lp.comp.log_det(), "k": state.score.k,
                                          "bins": n},
                              "replicate_runs": len(reqs) + len(refine) - n_refine, "refine_runs": n_refine,
                              "candidates": {}}
    for r in group:
        pts = [p for p in (_score_point(lp, state, r["name"], run, d0) for run in _points(lp, state, r)) if p]
        if not pts:
            record["candidates"][r["name"]] = {"points": [], "note": "no point with replicates: scored under C0"}
            continue
        best = min(pts, key=lambda p: p["score"])
        _apply(lp, state, r, best, len(pts))
        record["candidates"][r["name"]] = {
            "points": [{k: v for k, v in p.items() if not k.startswith("_")} for p in pts], "chosen": best["case_id"],
            "score": best["score"], "delta_bic": r["delta_bic"], "significant": r["significant"]}
        log(f"  round {rnd}: {r['name']:22s} own scatter: score {best['score']:+.1f} (median of {best['realisations']} "
            f"realisations at {', '.join(f'{k}={fmt_value(v)}' for k, v in best['params'].items())}; under C0 "
            f"{r['shared']['score']:+.1f})")
    return record


def _apply(lp: LoopRun, state: LoopState, r: dict[str, Any], point: Mapping[str, Any], n_points: int) -> None:
    """Rewrite a contender's record with its best point's own-covariance score (module doc, 2)."""
    from regomech.calibration.signature import ranking_score

    med, base = point["_median"], point["_base"]
    cur = state.score
    sig = med["_sig"]
    d_bic = float(med["delta_bic"])
    drop = 1.0 - base.total / cur.total if cur.total > 0 else 0.0
    r["shared"] = {"delta_bic": r.get("delta_bic"), "bic": r.get("bic"), "significant": r.get("significant"),
                   "status": r.get("status"), "score": ranking_score(r), "run": r.get("run"),
                   "gain_structured": (r.get("signature") or {}).get("gain_structured")}
    significant = d_bic < DELTA_BIC_MAX and (drop >= MIN_ERROR_DROP or structured(sig))
    where = (f"median of {point['realisations']} realisations at its best of {n_points} point(s), under their own "
             "scatter")
    r.update({"delta_bic": d_bic, "bic": cur.bic + d_bic, "signature": sig, "significant": significant,
              "error": base.total, "channels": base.errors["channels"], "error_drop": drop, "chi2": base.chi2,
              "run": base.run.case_id, "bed": base.run.bed, "_score": base,
              **fitted_values(lp, r["name"], base),
              "own_scatter": {"realisations": point["realisations"], "points": n_points, "log_det": point["log_det"],
                              "score": point["score"], "delta_bic_median": point["delta_bic_median"]},
              "_own": {"comp": point["_comp"], "members": point["_members"]},
              "status": (f"significant ({where})" if significant else
                         f"not significant ({where}): " + (f"delta BIC {d_bic:+.1f} not below {DELTA_BIC_MAX:g}"
                                                          if d_bic >= DELTA_BIC_MAX else
                                                          f"error drop below {MIN_ERROR_DROP:.0%}"))})
    r["dem_runs"] = len({x.case_id for x in lp.runs if x.role.endswith(":" + r["name"]) and (
        x.role.split(":", 1)[0] in EFFECT_ROLES or is_replicate(x.role))})


def adopt(lp: LoopRun, chosen: Mapping[str, Any]) -> None:
    """A candidate added on its own scatter brings its covariance and realisations to the loop (module doc, 4)."""
    own = chosen.get("_own")
    if not own:
        return
    lp.comp = own["comp"]
    lp.realisations = [lp.vectors[m.case_id] for m in own["members"]]
    lp.log(f"  the loop's model noise is now {chosen['name']}'s own: {len(own['members'])} realisations at "
           + ", ".join(f"{k}={fmt_value(v)}" for k, v in own["members"][0].params.items()))


def contention_markdown(rounds: Sequence[Mapping[str, Any]]) -> list[str]:
    """The report's section: per round with a contention, each contender's score under the plain
    bed's scatter and under its own (the point, its realisations, ln det C)."""
    rows = [r for r in rounds if r.get("contention")]
    if not rows:
        return []
    L = ["## Contention: each contender under its own realisation scatter\n",
         "Two or more candidates passed and one of them changes the DEM: each was scored under the covariance of "
         "its own realisations (bed seeds + 1 .. + N at its points; chi2 + ln det C + k ln n; the lower median over "
         "the realisations of delta BIC - structured gain; see `regomech/calibration/contention.py`).\n",
         "| round | effect | score under C0 | score, own scatter | delta BIC, own | point | realisations | "
         "ln det C (C0) |\n|---|---|---|---|---|---|---|---|"]
    for rnd in rows:
        rec = rnd["contention"]
        shared = {c["name"]: c.get("shared", {}) for c in rnd["candidates"]}
        for name, c in rec["candidates"].items():
            pt = next((p for p in c["points"] if p["case_id"] == c.get("chosen")), None)
            if pt is None:
                L.append(f"| {rnd['round']} | {name} | {shared.get(name, {}).get('score', float('nan')):+.1f} | - | - | "
                         f"{c.get('note', '')} | | |")
                continue
            at = ", ".join(f"{k}={fmt_value(v)}" for k, v in pt["params"].items())
            L.append(f"| {rnd['round']} | {name} | {shared.get(name, {}).get('score', float('nan')):+.1f} | "
                     f"{pt['score']:+.1f} | {pt['delta_bic_median']:+.1f} | {at} ({pt['role']}) | {pt['realisations']} | "
                     f"{pt['log_det']:.1f} ({rec['current']['log_det']:.1f}) |")
        L.append(f"\nRound {rnd['round']}: {rec['replicate_runs']} replicate run(s), {rec['refine_runs']} refined fit(s) "
                 "on the ensembles' means.\n")
    return L
