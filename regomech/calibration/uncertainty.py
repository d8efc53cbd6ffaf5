"""Parameter intervals of a loop state, their identifiability, and which measurement constrained each.

Issue 15 item 4: an interval must hold through the noise, so it is never a curvature alone.
Per parameter, two parts, combined:

1. **Profile likelihood** -- chi2 on the surrogate along the parameter over its fitted range
   (:data:`PROFILE_POINTS` values), every other parameter re-fitted at each value, with each bin's
   variance = measurement noise + the realisation scatter of the model (the reference and its
   replicates at other bed seeds, :mod:`regomech.calibration.realisations`, with each series'
   common level as one shared error) + the surrogate's own error (leave-one-out at its interior
   design levels). The interval is where the profile stays
   within ``Delta chi2 < T`` of its minimum, ``T = 1 x max(1, chi2_min / dof)``: the Birge ratio
   correction, which widens it by sqrt(chi2/dof) when the fit is worse than its variances say
   (a model discrepancy the seeds do not sample, e.g. another grain realisation).
2. **Bootstrap over the seeds** -- a realisation error is correlated across bins (a denser bed
   raises the whole torque curve), which independent per-bin variances count as many independent
   bins. In each of :data:`BOOTSTRAP_DRAWS` draws the data, the anchor run and every design run
   behind the surrogate get a realisation error of their own (a deviation of one of the N + 1
   realisations from their mean, random sign: :func:`~regomech.calibration.realisations.deviations`;
   a design run at other parameters is another bed), the surrogate is rebuilt and all parameters
   re-fitted; ``sigma_seed`` is the RMS shift of the estimate, times the Student-t factor for 68 %
   with (realisations - 1) degrees of freedom.

The interval's half-widths are the profile's (from the estimate) and ``sigma_seed`` in quadrature,
clipped to the range. A parameter whose profile rises by less than ``T`` across its range (flat
within the noise), or whose interval fills its whole range, is reported "not identifiable from this
data" with the range it could take, and no sigma. Otherwise ``sigma`` is half the interval's width.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.stats import t as student_t

from regomech.calibration.joint import JointComparison, constraint_shares
from regomech.calibration.realisations import deviations, is_replicate, loo_variance
from regomech.calibration.surrogate import PSpec, Surrogate, build_increments, fit_bounded, param_value

if TYPE_CHECKING:  # the loop calls this; this only reads its state
    from regomech.calibration.loop import LoopRun, LoopState

__all__ = ["uncertainties", "profile", "assess", "profile_interval", "birge_factor", "seed_sigma", "t_factor",
           "PROFILE_POINTS", "BOOTSTRAP_DRAWS", "DELTA_CHI2_IDENTIFIED", "NOT_IDENTIFIABLE", "METHOD"]

PROFILE_POINTS = 25
BOOTSTRAP_DRAWS = 32
DELTA_CHI2_IDENTIFIED = 1.0
NOT_IDENTIFIABLE = "not identifiable from this data"
ONE_SIGMA = 0.8413447460685429  # the upper quantile of a 68.3 % two-sided interval
METHOD = ("profile likelihood on the surrogate (Delta chi2 < Birge-scaled 1; variance = noise^2 + realisation "
          "scatter^2 + surrogate leave-one-out^2) with a bootstrap over the bed seeds in quadrature")


def profile(f: Callable[[np.ndarray], float], u: np.ndarray, bounds: Sequence[tuple[float, float]], k: int,
            n: int = PROFILE_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """chi2 along parameter ``k`` over its bounds, the others re-fitted (bounded) at each value."""
    lo, hi = bounds[k]
    grid = np.unique(np.append(np.linspace(lo, hi, n), np.clip(u[k], lo, hi)))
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


def birge_factor(chi2_min: float, dof: int) -> float:
    """The Delta chi2 scale of a poor fit: max(1, chi2_min / dof) (the Birge ratio squared)."""
    return max(1.0, float(chi2_min) / max(1, int(dof)))


def t_factor(realisations: int) -> float:
    """Student-t factor of a 68 % interval from a scatter of ``realisations`` runs (dof = n - 1)."""
    return float(student_t.ppf(ONE_SIGMA, max(1, realisations - 1)))


def seed_sigma(estimates: Sequence[np.ndarray], centre: np.ndarray) -> np.ndarray | None:
    """RMS shift of the re-fitted estimates from ``centre`` (one per parameter); None without any."""
    if not len(estimates):
        return None
    arr = np.vstack([np.asarray(e, dtype=float) for e in estimates])
    return np.asarray(np.sqrt(np.mean((arr - np.asarray(centre, dtype=float)) ** 2, axis=0)), dtype=float)


def profile_interval(grid: np.ndarray, d: np.ndarray, threshold: float) -> list[float]:
    """Where the profile ``d`` (Delta chi2) stays below ``threshold`` around its minimum: linear
    crossings between grid values; a side that never crosses ends at the grid's end."""
    i0 = int(np.argmin(d))
    ends = []
    for step in (-1, 1):
        i = i0
        while 0 <= i + step < len(grid) and d[i + step] < threshold:
            i += step
        j = i + step
        if 0 <= j < len(grid) and d[j] != d[i]:
            ends.append(float(grid[i] + (threshold - d[i]) * (grid[j] - grid[i]) / (d[j] - d[i])))
        else:
            ends.append(float(grid[i]))
    return sorted(ends)


