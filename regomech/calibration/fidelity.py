"""Multi-fidelity screening (issue 15 item 8): rank the DEM candidates on cheap runs, confirm the top on full ones.

**The cheap fidelity** (:class:`Fidelity`, :func:`cheap_measured`, :func:`cheap_study_dict`) of a
wheel measurement is a shorter dig on a smaller bed:

- the compared window is cut to ``time_fraction`` (default 0.6) of its length from the spin start
  (``compare.t_max_s`` = spin start + f x (end - spin start)), and the model digs only as long as that
  window needs (``wheel.dig_s``, a declared longer one included);
- the bed is ``bed_fraction`` (default 0.6) of its length (``bed.length_m``; width and depth kept, so
  the grain count falls in proportion), which the wheel check still has to accept.

A run then costs about ``time_fraction x bed_fraction`` of a full one (the fill and the settling
in proportion to the grains). The factors and the resulting dig, bed length and bins are recorded
(``summary.json`` ``screening.cuts``). Other kinds (triaxial, slip curve) and joint loops have no
cheap fidelity yet: ``--screen`` is refused for them before anything runs.

**Screening** (``regomech loop --screen cheap``): the first batch holds, beside the full-fidelity
reference, free-parameter star and replicates, a cheap reference, the cheap star and every DEM
candidate's design runs at the cheap fidelity (the same design size, no replicates); no full
design run of a candidate. The cheap comparison takes the full replicates' model noise at the same
bins. On the cheap surrogate each candidate is fitted jointly with the free parameters, against
the cheap baseline (the free parameters alone), giving a predicted delta BIC and error drop. The
rule: candidates are ranked by predicted delta BIC; those predicted to pass
:data:`~regomech.calibration.criteria.SCREEN_FACTOR` x both thresholds (delta BIC below -5, error
drop at least 15 %) are eligible; the top ``top`` (``--screen-top``, default 1) eligible, plus any
other eligible within :data:`~regomech.calibration.criteria.CONFOUND_MARGIN_BIC` of the last of
them (so that a confounded pair is still seen at full fidelity), get their full design runs and
their confirming run, and are judged by the usual rule on full runs only. The others are "screened
out" with their cheap numbers and are not tried again in later rounds. Apparatus (output)
candidates need no run and are always judged on the full runs. Cheap runs are roles ``cheap/...``;
``summary.json`` ``cost.by_fidelity`` splits the core-hours into ``screen`` (cheap) and ``full``.
"""
from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from regomech.calibration.compare import Comparison
from regomech.calibration.criteria import (
    CONFOUND_MARGIN_BIC, DELTA_BIC_MAX, MIN_ERROR_DROP, SCREEN_FACTOR,
)
from regomech.calibration.evaluator import RunOutput
from regomech.calibration.measured import Measured
from regomech.calibration.progress import CHEAP_PREFIX
from regomech.calibration.signature import signature
from regomech.calibration.surrogate import Surrogate, build_increments
from regomech.errors import ConfigError, EngineError
from regomech.util import get_dotted

if TYPE_CHECKING:  # the loop calls these; they read and extend its state
    from regomech.calibration.effects import Effect
    from regomech.calibration.loop import LoopRun, LoopState

__all__ = ["Fidelity", "CHEAP", "CHEAP_ROLE", "SCREENS", "SCREENABLE", "cheap_measured", "cheap_study_dict",
           "cheap_loop", "screen_requests", "run_together", "screen_candidates", "choose_screened", "passes_half_rule",
           "screen_and_confirm", "predict_vector", "check_screenable"]

#: the role prefix of cheap-fidelity runs (the cost ledger's ``screen`` fidelity)
CHEAP_ROLE = CHEAP_PREFIX
#: measurement kinds with a cheap fidelity
SCREENABLE = ("wheel",)
Requests = list[tuple[dict[str, float], str]]


