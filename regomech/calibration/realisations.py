"""The model's realisation scatter: replicate runs with other bed seeds, and what they say per bin.

DEM reproduces the statistics of a test, not its grain-by-grain realisation, and a real soil (or a
dataset poured on another bed) is one more realisation. The loop therefore runs its reference
``N`` more times at bed seeds ``seed + 1 .. seed + N`` (``--replicates N``, default
:data:`DEFAULT_REPLICATES`): ``N + 1`` realisations of one model. From them:

- each bin's **model variance** (:func:`realisation_variance`): ``2 s^2``, ``s^2`` the bins' sample
  variance (ddof 1) over the realisations, doubled because a residual is the difference of two
  realisations (the model's and the data's); smoothed by a running mean over
  :data:`SMOOTH_BINS` bins of its series (``s^2`` from a handful of runs scatters from bin to bin)
  and floored at :data:`VAR_FLOOR_FRACTION` of the series' mean (a bin where the few runs happen to
  agree is not exact). With one replicate this is the old estimate, the replicate's squared
  difference, only smoothed per bin instead of averaged over the series.
- the **deviations** ``(y_i - mean) sqrt(R / (R - 1))`` (:func:`deviations`, variance ``s^2``):
  draws of one run's realisation error with its correlation across bins (a denser bed raises the
  torque over the whole dig), which per-bin variances cannot carry; the seed bootstrap of
  :mod:`regomech.calibration.uncertainty` gives the data, the anchor and every design run one each.
- the surrogate's own error (:func:`loo_variance`): leave-one-out residuals of each increment at
  its interior design levels.

**A series' common level is one error, not one per bin.** Two realisations differ mostly by a shift
of the whole curve (a denser pour raises the whole torque of a dig), and independent per-bin
variances would count that one shift once per bin, so that any constant offset -- a rig torque, or
an effect that moves a channel's mean -- gets ``n`` bins' worth of evidence from one number
(:func:`level_split`). The model noise is therefore a covariance per series (channel and group),
``C = diag(noise^2 + s_struct^2) + s_level^2 1 1^T``: ``s_level^2`` is 2 x the variance (ddof 1) of
the realisations' series means, ``s_struct^2`` the per-bin variance of what is left (smoothed and
floored as above). chi2 is ``r^T C^-1 r`` (:func:`level_quad`, Sherman-Morrison per series): a
level residual ``L`` over ``n`` bins of variance ``v`` counts ``L^2 / (s_level^2 + v / n)``, not
``n L^2 / (v + s_level^2)``. With one replicate ``s_level^2`` rests on one difference.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the loop calls set_up_model_noise; it only sets the loop's comparison
    from regomech.calibration.evaluator import RunOutput
    from regomech.calibration.loop import LoopRun

__all__ = ["DEFAULT_REPLICATES", "SMOOTH_BINS", "VAR_FLOOR_FRACTION", "replicate_role", "replicate_index",
           "is_replicate", "realisation_variance", "pair_differences", "deviations", "loo_residuals", "loo_variance",
           "smooth_per_series", "set_up_model_noise", "NO_REPLICATES", "Level", "level_split", "level_solve",
           "level_quad"]

#: replicate runs of the reference with other bed seeds (N + 1 realisations in all)
DEFAULT_REPLICATES = 3
#: running-mean width (bins) of the per-bin variances within a series
SMOOTH_BINS = 5
#: a bin's variance is at least this fraction of its series' mean
VAR_FLOOR_FRACTION = 0.25
REPLICATE = "replicate"
#: what the loop says (comparison, report) when its design has no replicate
NO_REPLICATES = ("not measured: the design has 0 replicates, so the model's realisation scatter is unknown; chi2 and "
                 "BIC use the measurement noise alone (delta BIC is overstated) and the intervals have no seed part")


def replicate_role(k: int, effect: str = "") -> str:
    """The role of replicate ``k`` (1-based; bed seed + k): ``replicate``, ``replicate-2``, ...; made for
    an effect's point (:mod:`regomech.calibration.contention`): ``replicate-2:crust``."""
    if k < 1:
        raise ValueError(f"replicate index must be >= 1, got {k}")
    base = REPLICATE if k == 1 else f"{REPLICATE}-{k}"
    return f"{base}:{effect}" if effect else base