def assess(value: float, grid: np.ndarray, d: np.ndarray, threshold: float, seed_half: float | None,
           bounds: tuple[float, float]) -> dict[str, Any]:
    """One parameter's verdict from its profile (``grid``, ``d`` = Delta chi2), the threshold ``T``
    and the seed bootstrap's half-width: the interval, or "not identifiable" with its range."""
    lo_b, hi_b = float(bounds[0]), float(bounds[1])
    dmax = float(np.max(d))
    rng = [lo_b, hi_b]
    if dmax < threshold:
        return {"identifiable": False, "sigma": None, "interval": None, "range": rng,
                "note": f"{NOT_IDENTIFIABLE}: the profile chi2 changes by {dmax:.3g} (< {threshold:.3g}, the "
                        f"Birge-scaled Delta chi2) across [{lo_b:.4g}, {hi_b:.4g}]"}
    plo, phi = profile_interval(grid, d, threshold)
    plo, phi = min(plo, value), max(phi, value)
    s = float(seed_half or 0.0)
    lo = max(lo_b, value - math.hypot(value - plo, s))
    hi = min(hi_b, value + math.hypot(phi - value, s))
    at_lo, at_hi = lo <= lo_b + 1e-12 * (hi_b - lo_b), hi >= hi_b - 1e-12 * (hi_b - lo_b)
    if at_lo and at_hi:
        return {"identifiable": False, "sigma": None, "interval": None, "range": rng, "profile_interval": [plo, phi],
                "note": f"{NOT_IDENTIFIABLE}: its interval (profile [{plo:.4g}, {phi:.4g}], seed scatter {s:.3g}) "
                        f"fills the whole range [{lo_b:.4g}, {hi_b:.4g}]"}
    out: dict[str, Any] = {"identifiable": True, "sigma": 0.5 * (hi - lo), "interval": [lo, hi],
                           "profile_interval": [plo, phi]}
    if at_lo or at_hi:
        out["note"] = f"bounded by the range: the data allow up to its {'lower' if at_lo else 'upper'} bound"
    return out


def _objective(lp: LoopRun, sur: Surrogate, specs: Sequence[PSpec], fixed: Mapping[str, float],
               v_sur: np.ndarray) -> Callable[[np.ndarray], float]:
    """chi2 (with the priors' penalty) of the surrogate at ``u``: the comparison's covariance with the
    surrogate's own per-bin variance ``v_sur`` added."""
    comp = lp.comp
    out_specs = [s for s in specs if s.role == "output"]

    def f(u: np.ndarray) -> float:
        p = dict(fixed)
        p.update({s.key: float(v) for s, v in zip(specs, u)})
        by_eff: dict[str, dict[str, float]] = {}
        for s in out_specs:
            by_eff.setdefault(s.effect or "", {})[s.param or ""] = p[s.key]
        r = comp.apply_outputs(sur(p), [(lp.effect(e), v) for e, v in by_eff.items()]) - comp.meas
        return comp.quad(r, v_sur) + lp.penalty(p)

    return f


def _seed_bootstrap(lp: LoopRun, state: LoopState, keys: Sequence[str], usable: Sequence[PSpec],
                    fixed: Mapping[str, float], v_sur: np.ndarray, bounds: Sequence[tuple[float, float]],
                    u_fit: np.ndarray, reals: Sequence[np.ndarray], n: int = BOOTSTRAP_DRAWS) -> list[np.ndarray]:
    """Re-fitted estimates, one per draw: the data, the anchor and every design run each shifted by a
    realisation error drawn from ``reals``' deviations (random sign), the surrogate rebuilt."""
    if len(reals) < 2:
        return []
    devs = deviations(reals)
    rng = np.random.default_rng(0)  # the same draws on a rerun
    runs = [r for r in lp.runs if r.ok and not is_replicate(r.role) and r.case_id in lp.vectors]
    ids = sorted({r.case_id for r in runs})

    def draw() -> np.ndarray:
        return float(rng.choice([-1.0, 1.0])) * devs[int(rng.integers(len(devs)))]

    out = []
    for _ in range(n):
        vecs = {cid: lp.vectors[cid] + draw() for cid in ids}
        inc = build_increments(runs, vecs, keys, state.anchor)
        sur = Surrogate(state.anchor, vecs[state.anchor.case_id] - draw(), inc)  # minus: the data's own realisation
        out.append(fit_bounded(_objective(lp, sur, usable, fixed, v_sur), bounds, u_fit.tolist())[0])
    return out