@dataclass(frozen=True)
class Fidelity:
    """A cheaper model of the same measurement, and how many candidates it lets through (module doc)."""

    time_fraction: float = 0.6
    bed_fraction: float = 0.6
    top: int = 1

    def __post_init__(self) -> None:
        for opt, v, lo, hi in (("--screen-time", self.time_fraction, 0.2, 1.0),
                               ("--screen-bed", self.bed_fraction, 0.3, 1.0)):
            if not (isinstance(v, (int, float)) and lo <= float(v) <= hi):
                raise ConfigError(f"{opt} = {v!r} is out of range: a fraction from {lo:g} to {hi:g} of the full "
                                  + ("compared dig" if opt == "--screen-time" else "bed length"))
        if isinstance(self.top, bool) or not isinstance(self.top, int) or not 1 <= self.top <= 5:
            raise ConfigError(f"--screen-top = {self.top!r} is out of range: 1 to 5 candidates confirmed at full fidelity")

    def as_json(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "cost_factor": round(self.time_fraction * self.bed_fraction, 4)}

    def describe(self) -> str:
        return f"dig {self.time_fraction:.0%}, bed length {self.bed_fraction:.0%}"


CHEAP = Fidelity()
#: the named screens of ``regomech loop --screen``
SCREENS: dict[str, Fidelity] = {"cheap": CHEAP}


# ---------------------------------------------------------------- the cheap fidelity
def cheap_measured(m: Measured, fid: Fidelity) -> Measured:
    """The measurement compared over the first ``time_fraction`` of its window (from the spin start)."""
    if m.kind not in SCREENABLE or m.states_only:
        raise ConfigError(f"--screen: {m.name} is a {m.kind} measurement; only {', '.join(SCREENABLE)} measurements "
                          "have a cheap fidelity (a shorter dig on a smaller bed) yet")
    t_end = float(m.frame[m.x_column].iloc[-1])
    if m.compare.t_max_s is not None:
        t_end = min(t_end, m.compare.t_max_s)
    cut = m.spin_start_s + fid.time_fraction * (t_end - m.spin_start_s)
    return dataclasses.replace(m, compare=m.compare.model_copy(update={"t_max_s": float(f"{cut:.6g}")}))


def cheap_study_dict(d: Mapping[str, Any], cheap: Measured, fid: Fidelity) -> dict[str, Any]:
    """The model study ``d`` at the cheap fidelity: the dig as long as ``cheap``'s window needs and
    the bed ``bed_fraction`` of its length; ConfigError (naming ``--screen``) when the study that
    gives is not valid or the wheel does not fit its bed (the engine-free geometry check)."""
    from regomech.calibration.effect_transforms import study_default
    from regomech.experiments.geometry_checks import check_study_geometry
    from regomech.study.load import study_from_dict

    out = copy.deepcopy(dict(d))
    assert cheap.compare.t_max_s is not None
    out.setdefault("wheel", {})["dig_s"] = math.ceil((cheap.compare.t_max_s - cheap.spin_start_s + 0.01) * 100.0) / 100.0
    length = get_dotted(out, "bed.length_m")
    length = float(study_default("bed.length_m") if length is None else length)
    out.setdefault("bed", {})["length_m"] = float(f"{length * fid.bed_fraction:.6g}")
    try:
        check_study_geometry(study_from_dict(copy.deepcopy(out), source=f"cheap fidelity of {cheap.name}"))
    except ConfigError as err:
        raise ConfigError(f"--screen ({fid.describe()}): the cheap model of {cheap.name} is not a valid study "
                          f"(use a larger --screen-bed): {err}") from None
    return out


def check_screenable(ms: Sequence[Measured], models: Sequence[Mapping[str, Any]], fid: Fidelity) -> None:
    """ConfigError before anything runs when these measurements cannot be screened at ``fid``."""
    if len(ms) > 1:
        raise ConfigError("--screen: a joint loop (several measurements) has no cheap fidelity yet; drop --screen")
    cm = cheap_measured(ms[0], fid)
    cheap_study_dict(models[0], cm, fid)
    try:
        Comparison(cm)
    except ConfigError as err:
        raise ConfigError(f"--screen ({fid.describe()}): the cut window of {cm.name} is too short to compare "
                          f"(use a larger --screen-time): {err}") from None


