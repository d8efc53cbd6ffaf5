"""Closing the loop with measured data: calibrate, find the residual, attribute it to a missing effect.

The seed's loop (Knuth et al. 2012, J. Terramechanics 49, Fig. 1) goes wheel data -> DEM grain
parameters -> triaxial DEM -> bulk Mohr-Coulomb parameters, and back. :func:`run_loop` does one
leg against one measurement (:mod:`regomech.calibration.measured`) and predicts the other test:

1. **Model.** The study (``--study``) deep-merged with the measurement's ``[conditions]``; the
   steps become ``fill`` + the test; the dig lasts as long as the data, the triaxial strains as far.

2. **Comparison.** Model and measurement are compared on the measurement's own sampling: the model
   channels are interpolated onto the measured times (wheel, from the spin start) or strains
   (triaxial, per confining pressure), and both are averaged over bins (``compare.bin_s``,
   default 0.05 s; ``compare.bin_strain``, default 0.01). DEM reproduces the statistics of a dig,
   not its grain-by-grain realisation, so the loop compares bin means, not single samples.
   Per channel (and confining pressure) ``NRMSE = RMS(model - measured) / span``, span = the 1st-99th
   percentile range of the measured channel over the compared window (or, with
   ``normalisation = "noise"``, RMS of the residual in units of its noise). A channel's error is
   the mean over confining pressures; the **total error** is the mean over channels.

3. **Likelihood.** Residual bins are Gaussian with variance ``sigma_noise^2 / n_bin + s_model^2``:
   the declared measurement noise (or one estimated from the high-frequency part of the signal,
   said so in the report) averaged over the bin's samples, plus the **model noise** -- per bin, 2 x
   the variance of the reference and its ``replicates`` (default 3) at bed seeds + 1 .. + N
   (:mod:`regomech.calibration.realisations`). It is the error floor of a model with the right
   physics, since a real soil and the DEM bed are different realisations. ``chi2`` sums over all bins; ``BIC = chi2 + k ln n``
   (``k`` fitted parameters, ``n`` bins).

4. **Calibration** of the declared ``[free]`` parameters, with few DEM runs: a star design (the
   reference at mid-range, then 10 % and 90 % of each range: the standard design; the design size,
   :mod:`regomech.calibration.design`, sets the levels, replicates and candidate runs), an output-space surrogate (each bin's
   model value as a quadratic in each parameter, additive over parameters), a bounded fit of the
   surrogate (grid, then L-BFGS-B from scipy), and one confirming DEM run at the optimum. The
   calibrated baseline is the best DEM-evaluated run. Parameter intervals: a profile likelihood
   through the noise and a bootstrap over the seeds (:mod:`regomech.calibration.uncertainty`).

5. **Attribution.** Each candidate effect of :mod:`regomech.calibration.effects` that applies to the test is
   given its design runs at the reference (:meth:`~regomech.calibration.effects.Effect.design_points`:
   two per parameter from its start; a joint design such as the crust, thickness and cohesion
   together, a 2 x 2 factorial fitted around its first point), its own increments in the
   surrogate, a joint bounded fit with the free parameters (and effects already added), and one
   confirming run: 3 DEM runs per one-parameter candidate; apparatus (output) effects none, they
   are fitted exactly on existing runs. A candidate's result is its best DEM-evaluated run. It is
   **significant** when ``Delta BIC < -10`` against the current model *and* the total error drops
   by at least 30 % (:data:`MIN_ERROR_DROP`). The most significant (lowest BIC) is added, and the
   search repeats on the remaining candidates (screened on the surrogate; only those predicted
   significant get a confirming run) until none is significant. The explained fraction of a
   candidate is ``1 - SS_candidate / SS_current`` of the normalised squared residuals. With a
   cheap screen (:mod:`regomech.calibration.fidelity`) the DEM candidates' design runs are first
   made at a cheap fidelity (a shorter dig on a shorter bed) and ranked there; only the top ones get
   full design and confirming runs. When two or more candidates pass and one of them changes the
   DEM, each is first scored under its own realisation scatter (:mod:`regomech.calibration.contention`:
   replicates at its points, a refit on the ensembles' means, chi2 + ln det C); one added that way
   brings its covariance to the next round.

6. **Other test.** The calibrated soil (``contact`` and ``grains.shape``; apparatus effects and the
   packing of this test's bed are not soil properties of the other test) runs the other test: a
   wheel calibration predicts the triaxial c and phi, a triaxial calibration the wheel's torque
   and sinkage; with ``other`` (a measurement of that test) its error is reported.

Measurement kinds dispatch through tables, never "wheel or else triaxial": the model study
(:data:`regomech.calibration.model.MODEL_COMPLETION`), the model's output on the measured axes
(:data:`regomech.calibration.compare.MODEL_FRAMES`), the comparison
(:func:`regomech.calibration.points.comparison_for`) and the other test (``OTHER_TEST``). A slip
curve (``kind = "slip_curve"``) is point-wise: each model evaluation is one testbed case per
measured (slip, slip angle) point on one shared bed (points above the ``testbed.slip`` cap are
skipped and listed), compared per point on the channels present with sigma^2 = C_sigma^2 + the
model's steady-state se^2; model points whose steady-state test failed are listed in the report
(:mod:`regomech.calibration.points`). No other test is predicted from a slip curve.

**Priors and ties** (a sidecar's ``[priors]``, ``[ties]``): what the loop does with them is
:mod:`regomech.calibration.loop_priors`'s; without priors nothing changes.

Several measurements (``run_loop([A, B], [base_A, base_B])``, ``regomech loop --measured A.toml
--measured B.toml``) make one joint loop (:mod:`regomech.calibration.joint`): soil parameters
shared, apparatus effects per measurement, chi2 summed, BIC with the total number of bins; the
report gives each measurement's error before and after and its share of each parameter's Fisher
information. With one measurement everything is as before.

Every DEM run is a case of the executor (:mod:`regomech.execution`): a directory per hash of the
resolved study under the cache, so a repeated evaluation costs nothing; batches run in parallel.
"""
from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from regomech.study.load import read_study_dict
from regomech.calibration.effects import CATALOGUE, Effect, get_effect
from regomech.errors import ConfigError, EngineError
from regomech.calibration.measured import Measured, load_measured
from regomech.util import get_dotted, set_dotted, write_json_atomic, write_text_atomic
from regomech.calibration.criteria import (
    DELTA_BIC_MAX, LOOP_DIR, MAX_ROUNDS, MIN_ERROR_DROP, Score, fmt_value, snap_to_grid,
)
from regomech.calibration.design import Design, design_notes, design_summary, first_batch, make_design
from regomech.calibration.fidelity import (
    Fidelity, cheap_loop, run_together, screen_and_confirm, screen_candidates, screen_requests,
)
from regomech.calibration.model import model_notes, model_points, model_study_dict, slip_points, soil_of
from regomech.calibration.evaluator import Evaluator, RunOutput
from regomech.calibration.compare import Comparison, model_frame
from regomech.calibration.points import combine_points, comparison_for
from regomech.calibration.joint import (
    JointComparison, Leg, combine_legs, effect_legs, key_prior, merge_free, merge_priors, select_candidates,
)
from regomech.calibration.priors import apply_ties, prior_bounds
from regomech.calibration.loop_priors import joint_anchor, prior_penalty
from regomech.calibration.predict import OTHER_TEST, predict_other
from regomech.calibration.surrogate import (
    PSpec, Surrogate, build_increments, build_interactions, fit_bounded, param_value, surrogate_objective,
)
from regomech.calibration.report import report_markdown, summary_dict, write_plots
from regomech.calibration.uncertainty import uncertainties
from regomech.calibration.realisations import DEFAULT_REPLICATES, is_replicate, replicate_index, set_up_model_noise
from regomech.calibration.attribution import confounded_with_free, decide, evaluate_candidate
from regomech.calibration.contention import adopt, contend
from regomech.calibration.loop_inputs import as_lists, check_inputs, load_inputs

