"""Parameter uncertainties of a loop state, and which measurement constrained each parameter."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from regomech.calibration.joint import JointComparison, constraint_shares
from regomech.calibration.surrogate import (
    PSpec, Surrogate, build_increments, curvature_sigma, param_value, surrogate_objective,
)

if TYPE_CHECKING:  # the loop calls this; this only reads its state
    from regomech.calibration.loop import LoopRun, LoopState

__all__ = ["uncertainties"]


def uncertainties(lp: LoopRun, state: LoopState) -> dict[str, Any]:
    """Per parameter: value, 1-sigma from the chi2 curvature on the surrogate (Delta chi2 = 1) and,
    in a joint loop, each measurement's share of its Fisher information (``constrained_by``)."""
    specs: list[PSpec] = list(lp.free)
    for e in state.effects:
        specs += lp.effect_specs(lp.effect(e), state.anchor.study)
    keys = [s.key for s in specs if s.role != "output"]
    inc = build_increments(lp.runs, lp.vectors, keys, state.anchor)
    usable = [s for s in specs if s.role == "output" or s.key in inc]
    if not usable:
        return {}
    sur = Surrogate(state.anchor, lp.vectors[state.anchor.case_id], inc)
    fixed = {k: state.params[k] for k in keys if k in state.params}
    f = surrogate_objective(lp.comp, sur, None, usable, fixed, [], lp.effect)
    u = np.array([state.params.get(s.key, param_value(state.anchor.params, s.key, state.anchor.study)) for s in usable])
    bounds = [(s.lo, s.hi) for s in usable]
    sig = curvature_sigma(f, u, bounds)
    out: dict[str, dict[str, Any]] = {s.key: {"value": float(v), "sigma": sg, "bounds": [s.lo, s.hi], "unit": s.unit,
                   "method": "chi2 curvature on the surrogate (Delta chi2 = 1)"} for s, v, sg in zip(usable, u, sig)}
    if isinstance(lp.comp, JointComparison):
        comp = lp.comp

        def yfun(x: np.ndarray) -> np.ndarray:
            p = dict(fixed)
            p.update({s.key: float(v) for s, v in zip(usable, x)})
            by_eff: dict[str, dict[str, float]] = {}
            for s in usable:
                if s.role == "output":
                    by_eff.setdefault(s.effect or "", {})[s.param or ""] = p[s.key]
            return comp.apply_outputs(sur(p), [(lp.effect(e), v) for e, v in by_eff.items()])

        shares = constraint_shares(comp, yfun, [s.key for s in usable], u, bounds)
        for k, share in shares.items():
            out[k]["constrained_by"] = share
    return out
