"""A measurement that is only scalar states: a published number, not a curve (issue #16 item 6).

A sidecar without ``data`` is a measurement of its ``[states]`` alone (triaxial only, for now):
Knuth et al. (2012) publish a peak friction angle of their cored specimens (37-38 deg) and a
bulk density, not the stress-strain curves, so the data is::

    kind = "triaxial"
    study = "../triaxial_core.toml"
    [states]
    friction_angle_peak_deg = { value = 37.5, sd = 0.5 }

Each state is one "bin" of the loop's comparison (:class:`StateComparison`): measured value,
sigma = its ``sd``, the model's value read from the run's summary (:data:`MODEL_VALUES`), the
model noise from the replicate run (bed seed + 1) as for curves. chi2, BIC, the surrogate fit
and the profile identifiability are the loop's. With fewer numbers than free parameters the
parameters are not jointly identifiable: :func:`ridge` gives the band of parameter pairs the
numbers allow (chi2 <= 1 on the surrogate), reported instead of a small +- on each.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from regomech.calibration.compare import Comparison, _Series
from regomech.calibration.measured_states import STATES, parse_states
from regomech.errors import ConfigError, EngineError

if TYPE_CHECKING:
    from regomech.calibration.evaluator import RunOutput
    from regomech.calibration.loop import LoopRun, LoopState
    from regomech.calibration.measured import Measured, Sidecar
    from regomech.calibration.priors import Priors

__all__ = ["STATES_ONLY_KINDS", "MODEL_VALUES", "states_only_measured", "StateComparison", "states_frame",
           "model_value", "ridge", "ridge_into", "ridge_markdown", "RIDGE_POINTS"]

#: measurement kinds that may be states alone (no curve file)
STATES_ONLY_KINDS = ("triaxial",)
RIDGE_POINTS = 41  # grid per parameter of the ridge's band


def _core_density(summary: Mapping[str, Any], bed: Mapping[str, Any]) -> float:
    core = summary.get("core")
    if not isinstance(core, Mapping) or "core_bulk_density_kgm3" not in core:
        raise EngineError("bulk_density_kgm3: the model's specimen is not a core (triaxial.specimen = \"core\"), so it has "
                          "no bulk density of the bed it came from; compare a poured cell's strength only")
    return float(core["core_bulk_density_kgm3"])


#: state name -> the model's value from a run's summary and bed record (states a states-only measurement compares)
MODEL_VALUES: dict[str, Callable[[Mapping[str, Any], Mapping[str, Any]], float]] = {
    "friction_angle_peak_deg": lambda s, b: float(s["friction_angle_peak_deg"]),
    "friction_angle_critical_deg": lambda s, b: float(s["friction_angle_critical_deg"]),
    "bulk_density_kgm3": _core_density,
}


def states_only_measured(sp: Path, side: Sidecar, priors: Priors) -> Measured:
    """The :class:`~regomech.calibration.measured.Measured` of a sidecar without ``data``: one row, one
    column per state (its value), channels = the states; ConfigError naming the field."""
    from regomech.calibration.measured import Measured, _study_path

    if side.kind not in STATES_ONLY_KINDS:
        raise ConfigError(f"{sp}: data: a {side.kind} measurement needs a data file (only "
                          f"{', '.join(STATES_ONLY_KINDS)} measurements may be [states] alone)")
    if not side.states:
        raise ConfigError(f"{sp}: no data = \"...\" and no [states]: a measurement needs a data file, or [states] "
                          f"alone (e.g. friction_angle_peak_deg = {{ value = 37.5, sd = 0.5 }})")
    if side.noise:
        raise ConfigError(f"{sp}: noise.{next(iter(side.noise))}: a measurement of [states] alone has no channel; "
                          "give each state's sd in [states]")
    declared = (side.conditions.get("triaxial") or {}).get("confining_pressures_Pa") or []
    states = parse_states(str(sp), side.states, side.kind, [float(g) for g in declared])
    for st in states:
        if st.name not in MODEL_VALUES:
            raise ConfigError(f"{sp}: states.{st.name}: not comparable without curves (a measurement of [states] alone "
                              f"may give {', '.join(MODEL_VALUES)})")
    names = tuple(st.name for st in states)
    for c in side.compare.channels or ():
        if c not in names:
            raise ConfigError(f"{sp}: compare.channels names {c!r}, which is none of the [states] ({', '.join(names)})")
    frame = pd.DataFrame({"axial_strain": [0.0], **{st.name: [st.value] for st in states}})
    return Measured(
        kind=side.kind, name=side.name or sp.stem, description=side.description, sidecar_path=sp.resolve(),
        data_path=sp.resolve(), frame=frame, lines=np.array([0], dtype=np.int64), conditions=side.conditions,
        noise={st.name: st.sigma for st in states},
        noise_source={st.name: f"declared sd in [states] ({STATES[st.name][3]} of the model)" for st in states},
        free=dict(side.free), channels=tuple(side.compare.channels or names), compare=side.compare,
        effects=side.effects, states=states, study_path=_study_path(sp, side.study), priors=priors, states_only=True,
    )


def model_value(name: str, run: RunOutput) -> float:
    """The model's value of state ``name`` in ``run``; EngineError when the run does not report it."""
    try:
        v = MODEL_VALUES[name](run.summary, run.bed)
    except (KeyError, TypeError, ValueError) as err:
        raise EngineError(f"run {run.case_id}: its summary has no {STATES[name][3]} ({err})") from None
    if not math.isfinite(v):
        raise EngineError(f"run {run.case_id}: {name} is not finite ({v})")
    return v