__all__ = ["DELTA_BIC_MAX", "MIN_ERROR_DROP", "Comparison", "Evaluator", "RunOutput", "model_study_dict", "run_loop", "loop_from_files"]


# ---------------------------------------------------------------- the loop
LegCases = tuple[dict[str, Any], list[tuple[int, dict[str, Any]]] | None]
EvalRequest = tuple[dict[str, float], dict[str, Any], str]  # (DEM params, study dict, role): one Evaluator request


@dataclass
class LoopState:
    effects: tuple[str, ...]  # added effects, in order
    score: Score
    params: dict[str, float]  # free + DEM-effect params of the anchor run, + output params

    @property
    def anchor(self) -> RunOutput:
        return self.score.run


class LoopRun:
    def __init__(self, measured: Measured | Sequence[Measured], base: Mapping[str, Any] | Sequence[Mapping[str, Any]],
                 evaluator: Evaluator, candidates: Sequence[str] | None, log: Callable[[str], None],
                 max_rounds: int, model_noise: bool, sources: Sequence[str] = (),
                 replicates: int = DEFAULT_REPLICATES, design: Design | None = None,
                 screen: Fidelity | None = None) -> None:
        ms = [measured] if isinstance(measured, Measured) else list(measured)
        bases = [base] * len(ms) if isinstance(base, Mapping) else list(base)
        self.legs = [Leg(m, b, model_study_dict(b, m), comparison_for(m), src)
                     for m, b, src in zip(ms, bases, list(sources) + [""] * len(ms))]
        self.m = ms[0]
        self.joint = len(ms) > 1
        self.ev = evaluator
        self.log = log
        self.max_rounds = max_rounds
        self.design = design or make_design(replicates=replicates)  # the design size (regomech.calibration.design)
        self.n_replicates = self.design.replicates if model_noise else 0  # bed seed + 1 .. + N
        self.model_noise = model_noise
        self.role_prefix = ""  # "cheap/" for the cheap fidelity's loop (regomech.calibration.fidelity)
        self.extra_notes: list[str] = []
        self.screening: dict[str, Any] | None = None  # the cheap screen's record, once it ran
        self.screened_out: set[str] = set()
        self.realisations: list[np.ndarray] = []  # bin vectors of the reference and its replicates
        self.model = self.legs[0].model
        self.kind = "+".join(m.kind for m in ms)
        self.comp: Comparison = JointComparison(self.legs) if self.joint else self.legs[0].comp
        self.skipped_points = [{**sk, "measurement": m.name} if self.joint else sk
                               for m in ms if m.kind == "slip_curve" for sk in slip_points(m)[1]]
        self.unsteady: list[dict[str, Any]] = []
        self.leg_runs: dict[str, list[RunOutput]] = {}
        self.runs: list[RunOutput] = []
        self.vectors: dict[str, np.ndarray] = {}
        self.priors = merge_priors(self.legs)
        free, self.free_legs = merge_free(self.legs)
        self.free = [PSpec(k, *prior_bounds(self.priors.prior(k), float(lo), float(hi)), "free") for k, (lo, hi) in free.items()]
        pool = list(CATALOGUE.values()) if candidates is None else [get_effect(c) for c in candidates]
        self.cands, self.not_applicable = select_candidates(self.legs, pool)
        self._effects = {e.name: e for e in self.cands}
        #: joint loop: the legs each candidate's study changes act on (its kinds, not declared there)
        self.acts_on = {e.name: effect_legs(self.legs, e) for e in self.cands}
        self.screen = screen
        self.cheap: LoopRun | None = cheap_loop(self, screen) if screen is not None else None

    def notes(self) -> list[str]:
        return ([(f"{leg.name}: " if self.joint else "") + n for leg in self.legs for n in model_notes(leg.m)]
                + design_notes(self) + self.extra_notes)

    def effect(self, name: str) -> Effect:
        """A catalogue effect, or a measurement's own apparatus effect (``<effect>@<measurement>``)."""
        return self._effects.get(name) or get_effect(name)

    def leg_of(self, e: Effect) -> Leg:
        """The leg an effect's bounds come from: its own (apparatus), else the first it applies to."""
        name = getattr(e, "leg", "")
        return next((leg for leg in self.legs if leg.name == name or (not name and leg.m.kind in e.kinds)), self.legs[0])

    # -- parameters
    def effect_specs(self, e: Effect, study_dict: Mapping[str, Any]) -> list[PSpec]:
        out = []
        leg = self.leg_of(e)
        if self.joint:  # bounds scaled by a study field: the leg's own model study
            study_dict = leg.model
        for p in e.params:
            lo, hi = e.bounds(p, leg.m.channel_scale(), study_dict)
            over = leg.m.effects.bounds.get(f"{getattr(e, 'base_name', '') or e.name}:{p.name}")
            if over is not None:
                lo, hi = float(over[0]), float(over[1])
            lo, hi = prior_bounds(key_prior(e.key(p.name), self.legs, self.priors), lo, hi)
            out.append(PSpec(e.key(p.name), lo, hi, "output" if not e.needs_dem else "dem", e.name, p.name, p.unit))
        return out

    def penalty(self, params: Mapping[str, float]) -> float:
        """The priors' chi-square (:func:`~regomech.calibration.loop_priors.prior_penalty`), added to every chi2 that chooses."""
        return prior_penalty(self, params)

    def study_for(self, params: Mapping[str, float], role: str = "", leg: int = 0) -> dict[str, Any]:
        """The model study of leg ``leg`` (the measurement, with one) at ``params``; the ties last, so a
        tied field follows its target wherever a free parameter or an effect moved it."""
        d = copy.deepcopy(self.legs[leg].model)
        kind = self.legs[leg].m.kind
        for s in self.free:
            if s.key in params and leg in self.free_legs[s.key]:
                set_dotted(d, s.key, float(params[s.key]))
        by_eff: dict[str, dict[str, float]] = {}
        for k, v in params.items():
            if ":" in k:
                eff, par = k.split(":", 1)
                if self.effect(eff).needs_dem:
                    by_eff.setdefault(eff, {})[par] = float(v)
        for name in CATALOGUE:  # catalogue order, so a study is the same whatever the order of addition
            if name in by_eff and kind in get_effect(name).kinds and leg in self.acts_on.get(name, [leg]):
                d = get_effect(name).study(d, by_eff[name])
        if self.legs[leg].m.priors.tie_list:
            d = apply_ties(d, self.legs[leg].m.priors)
        if replicate_index(role):
            d.setdefault("bed", {})["seed"] = int(get_dotted(d, "bed.seed", 12345)) + replicate_index(role)
        return d

    def cases(self, params: Mapping[str, float], role: str) -> tuple[dict[str, float], list[LegCases]]:
        """The DEM parameters, and per leg its model study and (point-wise kinds) point studies."""
        dem_params = {k: v for k, v in params.items() if ":" not in k or self.effect(k.split(":")[0]).needs_dem}
        legs = []
        for i, leg in enumerate(self.legs):
            d = self.study_for(dem_params, role, i)
            legs.append((d, model_points(d, leg.m)))
        return dem_params, legs

    def run(self, requests: Sequence[tuple[dict[str, float], str]]) -> list[RunOutput]:
        """Run ``(params, role)`` requests as one DEM batch (:func:`~regomech.calibration.fidelity.run_together`
        runs two loops' requests, full and cheap, as one)."""
        reqs, spans = self.prepare(requests)
        return self.collect(spans, self.ev.evaluate(reqs))

    def prepare(self, requests: Sequence[tuple[dict[str, float], str]]) -> tuple[list[EvalRequest], list[Any]]:
        """The evaluator's requests of ``requests`` (roles prefixed by :attr:`role_prefix` for the ledger)."""
        reqs: list[EvalRequest] = []
        spans = []
        for params, role in requests:
            dem_params, legs = self.cases(params, role)
            parts = []
            r = self.role_prefix + role
            for d, pts in legs:
                parts.append((d, pts, len(reqs)))
                reqs += [(dem_params, sd, r) for _, sd in pts] if pts is not None else [(dem_params, d, r)]
            spans.append((dem_params, role, parts))
        return reqs, spans

    def collect(self, spans: Sequence[Any], subs: Sequence[RunOutput]) -> list[RunOutput]:
        """This loop's RunOutputs from the evaluator's answers to :meth:`prepare`'s requests."""
        outs = []
        for dem_params, role, parts in spans:
            leg_outs = []
            for leg, (d, pts, i0) in zip(self.legs, parts):
                if pts is None:
                    subs[i0].role = role
                    leg_outs.append(subs[i0])
                    continue
                o = combine_points(dem_params, role, d, [r for r, _ in pts], subs[i0:i0 + len(pts)], leg.m, leg.m.channels)
                self._note_unsteady(o, role, leg.name)
                leg_outs.append(o)
            o = combine_legs(dem_params, role, leg_outs) if self.joint else leg_outs[0]
            if self.joint:
                self.leg_runs[o.case_id] = leg_outs
            outs.append(o)
        for o in outs:
            if o.ok and o.case_id not in self.vectors:
                try:
                    self.vectors[o.case_id] = self.bins(o)
                except (EngineError, KeyError, ValueError) as err:
                    o.ok, o.reason = False, f"output not comparable: {err}"
            if not o.ok:
                self.log(f"    run {o.case_id} ({o.role}) failed: {o.reason.splitlines()[0] if o.reason else ''}")
            self.runs.append(o)
        return outs

    def _note_unsteady(self, o: RunOutput, role: str, leg: str) -> None:
        for u in o.summary.get("unsteady_points", []):
            if not any(x["case_id"] == u["case_id"] for x in self.unsteady):
                self.unsteady.append({**u, "role": role, **({"measurement": leg} if self.joint else {})})
                self.log(f"    model point slip {u['slip']:g}, slip angle {u['slip_angle_deg']:g} deg ({u['case_id']}, "
                         f"{role}) is not steady: compared, and listed in the report")

    def leg_outputs(self, run: RunOutput) -> list[RunOutput]:
        """One RunOutput per leg of an evaluation."""
        return self.leg_runs.get(run.case_id, [run])

    def frames(self, run: RunOutput) -> list[pd.DataFrame]:
        """The model's output of each leg on its measurement's axes."""
        return [model_frame(o, leg.m) for o, leg in zip(self.leg_outputs(run), self.legs)]

    def bins(self, run: RunOutput) -> np.ndarray:
        frames = self.frames(run)
        return self.comp.bins_of_legs(frames) if isinstance(self.comp, JointComparison) else self.comp.bins_of(frames[0])

    # -- scoring
    def score(self, run: RunOutput, output_effects: Sequence[str], k: int, comp: Comparison | None = None) -> Score:
        """``run`` scored with ``output_effects`` fitted exactly, under ``comp``'s covariance (default the loop's)."""
        comp = self.comp if comp is None else comp
        y = self.vectors[run.case_id]
        specs = [s for e in output_effects for s in self.effect_specs(self.effect(e), run.study)]
        fitted: dict[str, dict[str, float]] = {}
        if specs:
            f = surrogate_objective(comp, None, y, specs, {}, [], self.effect, self.penalty)
            u, _ = fit_bounded(f, [(s.lo, s.hi) for s in specs])
            for s, v in zip(specs, u):
                fitted.setdefault(s.effect or "", {})[s.param or ""] = float(v)
        yo = comp.apply_outputs(y, [(self.effect(e), v) for e, v in fitted.items()])
        out_keys = {f"{e}:{par}": v for e, vals in fitted.items() for par, v in vals.items()}
        chi2 = comp.chi2(yo) + self.penalty({**run.params, **out_keys})
        return Score(run, chi2, k, comp.size, comp.errors(yo), fitted, yo)

    def family(self, dem_effects: set[str]) -> list[RunOutput]:
        return [r for r in self.runs if r.ok and not is_replicate(r.role) and set(r.effects) == dem_effects]

    def best(self, runs: Sequence[RunOutput], output_effects: Sequence[str], k: int) -> Score | None:
        scores = [self.score(r, output_effects, k) for r in runs if r.case_id in self.vectors]
        return min(scores, key=lambda s: s.chi2) if scores else None

    # -- surrogate fit of a model (free + effects) around an anchor
    def surrogate(self, anchor: RunOutput, effects: Sequence[str], specs: Sequence[PSpec],
                  vectors: Mapping[str, np.ndarray] | None = None) -> Surrogate:
        """The surrogate around ``anchor`` of the DEM keys of ``specs``: the star families' increments,
        and the interaction of each joint-design effect's pair (:func:`build_interactions`); on
        ``vectors`` (default the runs' own: the contention stage passes its ensembles' means)."""
        vecs = self.vectors if vectors is None else vectors
        dem_keys = [s.key for s in specs if s.role != "output"]
        inc = build_increments(self.runs, vecs, dem_keys, anchor)
        sur = Surrogate(anchor, vecs[anchor.case_id], inc)
        pairs = [(e.key(e.params[0].name), e.key(e.params[1].name)) for e in map(self.effect, effects)
                 if e.joint_design and e.needs_dem and len(e.params) == 2]
        sur.interactions = build_interactions(sur, self.runs, vecs, pairs)
        return sur

    def surrogate_fit(
        self, anchor: RunOutput, effects: Sequence[str], start: Mapping[str, float],
        vectors: Mapping[str, np.ndarray] | None = None,
    ) -> tuple[dict[str, float], float, list[PSpec], Callable[[np.ndarray], float], np.ndarray]:
        anchor = joint_anchor(self, anchor, effects)
        specs: list[PSpec] = list(self.free)
        for e in effects:
            specs += self.effect_specs(self.effect(e), anchor.study)
        sur = self.surrogate(anchor, effects, specs, vectors)
        inc = sur.inc
        fit_specs = []
        for s in specs:
            if s.role == "output":
                fit_specs.append(s)
            elif s.key in inc:
                lo, hi = inc[s.key].hull
                w = hi - lo
                if s.role == "dem":
                    lo, hi = max(s.lo, lo - 0.1 * w), min(s.hi, hi + 0.1 * w)
                else:
                    lo, hi = s.lo, s.hi
                fit_specs.append(PSpec(s.key, lo, hi, s.role, s.effect, s.param, s.unit))
        fixed = {s.key: param_value(anchor.params, s.key, anchor.study) for s in specs if s.role != "output"}
        f = surrogate_objective(self.comp, sur, None, fit_specs, fixed, [], self.effect, self.penalty)
        x0 = [start.get(s.key, fixed.get(s.key, 0.5 * (s.lo + s.hi))) for s in fit_specs]
        u, val = fit_bounded(f, [(s.lo, s.hi) for s in fit_specs], x0)
        p = dict(fixed)
        for s, v in zip(fit_specs, u):
            p[s.key] = snap_to_grid(float(v), s.lo, s.hi) if s.role != "output" else float(v)
        return p, val, fit_specs, f, u

    def confirm_request(self, p: Mapping[str, float], effects: Sequence[str]) -> dict[str, float]:
        req = {k: v for k, v in p.items() if ":" not in k or (k.split(":")[0] in effects and self.effect(k.split(":")[0]).needs_dem)}
        return req

    # -- the procedure
    def reference_params(self) -> dict[str, float]:
        """The free parameters at the middle of their bounds: the reference run."""
        return {s.key: snap_to_grid(s.lo + 0.5 * (s.hi - s.lo), s.lo, s.hi) for s in self.free}

    def batch1_requests(
        self, ref: dict[str, float]
    ) -> tuple[list[tuple[dict[str, float], str]], dict[str, list[dict[str, float]]]]:
        """The first batch of DEM runs (its requests and each candidate's design points): the design
        size's (:func:`~regomech.calibration.design.first_batch`); shared by :meth:`execute` and the dry run."""
        return first_batch(self, ref)

    def execute(self) -> dict[str, Any]:
        t0 = time.monotonic()
        log = self.log
        ref = self.reference_params()
        log("loop: " + "; ".join(f"{leg.m.kind} measurement {leg.name} ({len(leg.m.frame)} rows, {leg.comp.size} bins, "
                                 f"channels {', '.join(leg.m.channels)})" for leg in self.legs)
            + f"{' (joint likelihood)' if self.joint else ''}; free {', '.join(s.key for s in self.free) or 'none'}; candidates "
            f"{', '.join(e.name for e in self.cands) or 'none'}")
        for note in self.notes():
            log(f"note: {note}")
        for sk in self.skipped_points:
            log(f"  point skipped: slip {sk['slip']:g}, slip angle {sk['slip_angle_deg']:g} deg (line {sk['line']}): {sk['reason']}")
        reqs, designs = self.batch1_requests(ref)
        cheap_reqs = screen_requests(self, ref) if self.cheap else []
        log(f"batch 1 ({self.design.name} design): reference, {len(self.free) * len(self.design.fractions)} design run(s) "
            f"of the free parameters, {self.n_replicates} replicate(s), {sum(len(v) for v in designs.values())} candidate "
            f"design run(s)" + (f", {len(cheap_reqs)} cheap screening run(s)" if self.cheap else ""))
        outs, cheap_outs = run_together(self, reqs, self.cheap, cheap_reqs)
        reference = outs[0]
        if not reference.ok:
            raise EngineError(f"the reference run of the baseline failed: {reference.reason}")
        frames = self.frames(reference)
        if isinstance(self.comp, JointComparison):
            self.comp.set_leg_noise(frames)
        else:
            self.comp.set_run_noise(frames[0])
        set_up_model_noise(self, outs, reference)
        fits: dict[str, dict[str, Any]] = screen_candidates(self, cheap_outs, ref) if self.cheap else {}
        # batch 2: confirm the baseline fit and every candidate's joint fit
        k0 = len(self.free)
        p_base, _, _, _, _ = self.surrogate_fit(reference, [], ref)
        confirm: list[tuple[dict[str, float], str]] = [(self.confirm_request(p_base, []), "baseline-confirm")]
        for e in self.cands:
            p_c, chi_pred, specs, _, _ = self.surrogate_fit(reference, [e.name], ref)
            fits[e.name] = {**fits.get(e.name, {}), "surrogate": p_c, "chi2_pred": chi_pred}
            if e.needs_dem and not any(s.effect == e.name for s in specs):
                continue  # no design run came back: nothing to fit
            confirm.append((self.confirm_request(p_c, [e.name]), f"confirm:{e.name}"))
        log(f"batch 2: baseline calibration and {len(self.cands)} candidate fit(s), one confirming run each")
        self.run(confirm)
        base_score = self.best(self.family(set()), [], k0)
        assert base_score is not None
        state = LoopState((), base_score, {**base_score.run.params})
        baseline = state
        log(f"baseline: error {base_score.total:.4g} (" + ", ".join(f"{c} {v:.3g}" for c, v in base_score.errors["channels"].items())
            + f"), chi2 {base_score.chi2:.4g}, BIC {base_score.bic:.4g}, at "
            + ", ".join(f"{k}={fmt_value(v)}" for k, v in base_score.run.params.items()))
        rounds: list[dict[str, Any]] = []
        remaining = list(self.cands)
        for rnd in range(1, self.max_rounds + 1):
            if not remaining:
                break
            results = []
            if rnd > 1:
                screen_and_confirm(self, state, remaining, fits)
            for e in remaining:
                results.append(evaluate_candidate(self, state, e, fits.get(e.name, {})))
            contention = contend(self, state, results, rnd)  # two or more significant, one a DEM effect
            chosen, confounded = decide(results, self.effect, self.comp, [leg.m.kind for leg in self.legs])
            rounds.append({"round": rnd, "current_error": state.score.total, "current_bic": state.score.bic,
                           "candidates": [{k: v for k, v in r.items() if not k.startswith("_")} for r in results],
                           "added": chosen["name"] if chosen else None, "confounded": confounded,
                           **({"contention": contention} if contention else {})})
            if confounded:
                log(f"  round {rnd}: {confounded['message']}")
            for r in sorted(results, key=lambda r: r.get("error", math.inf)):
                log(f"  round {rnd}: {r['name']:22s} " + (
                    f"error {r['error']:.4g} (drop {r['error_drop']:+.0%}), dBIC {r['delta_bic']:+.1f}, explains "
                    f"{r['explained_fraction']:.0%} [{r['status']}]" if r.get("error") is not None else f"[{r['status']}]"))
            if chosen is None:
                break
            adopt(self, chosen)  # added on its own scatter: the loop's comparison is now its
            sc: Score = chosen["_score"]
            params = {**sc.run.params}
            for eff, vals in sc.outputs.items():
                for par, v in vals.items():
                    params[f"{eff}:{par}"] = v
            state = LoopState((*state.effects, chosen["name"]), sc, params)
            remaining = [e for e in remaining if e.name != chosen["name"]]
            log(f"round {rnd}: added {chosen['name']} -> error {sc.total:.4g}")
        final = state
        unc = uncertainties(self, final)
        with_free = confounded_with_free(self, final, rounds, unc)  # an effect the free parameters cannot be told from
        for c in with_free:
            log(f"  round {rounds[-1]['round']}: {c['message']}")
            for key, m in c["free"].items():
                unc[key].setdefault("confounded_with", []).append({"effect": c["effect"], **m})
        wall = time.monotonic() - t0
        return {"baseline": baseline, "final": final, "rounds": rounds, "uncertainties": unc, "wall_s": wall,
                "notes": self.notes(), "confounded_with_free": with_free}

    def _dem_effects(self, effects: Sequence[str]) -> set[str]:
        return {e for e in effects if self.effect(e).needs_dem}

    def _output_effects(self, effects: Sequence[str]) -> list[str]:
        return [e for e in effects if not self.effect(e).needs_dem]

    def _k(self, effects: Sequence[str]) -> int:
        return len(self.free) + sum(len(self.effect(e).params) for e in effects)