def cheap_loop(lp: LoopRun, fid: Fidelity) -> LoopRun | None:
    """The loop of the cheap fidelity: the same measurement cut, the same free parameters, priors and
    DEM candidates, no replicates; None when no candidate needs a DEM run (nothing to screen)."""
    from regomech.calibration.loop import LoopRun

    check_screenable([leg.m for leg in lp.legs], [leg.model for leg in lp.legs], fid)
    names = [e.name for e in lp.cands if e.needs_dem]
    if not names:
        lp.extra_notes.append("--screen: no candidate needs a DEM run; nothing screened")
        return None
    leg = lp.legs[0]
    cm = cheap_measured(leg.m, fid)
    cheap = LoopRun(cm, leg.base, lp.ev, names, lp.log, 1, False, design=dataclasses.replace(lp.design, replicates=0))
    cheap.legs[0].model = cheap_study_dict(cheap.legs[0].model, cm, fid)
    cheap.model = cheap.legs[0].model
    cheap.role_prefix = CHEAP_ROLE
    note = _bed_for_every_run(cheap)
    if note:
        lp.extra_notes.append(note)
    return cheap


def _bed_for_every_run(cheap: LoopRun) -> str:
    """Lengthen the cheap bed where a candidate's design study needs more room for the wheel than the
    baseline's (larger grains: elongated clumps); what was done, or ''. The wheel needs the bed longer
    than its diameter plus four of the largest grain radii each side (the engine-free geometry check)."""
    from regomech.experiments.geometry_checks import min_bed_length_m
    from regomech.study.load import study_from_dict

    reqs, _ = cheap.batch1_requests(cheap.reference_params())
    need, who = 0.0, ""
    for params, role in reqs:
        _, legs = cheap.cases(params, role)
        st = study_from_dict(copy.deepcopy(legs[0][0]), source="cheap fidelity")
        if st.wheel.stl_file is not None:
            continue  # a user STL: its own check (check_study_geometry) when the run is made
        n = min_bed_length_m(st, st.wheel.geometry.outer_radius_m)
        if n > need:
            need, who = n, role
    length = float(cheap.model["bed"]["length_m"])
    if need < length:
        return ""
    new = math.ceil(need * 1.02 * 1000.0) / 1000.0
    cheap.legs[0].model["bed"]["length_m"] = new
    cheap.model = cheap.legs[0].model
    return (f"--screen: the cheap bed is {new:g} m long, not {length:g} m: the grains of {who} need it "
            "(the wheel plus four grain radii each side)")


def screen_requests(lp: LoopRun, ref: Mapping[str, float]) -> Requests:
    """The cheap batch: reference, free star and every DEM candidate's design runs at the cheap fidelity."""
    if lp.cheap is None:
        return []
    reqs, _ = lp.cheap.batch1_requests(dict(ref))  # the cheap loop has no screen: its candidates' designs are in it
    return reqs


def run_together(lp: LoopRun, reqs: Requests, cheap: LoopRun | None, cheap_reqs: Requests
                 ) -> tuple[list[RunOutput], list[RunOutput]]:
    """Both loops' requests as one DEM batch (the slots stay full); each loop gets its own outputs."""
    if cheap is None or not cheap_reqs:
        return lp.run(reqs), []
    a, spans_a = lp.prepare(reqs)
    b, spans_b = cheap.prepare(cheap_reqs)
    subs = lp.ev.evaluate(a + b)
    return lp.collect(spans_a, subs[:len(a)]), cheap.collect(spans_b, subs[len(a):])