def states_frame(run: RunOutput, measured: Measured) -> pd.DataFrame:
    """The model's output on a states-only measurement's axes: one row (group 0, x 0), a column per state."""
    return pd.DataFrame({"group": [0.0], "x": [0.0], **{c: [model_value(c, run)] for c in measured.channels}})


class StateComparison(Comparison):
    """Each compared state is one bin: value, sigma = its sd; the error is |model - value| / sd."""

    def __init__(self, measured: Measured) -> None:
        self.m = measured
        self.series = self._build_series(measured)
        self.size = len(self.series)
        self.meas = np.array([s.meas[0] for s in self.series])
        self.sigma2 = np.array([s.sigma[0] ** 2 for s in self.series])
        self.model_var = np.zeros(self.size)
        self.levels = []  # one bin per state: no series level
        self.model_noise = {"method": "none (no replicate run)", "per_channel": {}}

    def _build_series(self, measured: Measured) -> list[_Series]:
        by_name = {st.name: st for st in measured.states}
        one = np.array([0])
        return [_Series(c, 0.0, one, one, np.array([1]), np.array([0.0]), np.array([by_name[c].value]),
                        np.array([by_name[c].sigma]), by_name[c].sigma, i) for i, c in enumerate(measured.channels)]

    def bins_of(self, frame: pd.DataFrame) -> np.ndarray:
        """The model's value of each compared state (``frame`` from :func:`states_frame`)."""
        missing = [s.channel for s in self.series if s.channel not in frame.columns]
        if missing or len(frame) != 1:
            raise EngineError(f"model output has no {', '.join(missing) or 'single row of states'}")
        return np.array([float(frame[s.channel].iloc[0]) for s in self.series])

    def to_frame(self, y: np.ndarray) -> pd.DataFrame:
        return pd.DataFrame({"group": [0.0], "x": [0.0], "bin": [0], **{s.channel: [y[s.offset]] for s in self.series}})

    def from_frame(self, frame: pd.DataFrame) -> np.ndarray:
        return self.bins_of(frame)