def uncertainties(lp: LoopRun, state: LoopState) -> dict[str, Any]:
    """Per parameter: value, interval (or not identifiable, with its range), the parts behind it
    (module doc) and, in a joint loop, each measurement's share of its Fisher information."""
    specs: list[PSpec] = list(lp.free)
    for e in state.effects:
        specs += lp.effect_specs(lp.effect(e), state.anchor.study)
    keys = [s.key for s in specs if s.role != "output"]
    inc = build_increments(lp.runs, lp.vectors, keys, state.anchor)
    usable = [s for s in specs if s.role == "output" or s.key in inc]
    if not usable:
        return {}
    comp = lp.comp
    y_anchor = lp.vectors[state.anchor.case_id]
    sur = Surrogate(state.anchor, y_anchor, inc)
    fixed = {k: state.params[k] for k in keys if k in state.params}
    slices = [slice(s.offset, s.offset + len(s.meas)) for s in comp.series]
    v_sur, n_loo = loo_variance([(i.xs, i.dys) for i in inc.values()], comp.size, slices)
    f = _objective(lp, sur, usable, fixed, v_sur)
    u = np.array([state.params.get(s.key, param_value(state.anchor.params, s.key, state.anchor.study)) for s in usable])
    bounds = [(s.lo, s.hi) for s in usable]
    u_fit, chi2_min = fit_bounded(f, bounds, u.tolist())
    if f(u) < chi2_min:
        u_fit, chi2_min = u.copy(), f(u)
    dof = comp.size - len(usable)
    scale = birge_factor(chi2_min, dof)
    threshold = DELTA_CHI2_IDENTIFIED * scale
    reals = list(getattr(lp, "realisations", []))
    draws = _seed_bootstrap(lp, state, keys, usable, fixed, v_sur, bounds, u_fit, reals)
    sig_seed = seed_sigma(draws, u_fit)
    tf = t_factor(len(reals)) if sig_seed is not None else 0.0
    parts = {"chi2_min": chi2_min, "dof": dof, "birge_factor": scale, "threshold_delta_chi2": threshold,
             "realisations": len(reals), "seed_refits": len(draws), "t_factor": tf,
             "surrogate_loo_points": n_loo,
             "surrogate_rms_error": float(np.sqrt(np.mean(v_sur))), "model_rms_noise": float(np.sqrt(np.mean(comp.model_var)))}
    out: dict[str, dict[str, Any]] = {}
    for i, s in enumerate(usable):
        grid, vals = profile(f, u_fit, bounds, i)
        dchi = vals - min(float(vals.min()), chi2_min)
        half = float(tf * sig_seed[i]) if sig_seed is not None else None
        out[s.key] = {"value": float(u[i]), "bounds": [s.lo, s.hi], "unit": s.unit, "method": METHOD,
                      **assess(float(u[i]), grid, dchi, threshold, half, (s.lo, s.hi)),
                      "profile": {"values": grid.tolist(), "delta_chi2": dchi.tolist()},
                      "seed_sigma": half, "surrogate_minimum": float(u_fit[i]), "statistics": parts}
        if sig_seed is None:
            out[s.key]["seed_note"] = "no replicates: the realisation scatter's correlation is not sampled"
    if isinstance(comp, JointComparison):
        jc = comp

        def yfun(x: np.ndarray) -> np.ndarray:
            p = dict(fixed)
            p.update({s.key: float(v) for s, v in zip(usable, x)})
            by_eff: dict[str, dict[str, float]] = {}
            for s in usable:
                if s.role == "output":
                    by_eff.setdefault(s.effect or "", {})[s.param or ""] = p[s.key]
            return jc.apply_outputs(sur(p), [(lp.effect(e), v) for e, v in by_eff.items()])

        shares = constraint_shares(jc, yfun, [s.key for s in usable], u, bounds)
        for k, share in shares.items():
            out[k]["constrained_by"] = share
    return out
