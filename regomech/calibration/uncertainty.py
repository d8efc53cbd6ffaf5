"""Parameter uncertainties of a loop state, their identifiability, and which measurement constrained each.

Identifiability (issue 15 item 4): each parameter's **profile** -- chi2 on the surrogate along
the parameter over its fitted range (:data:`PROFILE_POINTS` values), every other parameter
re-fitted at each value -- with the variance of each bin = measurement noise + the model noise
(the replicate's realisation scatter, or a point's steady-state se). A profile that rises by
less than :data:`DELTA_CHI2_IDENTIFIED` (1) anywhere in the range is flat within the noise: the
parameter is reported "not identifiable from this data" with the range it could take (its whole
fitted range), and no sigma. Otherwise the sigma is the chi2 curvature's (Delta chi2 = 1), and
the profile interval (where Delta chi2 < 1) is given with it.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from regomech.calibration.joint import JointComparison, constraint_shares
from regomech.calibration.surrogate import (
    PSpec, Surrogate, build_increments, curvature_sigma, fit_bounded, param_value, surrogate_objective,
)

if TYPE_CHECKING:  # the loop calls this; this only reads its state
    from regomech.calibration.loop import LoopRun, LoopState

__all__ = ["uncertainties", "profile", "PROFILE_POINTS", "DELTA_CHI2_IDENTIFIED", "NOT_IDENTIFIABLE"]

PROFILE_POINTS = 13
DELTA_CHI2_IDENTIFIED = 1.0
NOT_IDENTIFIABLE = "not identifiable from this data"


def profile(f: Callable[[np.ndarray], float], u: np.ndarray, bounds: Sequence[tuple[float, float]], k: int,
            n: int = PROFILE_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """chi2 along parameter ``k`` over its bounds, the others re-fitted (bounded) at each value."""
    lo, hi = bounds[k]
    grid = np.linspace(lo, hi, n)
    others = [j for j in range(len(u)) if j != k]
    vals = []
    for v in grid:
        def g(x: np.ndarray, v: float = float(v)) -> float:
            full = np.array(u, dtype=float)
            full[others] = x
            full[k] = v
            return f(full)

        vals.append(fit_bounded(g, [bounds[j] for j in others], u[others].tolist())[1] if others else g(np.array([])))
    return grid, np.array(vals)


def _identify(entry: dict[str, Any], f: Callable[[np.ndarray], float], u: np.ndarray,
              bounds: Sequence[tuple[float, float]], k: int) -> None:
    grid, vals = profile(f, u, bounds, k)
    d = vals - min(float(vals.min()), f(u))
    entry["profile"] = {"values": grid.tolist(), "delta_chi2": d.tolist(),
                        "method": "chi2 on the surrogate along the parameter, the others re-fitted; variance = noise^2 "
                                  "+ model noise^2"}
    if float(d.max()) < DELTA_CHI2_IDENTIFIED:
        entry.update({"identifiable": False, "sigma": None, "range": [float(grid[0]), float(grid[-1])],
                      "note": f"{NOT_IDENTIFIABLE}: the profile chi2 changes by {float(d.max()):.2g} (< "
                              f"{DELTA_CHI2_IDENTIFIED:g}) across [{grid[0]:.4g}, {grid[-1]:.4g}]"})
    else:
        entry.update({"identifiable": True, "profile_interval": _interval(grid, d, float(u[k]))})


def _interval(grid: np.ndarray, d: np.ndarray, at: float) -> list[float]:
    """Where the profile stays below Delta chi2 = 1 around its minimum ``at`` (linear crossings)."""
    x = np.append(grid, at)
    y = np.append(d, 0.0)
    order = np.argsort(x, kind="stable")
    x, y = x[order], y[order]
    i0 = int(np.flatnonzero(x == at)[0])
    ends = []
    for step in (-1, 1):
        i = i0
        while 0 <= i + step < len(x) and y[i + step] < DELTA_CHI2_IDENTIFIED:
            i += step
        j = i + step
        if 0 <= j < len(x) and y[j] != y[i]:
            ends.append(float(x[i] + (DELTA_CHI2_IDENTIFIED - y[i]) * (x[j] - x[i]) / (y[j] - y[i])))
        else:
            ends.append(float(x[i]))
    return sorted(ends)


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
    for i, spec in enumerate(usable):
        _identify(out[spec.key], f, u, bounds, i)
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