def ridge(lp: LoopRun, state: LoopState) -> dict[str, Any] | None:
    """With fewer compared numbers than free parameters (two free): the band of parameter pairs the
    numbers allow, chi2 <= 1 on the loop's surrogate (variance = sd^2 + model noise^2), as the
    range of the second parameter at each value of the first. None when it does not apply."""
    from regomech.calibration.surrogate import Surrogate, build_increments

    if not getattr(lp.m, "states_only", False) or len(lp.free) != 2 or lp.comp.size >= len(lp.free):
        return None
    keys = [s.key for s in lp.free]
    inc = build_increments(lp.runs, lp.vectors, keys, state.anchor)
    if any(k not in inc for k in keys):
        return {"identifiable": False, "note": "not jointly identifiable; the design runs to map the band did not all finish"}
    sur = Surrogate(state.anchor, lp.vectors[state.anchor.case_id], inc)
    (a, b) = lp.free
    ga, gb = np.linspace(a.lo, a.hi, RIDGE_POINTS), np.linspace(b.lo, b.hi, RIDGE_POINTS)
    rows = []
    for va in ga:
        ys = [sur({**state.params, a.key: float(va), b.key: float(vb)}) for vb in gb]
        chi = np.array([lp.comp.chi2(y) + lp.penalty({**state.params, a.key: float(va), b.key: float(vb)})
                        for y, vb in zip(ys, gb)])
        ok = np.flatnonzero(chi <= 1.0)
        row: dict[str, Any] = {a.key: float(va)}
        if len(ok):
            best = int(ok[np.argmin(chi[ok])])
            row.update({"lo": float(gb[ok[0]]), "best": float(gb[best]), "hi": float(gb[ok[-1]]),
                        "model": {c: float(ys[best][i]) for i, c in enumerate(lp.m.channels)}})
        rows.append(row)
    inside = [r for r in rows if "lo" in r]
    sd = np.sqrt(lp.comp.sigma2 + lp.comp.model_var)
    return {
        "identifiable": False,
        "note": (f"not jointly identifiable: {lp.comp.size} measured number(s), {len(lp.free)} free parameters; the data "
                 f"allow a band of ({a.key}, {b.key}) pairs, not a point"),
        "parameters": keys, "criterion": "chi2 <= 1 on the surrogate (sigma^2 = sd^2 + model noise^2)",
        "sigma": {c: float(v) for c, v in zip(lp.m.channels, sd)},
        "band": rows,
        f"{a.key}_range": [inside[0][a.key], inside[-1][a.key]] if inside else None,
        f"{b.key}_range": [min(r["lo"] for r in inside), max(r["hi"] for r in inside)] if inside else None,
    }


def ridge_into(lp: LoopRun, state: LoopState, free: dict[str, dict[str, Any]]) -> dict[str, Any] | None:
    """:func:`ridge`, and each free parameter on it marked not identifiable (its range, no sigma)."""
    r = ridge(lp, state)
    if r is not None:
        for k, v in free.items():
            rng = r.get(f"{k}_range") or v["bounds"]
            v.update({"identifiable": False, "sigma": None, "range": list(rng), "note": r["note"]})
    return r


def ridge_markdown(r: Mapping[str, Any] | None) -> list[str]:
    """The ridge as report lines (none when there is none)."""
    if not r or "band" not in r:
        return [] if not r else ["", f"**Ridge.** {r['note']}"]
    a, b = r["parameters"]
    lines = ["", f"**Ridge.** {r['note']} ({r['criterion']}; sigma " + ", ".join(f"{c} {v:.3g}" for c, v in r["sigma"].items())
             + ").", "", f"| {a} | {b} low | {b} best | {b} high |", "|---:|---:|---:|---:|"]
    step = max(1, len(r["band"]) // 10)
    for row in r["band"][::step]:
        if "lo" in row:
            lines.append(f"| {row[a]:.4g} | {row['lo']:.4g} | {row['best']:.4g} | {row['hi']:.4g} |")
        else:
            lines.append(f"| {row[a]:.4g} | none | none | none |")
    return lines
