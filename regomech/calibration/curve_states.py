"""Scalar states given next to a curve, compared with it in one likelihood (issue #15 item 3).

A sidecar's ``[states]`` (:mod:`regomech.calibration.measured_states`) next to a dig, a triaxial
curve or a slip curve are numbers the same test reports besides its curve: the sinkage under the
load before the spin (wheel, slip curve) and the consolidated void ratio at each confining
pressure (triaxial). Each becomes one more comparison bin after the curve's bins
(:class:`WithStates`):

- measured value and sigma = its declared ``sd``; the model's value from the same run's summary
  (:data:`MODEL_STATES`; a slip curve's from the mean over its point runs);
- model noise: 2 x the variance of the state over the reference and its replicates (the same
  realisations as the curve's; no smoothing, one bin);
- the states enter chi2 and BIC (so the effect search and the intervals see them), and the
  report lists each with model, measured and z = (model - value) / sqrt(sd^2 + model noise);
- they are **not** in the total error, which stays the mean NRMSE over the curve's channels (a
  state has no span to normalise by), so the 30 % error-drop rule is about the curve;
- apparatus (output) effects act on the curve alone: a state is its own reading.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from regomech.calibration.compare import Comparison, _Series
from regomech.calibration.effects import Effect
from regomech.calibration.measured import Measured
from regomech.calibration.measured_states import ScalarState
from regomech.errors import EngineError

__all__ = ["MODEL_STATES", "WithStates", "model_states", "state_label", "STATES_ATTR"]

#: key of the model's state values in a model frame's ``attrs`` (set by compare.model_frame)
STATES_ATTR = "regomech_states"


def state_label(st: ScalarState) -> str:
    """A state's label in bins and reports: its name, with the confining pressure for per-pressure states."""
    return st.name if st.sigma3_Pa is None else f"{st.name}@{st.sigma3_Pa:g}Pa"


def _static_sinkage(summary: Mapping[str, Any], st: ScalarState) -> float:
    if "sinkage_at_spin_start_m" in summary:  # a wheel dig's summary
        return float(summary["sinkage_at_spin_start_m"])
    return float(summary["static_sinkage_m"])  # a slip curve's: the mean over its point runs


def _bed_bulk_density(summary: Mapping[str, Any], st: ScalarState) -> float:
    return float(summary["bed"]["bulk_density_kgm3"])  # the run's filled bed (bed.json), as the model frame passes it


def _consolidated_void_ratio(summary: Mapping[str, Any], st: ScalarState) -> float:
    assert st.sigma3_Pa is not None
    tests = [t for t in summary.get("tests", []) if abs(float(t["sigma3_Pa"]) - st.sigma3_Pa) <= 0.02 * st.sigma3_Pa]
    if not tests:
        raise KeyError(f"no triaxial test at {st.sigma3_Pa:g} Pa")
    return float(tests[0]["consolidated"]["void_ratio"])


#: state name -> the model's value from a run's summary (states compared next to a curve)
MODEL_STATES: dict[str, Callable[[Mapping[str, Any], ScalarState], float]] = {
    "static_sinkage_m": _static_sinkage,
    "bed_bulk_density_kgm3": _bed_bulk_density,
    "consolidated_void_ratio": _consolidated_void_ratio,
}


def model_states(summary: Mapping[str, Any], measured: Measured, case_id: str) -> dict[str, float]:
    """The model's value of each of ``measured``'s states (label -> value); EngineError naming the
    state when the run's summary does not report it."""
    out: dict[str, float] = {}
    for st in measured.states:
        try:
            v = MODEL_STATES[st.name](summary, st)
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise EngineError(f"run {case_id}: its summary does not report the state {state_label(st)} ({err})") from None
        if not math.isfinite(v):
            raise EngineError(f"run {case_id}: the state {state_label(st)} is not finite ({v})")
        out[state_label(st)] = v
    return out


class WithStates(Comparison):
    """A curve's comparison followed by one bin per state (see the module docstring)."""

    def __init__(self, inner: Comparison, measured: Measured) -> None:  # noqa: D107 -- no super(): wraps inner
        self.inner = inner
        self.m = measured
        self.states = list(measured.states)
        self.labels = [state_label(st) for st in self.states]
        n = inner.size
        one = np.array([0])
        self.state_series = [
            _Series(f"state:{lab}", float(st.sigma3_Pa or 0.0), one, one, np.array([1]), np.array([0.0]),
                    np.array([st.value]), np.array([st.sigma]), st.sigma, n + i)
            for i, (st, lab) in enumerate(zip(self.states, self.labels))
        ]
        self.series = [*inner.series, *self.state_series]
        self.size = n + len(self.states)
        self.meas = np.concatenate([inner.meas, [st.value for st in self.states]])
        self.sigma2 = np.concatenate([inner.sigma2, [st.sigma**2 for st in self.states]])
        self.state_var = np.zeros(len(self.states))
        self.model_var = np.concatenate([inner.model_var, self.state_var])
        self.levels = list(inner.levels)  # the curve's bins come first: its series' levels keep their offsets
        self.model_noise = inner.model_noise

    @property
    def n_curve(self) -> int:
        return self.inner.size

    def _sync(self) -> None:
        self.model_var = np.concatenate([self.inner.model_var, self.state_var])
        self.levels = list(self.inner.levels)
        self.model_noise = {**self.inner.model_noise,
                            "states": {lab: math.sqrt(float(v)) for lab, v in zip(self.labels, self.state_var)}}

    # -- model vectors
    def bins_of(self, frame: pd.DataFrame) -> np.ndarray:
        values = frame.attrs.get(STATES_ATTR)
        if values is None or any(lab not in values for lab in self.labels):
            raise EngineError(f"model output has no value of the state(s) {', '.join(self.labels)}")
        return np.concatenate([self.inner.bins_of(frame), [values[lab] for lab in self.labels]])

    def to_frame(self, y: np.ndarray) -> pd.DataFrame:
        return self.inner.to_frame(y[:self.n_curve])

    def from_frame(self, frame: pd.DataFrame) -> np.ndarray:
        raise NotImplementedError("a curve with states goes through apply_outputs, which keeps the states")

    def apply_outputs(self, y: np.ndarray, outputs: Sequence[tuple[Effect, dict[str, float]]]) -> np.ndarray:
        return np.concatenate([self.inner.apply_outputs(y[:self.n_curve], outputs), y[self.n_curve:]])

    # -- errors
    def errors(self, y: np.ndarray) -> dict[str, Any]:
        out = self.inner.errors(y[:self.n_curve])
        sd = np.sqrt(self.sigma2[self.n_curve:] + self.state_var)
        out["states"] = [
            {"state": lab, "measured": float(st.value), "model": float(m), "sigma": float(s), "z": float((m - st.value) / s)}
            for lab, st, m, s in zip(self.labels, self.states, y[self.n_curve:], sd)
        ]
        return out

    def set_run_noise(self, frame: pd.DataFrame) -> None:
        self.inner.set_run_noise(frame)
        self._sync()

    def set_model_noise(self, y_ref: np.ndarray, *y_reps: np.ndarray) -> None:
        n = self.n_curve
        self.inner.set_model_noise(y_ref[:n], *[y[:n] for y in y_reps])
        if y_reps:
            arr = np.vstack([y_ref[n:], *[y[n:] for y in y_reps]])
            self.state_var = 2.0 * np.var(arr, axis=0, ddof=1)
        self._sync()
