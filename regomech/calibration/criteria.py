"""Thresholds of the loop's decisions, the parameter grid, and the score of a model state."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from regomech.calibration.evaluator import RunOutput


# ---------------------------------------------------------------- thresholds and design
DELTA_BIC_MAX = -10.0  # an effect must lower BIC by more than 10 ("very strong" evidence, Kass & Raftery 1995)
MIN_ERROR_DROP = 0.30  # ... and lower the total error by at least 30 % (DEM realisations differ by ~10-20 %)
#: two significant candidates whose BIC differ by less than this are confounded: neither is added
#: (6 = "strong" evidence, Kass & Raftery 1995; see regomech.calibration.attribution)
CONFOUND_MARGIN_BIC = 6.0
#: a candidate's change whose structured part (a channel's constant level removed) sums to less than this
#: chi2 (one sigma) has no shape of its own: its signature verdict is "level only" (regomech.calibration.signature)
SIGNATURE_FLAT_CHI2 = 1.0
SCREEN_FACTOR = 0.5  # round >= 2: confirm a candidate when the surrogate predicts half the required gains
GRID_STEPS = 200  # parameter values are snapped to 1/200 of their range (runs then repeat exactly)
MAX_ROUNDS = 3
LOOP_DIR = "loop"


# ---------------------------------------------------------------- small helpers
def snap_to_grid(v: float, lo: float, hi: float) -> float:
    step = (hi - lo) / GRID_STEPS
    k = round((float(v) - lo) / step)
    return float(f"{min(hi, max(lo, lo + k * step)):.6g}")


def same_value(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-9 * (1.0 + abs(a) + abs(b))


def fmt_value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


# ---------------------------------------------------------------- scores
@dataclass
class Score:
    run: RunOutput
    chi2: float
    k: int
    n: int
    errors: dict[str, Any]
    outputs: dict[str, dict[str, float]]  # fitted output-effect parameters, per effect
    y: np.ndarray

    @property
    def bic(self) -> float:
        return self.chi2 + self.k * math.log(self.n)

    @property
    def aic(self) -> float:
        return self.chi2 + 2 * self.k

    @property
    def total(self) -> float:
        return float(self.errors["total"])