# ---------------------------------------------------------------- entry points
def run_loop(
    measured: Measured | Sequence[Measured],
    base: Mapping[str, Any] | Sequence[Mapping[str, Any]],
    out_dir: Path,
    *,
    evaluator: Evaluator | None = None,
    candidates: Sequence[str] | None = None,
    other: Measured | None = None,
    other_base: Mapping[str, Any] | None = None,
    predict: bool = True,
    max_rounds: int = MAX_ROUNDS,
    model_noise: bool = True,
    replicates: int = DEFAULT_REPLICATES,
    design: Design | None = None,
    screen: Fidelity | None = None,
    jobs: int | None = None,
    log: Callable[[str], None] | None = None,
    study_source: str | Sequence[str] = "",
) -> dict[str, Any]:
    """Calibrate, attribute and report; write ``out_dir/loop/{summary.json, report.md, *.png}``.

    ``measured`` is one measurement or several (a joint loop, :mod:`regomech.calibration.joint`),
    with one ``base`` study each (or one for all). ``candidates`` restricts the effects considered
    (default: every catalogue effect that applies). ``design`` sets the design size
    (:mod:`regomech.calibration.design`; default the standard design with ``replicates``), ``screen``
    a cheap fidelity that ranks the DEM candidates first (:mod:`regomech.calibration.fidelity`).
    Returns the summary (as written).
    """
    log = log or (lambda msg: None)
    ms, bases = as_lists(measured, base)
    sources = [study_source] * len(ms) if isinstance(study_source, str) else list(study_source)
    check_inputs(ms, bases, candidates, screen)  # before anything is written or run
    other_kind = OTHER_TEST.get(ms[0].kind) if len(ms) == 1 else None
    if other is not None and other.kind != other_kind:
        raise ConfigError(f"{other.sidecar_path}: the other measurement of a {ms[0].kind} calibration must be a "
                          f"{other_kind or 'test the loop predicts (none for this kind or a joint loop)'} test, got {other.kind}")
    out = Path(out_dir) / LOOP_DIR
    out.mkdir(parents=True, exist_ok=True)
    ev = evaluator or Evaluator(out / "runs", jobs=jobs, log=log)
    counts0 = dict(ev.counts)
    lp = LoopRun(ms, bases, ev, candidates, log, max_rounds, model_noise, sources, replicates, design, screen)
    res = lp.execute()
    baseline: LoopState = res["baseline"]
    final: LoopState = res["final"]
    prediction = None
    if other_kind is not None and (predict or other is not None):
        prediction = predict_other(soil_of(final.anchor.study), other_kind, other_base or bases[0], ev, other, log)
    used = {k: ev.counts[k] - counts0[k] for k in counts0}
    summary = summary_dict(lp, res, prediction, ms[0], sources[0], used, out)
    summary.update(design_summary(lp))  # the design size and the cheap screen's ranking
    write_json_atomic(out / "summary.json", summary)
    plots = write_plots(lp, baseline, final, res["rounds"], prediction, out)
    write_text_atomic(out / "report.md", report_markdown(summary, plots))
    log(f"loop: error {summary['baseline_error']:.4g} -> {summary['final_error']:.4g}; effects added: "
        f"{', '.join(e['name'] for e in summary['effects_added']) or 'none'}; {summary['dem_runs']} DEM run(s); "
        f"report in {out / 'report.md'}")
    return summary


def loop_from_files(measured_path: Path | Sequence[Path], study_path: Path | None, out_dir: Path, *,
                    other_path: Path | None = None, other_study_path: Path | None = None, **kw: Any) -> dict[str, Any]:
    """:func:`run_loop` from sidecars and study files (and optionally the other test's sidecar/study)."""
    paths = [measured_path] if isinstance(measured_path, Path) else list(measured_path)
    ms, bases, sources = load_inputs(paths, study_path)
    other = load_measured(other_path) if other_path is not None else None
    other_base = read_study_dict(other_study_path) if other_study_path is not None else None
    return run_loop(ms if len(ms) > 1 else ms[0], bases if len(ms) > 1 else bases[0], out_dir, other=other,
                    other_base=other_base, study_source=sources if len(ms) > 1 else sources[0], **kw)