# ---------------------------------------------------------------- ranking on the cheap surrogate
def _map_model_noise(full: Comparison, cheap: Comparison) -> None:
    """The cheap bins' model variance: the full comparison's at the nearest bin of the same series."""
    by_key = {(s.channel, s.group): s for s in full.series}
    level_at = {a: v for a, _, v in full.levels}
    var = np.zeros(cheap.size)
    levels = []
    for s in cheap.series:
        f = by_key.get((s.channel, s.group))
        if f is None or not len(f.centres):
            continue
        j = np.abs(np.asarray(f.centres)[None, :] - np.asarray(s.centres)[:, None]).argmin(axis=1)
        var[s.offset:s.offset + len(s.meas)] = full.model_var[f.offset + j]
        if f.offset in level_at and len(s.meas) > 1:
            levels.append((s.offset, s.offset + len(s.meas), level_at[f.offset]))
    cheap.model_var = var
    cheap.levels = levels
    cheap.model_noise = {"method": "the full fidelity's realisation scatter at the same bins (no cheap replicates)",
                         "per_channel": {}}


def predict_vector(lp: LoopRun, anchor: RunOutput, effects: Sequence[str], p: Mapping[str, float]) -> np.ndarray:
    """The surrogate's model bins at ``p`` (free + DEM effects around ``anchor``), apparatus effects applied."""
    from regomech.calibration.loop_priors import joint_anchor

    keys = [s.key for s in lp.free] + [
        s.key for e in effects for s in lp.effect_specs(lp.effect(e), anchor.study) if s.role == "dem"
    ]
    anchor = joint_anchor(lp, anchor, effects)
    inc = build_increments(lp.runs, lp.vectors, keys, anchor)
    y = Surrogate(anchor, lp.vectors[anchor.case_id], inc)(p)
    outs = []
    for e in effects:
        eff = lp.effect(e)
        if not eff.needs_dem:
            outs.append((eff, {pp.name: p.get(eff.key(pp.name), pp.off_value(anchor.study)) for pp in eff.params}))
    return lp.comp.apply_outputs(y, outs)


def passes_half_rule(delta_bic: float | None, error_drop: float | None) -> bool:
    """Predicted to pass :data:`~regomech.calibration.criteria.SCREEN_FACTOR` x both thresholds of the loop's rule."""
    return (delta_bic is not None and error_drop is not None and delta_bic < SCREEN_FACTOR * DELTA_BIC_MAX
            and error_drop >= SCREEN_FACTOR * MIN_ERROR_DROP)


def passes_half_structured(delta_bic: float | None, sig: Mapping[str, Any]) -> bool:
    """Predicted to pass half of the delta BIC threshold with a signature whose structured part alone
    passes half of both its thresholds: such a candidate could be significant by its signature
    (:func:`~regomech.calibration.signature.structured`) even where its total error drop is predicted
    below half the required one."""
    frac = sig.get("structured_explained")
    return bool(delta_bic is not None and delta_bic < SCREEN_FACTOR * DELTA_BIC_MAX
                and sig["delta_bic_structured"] < SCREEN_FACTOR * DELTA_BIC_MAX and frac is not None
                and frac >= SCREEN_FACTOR * MIN_ERROR_DROP)


def choose_screened(rows: Sequence[Mapping[str, Any]], top: int, margin: float = CONFOUND_MARGIN_BIC) -> list[str]:
    """The candidates the rule (module doc) confirms at full fidelity, best first, from cheap rows
    ``{name, delta_bic, error_drop}``."""
    eligible = sorted((r for r in rows if passes_half_rule(r.get("delta_bic"), r.get("error_drop"))),
                      key=lambda r: r["delta_bic"])
    chosen = list(eligible[:top])
    if chosen:
        last = chosen[-1]["delta_bic"]
        chosen += [r for r in eligible[top:] if r["delta_bic"] - last < margin]
    return [r["name"] for r in chosen]


