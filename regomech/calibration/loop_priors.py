"""The loop's use of priors, ties and joint designs (issue 15 item 3: priors, not switches).

Kept apart from :mod:`regomech.calibration.loop` (size limit); these read a :class:`LoopRun`'s
state. What the loop does with a measurement's ``[priors]`` and ``[ties]``
(:mod:`regomech.calibration.priors`):

- the model study holds the priors' values and the ties (:func:`~regomech.calibration.model.model_study_dict`);
  every run's study has the ties applied last (:meth:`LoopRun.study_for`);
- an effect whose field (or own parameter) is fixed (sd = 0) or tied is no candidate (the reason
  is reported); any other starts from the prior's value (:func:`effect_start`) within the prior's
  bounds (``value +- 4 sd``, truncated);
- the priors' chi-square (:func:`prior_penalty`) is added to every chi2 that chooses: the
  surrogate fits, each run's Score (so its BIC); the parameter uncertainties stay the data's alone;
- an effect's design runs are its :meth:`~regomech.calibration.effects.Effect.design_points`
  (:func:`effect_design_requests`); a joint design (a crust) is fitted on the surrogate around a
  run that has it (:func:`joint_anchor`).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from regomech.calibration.criteria import snap_to_grid
from regomech.calibration.effects import Effect
from regomech.calibration.evaluator import RunOutput
from regomech.calibration.joint import key_prior
from regomech.calibration.realisations import is_replicate
from regomech.calibration.surrogate import differing_params

if TYPE_CHECKING:  # the loop calls these; they only read its state
    from regomech.calibration.loop import LoopRun

__all__ = ["effect_start", "prior_penalty", "joint_anchor", "effect_design_requests"]


def effect_start(lp: LoopRun, e: Effect, study_dict: Mapping[str, Any]) -> dict[str, float]:
    """An effect's start: its own prior's value (``effect:param``), else the study's (which holds a field's prior)."""
    out = e.off_values(study_dict)
    for p in e.params:
        pr = key_prior(e.key(p.name), lp.legs, lp.priors)
        if pr is not None and ":" in pr.field:
            out[p.name] = pr.value
    return out


def prior_penalty(lp: LoopRun, params: Mapping[str, float]) -> float:
    """The priors' chi-square of a loop parameter vector; 0.0 without priors (numbers as before).

    An effect's own parameter with a prior (``effect:param``, e.g. a rig torque of 0.1 +- 0.02 N m)
    is charged also while the effect is off, at its off value: a model without the rig torque
    contradicts that prior as much as one with it at 0 does, so leaving the effect out must not
    look free. That term is the prior's untruncated Gaussian (finite), so a prior whose bounds
    exclude the off value still lets the baseline be scored."""
    total = 0.0
    for k, x in params.items():
        pr = key_prior(k, lp.legs, lp.priors)
        if pr is not None:
            total += pr.penalty(float(x))
    for e in lp.cands:
        for p in e.params:
            k = e.key(p.name)
            pr = key_prior(k, lp.legs, lp.priors)
            if k in params or pr is None or ":" not in pr.field or pr.fixed:
                continue
            total += ((p.off_value(lp.leg_of(e).model) - pr.value) / pr.sd) ** 2
    return total


def joint_anchor(lp: LoopRun, anchor: RunOutput, effects: Sequence[str]) -> RunOutput:
    """The anchor of a surrogate fit with ``effects``: a joint-design effect (a crust: thickness and
    cohesion act only together) missing from ``anchor`` is fitted around a run with it: ``anchor``
    plus the effect where one exists, else the effect's first design run, where the star families of
    its factorial meet (the other parameters' increments are added to it, as for any effect). An
    additive surrogate extrapolated to a run without the effect cannot hold that interaction (at
    zero thickness the cohesion does nothing)."""
    for name in effects:
        e = lp.effect(name)
        if not (e.joint_design and e.needs_dem) or name in anchor.effects:
            continue
        keys = {e.key(p.name) for p in e.params}
        want = set(anchor.effects) | {name}
        usable = [r for r in lp.runs if r.ok and r.case_id in lp.vectors and not is_replicate(r.role)]
        anchor = next((r for r in usable if set(r.effects) == want and differing_params(anchor, r) <= keys),
                      next((r for r in usable if r.role == f"design:{name}"), anchor))
    return anchor


def effect_design_requests(lp: LoopRun, e: Effect, ref: Mapping[str, float]) -> list[dict[str, float]]:
    """The design runs of a DEM effect at the reference ``ref``: its design points from its start,
    within the loop's bounds, snapped to the grid. A star point (not joint) names its varied
    parameter only (and any other whose start is not its off value), as the loop always did; the
    loop's design size (``lp.design.candidate_runs``) sets how many per parameter."""
    ref_study = lp.study_for(ref, leg=lp.legs.index(lp.leg_of(e)))
    specs = {ps.param or "": ps for ps in lp.effect_specs(e, ref_study)}
    start, off = effect_start(lp, e, ref_study), e.off_values(ref_study)
    runs = lp.design.candidate_runs
    pts = e.design_points(ref_study, start=start, bounds={n: (ps.lo, ps.hi) for n, ps in specs.items()}, runs=runs)
    varied = [p.name for p in e.params for _ in p.design_values(0.0, 0.0, 1.0, runs)]  # a star's points, in order
    out = []
    for i, pt in enumerate(pts):
        names = [n for n in pt if e.joint_design or n == varied[i] or start[n] != off[n]]
        out.append({**ref, **{e.key(n): snap_to_grid(pt[n], specs[n].lo, specs[n].hi) for n in names}})
    return out
