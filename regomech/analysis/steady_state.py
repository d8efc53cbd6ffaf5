"""The steady-state window of a driven run, found from its own data (the testbed's steady.json).

The run is cut into ``n_blocks`` equal blocks of time. For each candidate window made of the
last k blocks (k from all of them down to ``min_blocks``), a straight line is fitted to each
drift channel's block means; a channel drifts when |slope| > ``drift_t`` x the slope's standard
error, or when the window's first block lies more than ``drift_t`` x the other blocks' scatter
from their mean (a trend test alone misses a transient confined to the first block). The
steady window is the longest one in which no drift channel drifts. Every channel then has its
mean over the window, a standard error from block averaging (std of block means /
sqrt(blocks)) and the spread (std of the samples). If no window passes, ``steady`` is false,
``no_steady_state`` names the drifting channels and the statistics are over the last
``min_blocks`` blocks.

Plain data in, plain data out: this module knows nothing of the engine or of the testbed.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd


def block_slope(centres_s: np.ndarray, means: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of block means against block-centre time, and its standard error
    (NaN for fewer than 3 blocks)."""
    n = len(means)
    if n < 3 or np.ptp(centres_s) == 0:
        return float("nan"), float("nan")
    A = np.column_stack([centres_s - centres_s.mean(), np.ones(n)])
    coef, *_ = np.linalg.lstsq(A, means, rcond=None)
    resid = means - A @ coef
    s2 = float(resid @ resid) / (n - 2)
    se = math.sqrt(s2 / float(((centres_s - centres_s.mean()) ** 2).sum()))
    return float(coef[0]), se


def block_se(x: np.ndarray, n_blocks: int) -> float:
    """Standard error of the mean of an autocorrelated series by block averaging: the std of
    ``n_blocks`` consecutive equal-count block means over sqrt(n_blocks); NaN for fewer than 2
    samples a block."""
    if len(x) < 2 * n_blocks:
        return float("nan")
    means = np.array([b.mean() for b in np.array_split(np.asarray(x, dtype=float), n_blocks)])
    return float(means.std(ddof=1) / math.sqrt(n_blocks))


def steady_state(drive: pd.DataFrame, n_blocks: int, min_blocks: int, drift_t: float,
                 channels: Sequence[str], drift_channels: Sequence[str]) -> dict[str, Any]:
    """The steady window of ``drive`` (a ``time_s`` column and one column per channel) by the
    drift test on block means (see the module docstring); statistics for every channel."""
    t = drive["time_s"].to_numpy()
    edges = np.linspace(t[0], t[-1] + 1e-12, n_blocks + 1)
    block = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, n_blocks - 1)
    centres = 0.5 * (edges[:-1] + edges[1:])
    means = {c: np.array([drive[c].to_numpy()[block == b].mean() for b in range(n_blocks)]) for c in channels}

    def window_drift(start: int) -> dict[str, dict[str, float]]:
        out: dict[str, dict[str, float]] = {}
        for c in drift_channels:
            m = means[c][start:]
            slope, se = block_slope(centres[start:], m)
            rest = m[1:]
            scatter = float(rest.std(ddof=1)) * math.sqrt(1.0 + 1.0 / len(rest))
            first_z = abs(m[0] - rest.mean()) / scatter if scatter > 0 else 0.0
            drifting = bool((np.isfinite(slope) and se > 0 and abs(slope) > drift_t * se) or first_z > drift_t)
            out[c] = {"slope_per_s": slope, "slope_se_per_s": se, "first_block_z": first_z, "drifts": drifting}
        return out

    chosen: int | None = None
    for start in range(0, n_blocks - min_blocks + 1):  # longest window first
        if not any(d["drifts"] for d in window_drift(start).values()):
            chosen = start
            break
    start = chosen if chosen is not None else n_blocks - min_blocks
    drifts = window_drift(start)
    win = drive[block >= start]
    k = n_blocks - start
    stats: dict[str, Any] = {}
    for c in channels:
        bm = means[c][start:]
        stats[c] = {
            "mean": float(win[c].mean()),
            "se": float(bm.std(ddof=1) / math.sqrt(k)),
            "spread_std": float(win[c].std(ddof=1)),
            "block_means": [float(v) for v in bm],
        }
    drifting = [c for c, d in drifts.items() if d["drifts"]]
    out: dict[str, Any] = {
        "steady": chosen is not None,
        "criterion": (
            f"drive cut into {n_blocks} equal blocks; the steady window is the longest run of final blocks "
            f"(at least {min_blocks}) in which no channel of {list(drift_channels)} has a block-mean slope "
            f"above {drift_t} x its standard error, nor a first block more than {drift_t} x the other blocks' "
            f"scatter from their mean; se = std(block means)/sqrt(blocks)"
        ),
        "window_s": [float(edges[start]), float(edges[-1])],
        "window_blocks": k,
        "drift": drifts,
        "channels": stats,
    }
    if chosen is None:
        out["no_steady_state"] = (
            f"no steady state within the travel: {', '.join(drifting) or 'a channel'} still drift(s) over the last "
            f"{min_blocks} blocks; statistics are over those blocks"
        )
    return out