def screen_candidates(lp: LoopRun, cheap_outs: Sequence[RunOutput], ref: Mapping[str, float]) -> dict[str, dict[str, Any]]:
    """Rank the DEM candidates on the cheap runs, run the chosen ones' full design runs, and return
    the screened-out ones' ``fits`` entries (their reason and cheap numbers); records ``lp.screening``."""
    from regomech.calibration.loop_priors import effect_design_requests

    cheap, fid = lp.cheap, lp.screen
    assert cheap is not None and fid is not None
    cref = cheap_outs[0] if cheap_outs else None
    if cref is None or not cref.ok or cref.case_id not in cheap.vectors:
        raise EngineError(f"--screen: the cheap reference run failed ({cref.reason if cref else 'no run'}); "
                          "run the loop without --screen")
    _map_model_noise(lp.comp, cheap.comp)
    n = cheap.comp.size
    p0, chi0, _, _, _ = cheap.surrogate_fit(cref, [], dict(ref))
    err0 = cheap.comp.errors(predict_vector(cheap, cref, [], p0))["total"]
    bic0 = chi0 + cheap._k([]) * math.log(n)
    rows: list[dict[str, Any]] = []
    for e in cheap.cands:
        p, chi, specs, _, _ = cheap.surrogate_fit(cref, [e.name], dict(ref))
        if not any(s.effect == e.name for s in specs):  # no increment: a single joint point, or its run failed
            fam = cheap.family({e.name})
            sc = cheap.best(fam, [], cheap._k([e.name])) if fam else None
            if sc is None:
                bad = [r for r in cheap.runs if not r.ok and r.role == f"design:{e.name}"]
                why = f"its cheap design run failed: {bad[0].reason.splitlines()[0][:200]}" if bad and bad[0].reason else (
                    "no cheap design run came back")
                rows.append({"name": e.name, "delta_bic": None, "error_drop": None, "reason": why})
                continue
            rows.append({"name": e.name, "delta_bic": sc.bic - bic0, "error_drop": 1.0 - sc.total / err0 if err0 > 0 else 0.0,
                         "error": sc.total, "values": {k.split(":", 1)[1]: v for k, v in sc.run.params.items()
                                                       if k.startswith(e.name + ":")},
                         "note": "scored on its cheap design run as it is (one joint point: no surrogate fit)"})
            continue
        err = cheap.comp.errors(predict_vector(cheap, cref, [e.name], p))["total"]
        rows.append({"name": e.name, "delta_bic": chi + cheap._k([e.name]) * math.log(n) - bic0,
                     "error_drop": 1.0 - err / err0 if err0 > 0 else 0.0, "error": err,
                     "values": {k.split(":", 1)[1]: v for k, v in p.items() if k.startswith(e.name + ":")}})
    chosen = choose_screened(rows, fid.top)
    ranked = sorted(rows, key=lambda r: math.inf if r["delta_bic"] is None else r["delta_bic"])
    fits: dict[str, dict[str, Any]] = {}
    thresholds = (f"delta BIC < {SCREEN_FACTOR * DELTA_BIC_MAX:g} and error drop >= "
                  f"{SCREEN_FACTOR * MIN_ERROR_DROP:.0%}")
    for k, r in enumerate(ranked, 1):
        r["rank"] = k
        r["confirmed"] = r["name"] in chosen
        if r["confirmed"]:
            r["status"] = "confirmed at full fidelity"
        else:
            why = r.get("reason") or (f"not among the top {fid.top} (--screen-top)"
                                      if passes_half_rule(r["delta_bic"], r["error_drop"])
                                      else f"not predicted to pass {thresholds} (half the rule)")
            r["status"] = "screened out: " + why
            nums = (f"predicted delta BIC {r['delta_bic']:+.1f}, error drop {r['error_drop']:+.0%}, "
                    if r["delta_bic"] is not None else "")
            fits[r["name"]] = {"screen": f"cheap screen ({fid.describe()}): {nums}rank {k} of {len(ranked)}: {why}",
                               "predicted": {"screen_delta_bic": r["delta_bic"], "screen_error_drop": r["error_drop"],
                                             "screen_rank": k}}
        lp.log(f"  screen {k}: {r['name']:22s} " + (f"predicted dBIC {r['delta_bic']:+.1f}, error drop {r['error_drop']:+.0%}"
                                                    if r["delta_bic"] is not None else "-") + f" [{r['status']}]")
    lp.screened_out = {r["name"] for r in ranked if not r["confirmed"]}
    lens = {"full": lp.legs[0].model, "cheap": cheap.legs[0].model}
    lp.screening = {
        "fidelity": fid.as_json(), "rule": f"ranked by the cheap predicted delta BIC; confirmed at full fidelity: the top "
                                           f"{fid.top} with {thresholds}, and any other such within "
                                           f"{CONFOUND_MARGIN_BIC:g} of the last",
        "cuts": {"dig_s": [get_dotted(v, "wheel.dig_s") for v in lens.values()],
                 "bed_length_m": [get_dotted(v, "bed.length_m") for v in lens.values()],
                 "compare_t_max_s": [lp.legs[0].m.compare.t_max_s, cheap.legs[0].m.compare.t_max_s],
                 "bins": [lp.comp.size, n],
                 "grains": [lp.runs[0].bed.get("n_grains") if lp.runs else None, cref.bed.get("n_grains")]},
        "baseline": {"chi2": chi0, "bic": bic0, "error": err0, "free": {s.key: p0.get(s.key) for s in lp.free}},
        "candidates": ranked, "confirmed": chosen,
    }
    lp.extra_notes.append(f"screened on a cheap fidelity ({fid.describe()}): "
                          + ", ".join(f"{r['name']} {r['delta_bic']:+.1f}" for r in ranked if r["delta_bic"] is not None)
                          + f" (predicted delta BIC); confirmed at full fidelity: {', '.join(chosen) or 'none'}")
    reqs = [(req, f"design:{name}") for name in chosen for req in effect_design_requests(lp, lp.effect(name), ref)]
    if reqs:
        lp.log(f"batch 1b: {len(reqs)} full-fidelity design run(s) of {', '.join(chosen)}")
        lp.run(reqs)
    return fits