def replicate_index(role: str) -> int:
    """``k`` of a replicate role (its bed seed offset); 0 for any other role."""
    role = role.split(":", 1)[0]
    if role == REPLICATE:
        return 1
    head, sep, tail = role.partition("-")
    return int(tail) if head == REPLICATE and sep and tail.isdigit() else 0


def is_replicate(role: str) -> bool:
    """True for a replicate run (kept out of the surrogate and the scoring)."""
    return replicate_index(role) > 0


def smooth_per_series(v: np.ndarray, slices: Iterable[slice], window: int = SMOOTH_BINS,
                      floor_fraction: float = VAR_FLOOR_FRACTION) -> np.ndarray:
    """``v`` smoothed by a running mean of ``window`` bins within each series (edges: the bins
    there are), and floored at ``floor_fraction`` of the series' mean."""
    out = np.array(v, dtype=float)
    half = max(0, int(window) // 2)
    for sl in slices:
        part = out[sl]
        if part.size == 0:
            continue
        c = np.concatenate([[0.0], np.cumsum(part)])
        idx = np.arange(part.size)
        lo, hi = np.maximum(0, idx - half), np.minimum(part.size, idx + half + 1)
        sm = (c[hi] - c[lo]) / (hi - lo)
        out[sl] = np.maximum(sm, floor_fraction * float(np.mean(part)))
    return out


def realisation_variance(ys: Sequence[np.ndarray], slices: Iterable[slice], window: int = SMOOTH_BINS,
                         floor_fraction: float = VAR_FLOOR_FRACTION) -> np.ndarray:
    """Per bin: 2 x the sample variance (ddof 1) of the realisations ``ys`` (two or more bin
    vectors of one model at other bed seeds), smoothed within each series (:func:`smooth_per_series`)."""
    if len(ys) < 2:
        raise ValueError(f"a realisation variance needs two realisations at least, got {len(ys)}")
    arr = np.vstack([np.asarray(y, dtype=float) for y in ys])
    return smooth_per_series(2.0 * np.var(arr, axis=0, ddof=1), slices, window, floor_fraction)


#: one series' common level: its bins ``start:stop`` share an error of this variance
Level = tuple[int, int, float]


def level_split(ys: Sequence[np.ndarray], slices: Iterable[slice], window: int = SMOOTH_BINS,
                floor_fraction: float = VAR_FLOOR_FRACTION) -> tuple[np.ndarray, list[Level]]:
    """The realisations' scatter split per series into a common level and the rest (module doc):
    the per-bin variance of the rest (:func:`realisation_variance` of each realisation minus its
    series mean) and, per series, ``(start, stop, 2 x the variance (ddof 1) of the series means)``."""
    if len(ys) < 2:
        raise ValueError(f"a realisation variance needs two realisations at least, got {len(ys)}")
    arr = np.vstack([np.asarray(y, dtype=float) for y in ys])
    sl = [s for s in slices if s.stop > s.start]
    rest = arr.copy()
    levels: list[Level] = []
    for s in sl:
        means = arr[:, s].mean(axis=1)
        rest[:, s] -= means[:, None]
        if s.stop - s.start > 1:  # a one-bin series has no level apart from its bin
            levels.append((int(s.start), int(s.stop), float(2.0 * np.var(means, ddof=1))))
        else:
            rest[:, s] = arr[:, s]
    return realisation_variance(list(rest), sl, window, floor_fraction), levels


def level_solve(v: np.ndarray, diag: np.ndarray, levels: Sequence[Level]) -> np.ndarray:
    """``C^-1 v`` for ``C = diag(diag) + sum over levels of var 1 1^T`` on their bins (disjoint blocks)."""
    out = np.asarray(v, dtype=float) / diag
    for a, b, var in levels:
        if var <= 0:
            continue
        w = 1.0 / diag[a:b]
        out[a:b] -= w * (var * float(np.sum(out[a:b])) / (1.0 + var * float(np.sum(w))))
    return out


def level_quad(r: np.ndarray, diag: np.ndarray, levels: Sequence[Level]) -> float:
    """``r^T C^-1 r`` (:func:`level_solve`): the chi2 of a residual with each series' common level."""
    r = np.asarray(r, dtype=float)
    return float(r @ level_solve(r, diag, levels))


def pair_differences(ys: Sequence[np.ndarray]) -> list[np.ndarray]:
    """``y_i - y_j`` for every pair i < j of the realisations: draws of the model-minus-data
    realisation error, correlated across bins as the runs are."""
    return [np.asarray(ys[i], dtype=float) - np.asarray(ys[j], dtype=float)
            for i in range(len(ys)) for j in range(i + 1, len(ys))]


def deviations(ys: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Each realisation's deviation from their mean, scaled by sqrt(R / (R - 1)) so that each has the
    variance of one realisation's error (``s^2``, ddof 1); correlated across bins as the runs are."""
    if len(ys) < 2:
        raise ValueError(f"deviations need two realisations at least, got {len(ys)}")
    arr = np.vstack([np.asarray(y, dtype=float) for y in ys])
    scale = np.sqrt(len(ys) / (len(ys) - 1.0))
    return [scale * (row - arr.mean(axis=0)) for row in arr]


def loo_residuals(xs: np.ndarray, dys: np.ndarray) -> list[np.ndarray]:
    """Leave-one-out residuals of a polynomial increment (degree <= 2, as the surrogate's) at its
    interior levels: the level left out, predicted by the fit through the others, minus its runs'
    mean. End levels are skipped (that would be an extrapolation); fewer than 3 levels: none."""
    xs = np.asarray(xs, dtype=float)
    dys = np.asarray(dys, dtype=float)
    out: list[np.ndarray] = []
    if len(xs) < 3:
        return out
    x0, sx = float(np.mean(xs)), float(np.ptp(xs)) or 1.0
    for i in range(1, len(xs) - 1):
        keep = np.arange(len(xs)) != i
        deg = min(2, int(keep.sum()) - 1)
        coef = np.polyfit((xs[keep] - x0) / sx, dys[keep], deg)
        u = (xs[i] - x0) / sx
        pred = (u ** np.arange(deg, -1, -1)) @ coef
        out.append(pred - dys[i])
    return out


def loo_variance(levels: Iterable[tuple[np.ndarray, np.ndarray]], size: int, slices: Iterable[slice],
                 window: int = SMOOTH_BINS) -> tuple[np.ndarray, int]:
    """The surrogate's own error variance per bin: summed over its increments ``(xs, dys)`` (the
    surrogate is additive), the mean square leave-one-out residual at the interior levels
    (:func:`loo_residuals`), smoothed within each series (no floor). Returns it and the number of
    leave-one-out points behind it (0: no increment had an interior level; variance zero)."""
    total = np.zeros(size)
    n = 0
    sl = list(slices)
    for xs, dys in levels:
        res = loo_residuals(xs, dys)
        if res:
            total += np.mean(np.vstack(res) ** 2, axis=0)
            n += len(res)
    return (smooth_per_series(total, sl, window, 0.0) if n else total), n


def set_up_model_noise(lp: LoopRun, outs: Sequence[RunOutput], reference: RunOutput) -> None:
    """After the first batch: the loop's realisations (the reference and its replicates that came
    back) and the comparison's model noise from them; with 0 replicates it says the noise is not measured."""
    if not lp.n_replicates:
        if lp.model_noise:
            lp.comp.model_noise = {"method": NO_REPLICATES, "per_channel": {}}
        return
    reps = [o for o in outs if is_replicate(o.role)]
    lp.realisations = [lp.vectors[o.case_id] for o in [reference, *reps] if o.ok and o.case_id in lp.vectors]
    if len(lp.realisations) > 1:
        lp.comp.set_model_noise(*lp.realisations)
    else:
        lp.comp.model_noise = {"method": f"replicates failed ({'; '.join(o.reason for o in reps)}); model "
                                         "noise 0", "per_channel": {}}