# ---------------------------------------------------------------- round >= 2: the surrogate's screen
def screen_and_confirm(lp: LoopRun, state: LoopState, remaining: Sequence[Effect], fits: dict[str, dict[str, Any]]) -> None:
    """Round >= 2: predict each remaining candidate on the surrogate around the new anchor; confirm
    (one DEM run) only those predicted to pass half of the thresholds, on the total or, as the rule
    admits a structured signature with a small total drop, on its structured part
    (:func:`passes_half_structured`). A candidate the cheap screen left out stays out (it has no full
    design run)."""
    cur = state.score
    reqs: Requests = []
    for e in remaining:
        if e.name in lp.screened_out:
            continue
        effects = (*state.effects, e.name)
        start = {**state.params}
        p, chi_pred, specs, f, u = lp.surrogate_fit(state.anchor, effects, start)
        y = predict_vector(lp, state.anchor, effects, p)
        err = lp.comp.errors(y)
        k = lp._k(effects)
        bic_pred = chi_pred + k * math.log(lp.comp.size)
        pred = {"predicted_error": err["total"], "predicted_delta_bic": bic_pred - cur.bic}
        drop = 1.0 - err["total"] / cur.total if cur.total > 0 else 0.0
        sig = signature(lp.comp, cur.y, y, k - cur.k)
        pred["predicted_delta_bic_structured"] = sig["delta_bic_structured"]
        fits[e.name] = {**fits.get(e.name, {}), "predicted": pred}
        if passes_half_rule(bic_pred - cur.bic, drop) or passes_half_structured(bic_pred - cur.bic, sig):
            reqs.append((lp.confirm_request(p, [x for x in effects if lp.effect(x).needs_dem]), f"screen:{e.name}"))
        else:
            fits[e.name]["screen"] = (f"surrogate predicts error {err['total']:.4g} (drop {drop:+.0%}), "
                                      f"delta BIC {bic_pred - cur.bic:+.1f} (structured part "
                                      f"{sig['delta_bic_structured']:+.1f}): below the screening thresholds")
    if reqs:
        lp.log(f"batch: {len(reqs)} screened candidate(s) confirmed by DEM")
        lp.run(reqs)
