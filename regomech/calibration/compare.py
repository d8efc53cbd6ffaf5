"""Aligning model output with a measurement, and comparing them: binned errors, noise and likelihood."""
from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from regomech.study.models import Study
from regomech.calibration.effects import Effect
from regomech.errors import ConfigError, EngineError
from regomech.calibration.measured import Measured
from regomech.util import get_dotted
from regomech.calibration.evaluator import RunOutput
from regomech.calibration.realisations import (SMOOTH_BINS, VAR_FLOOR_FRACTION, Level, level_quad, level_solve,
                                               level_split)


# ---------------------------------------------------------------- aligning model output
def model_frame(run: RunOutput, measured: Measured) -> pd.DataFrame:
    """The model's output of ``run`` on the measurement's axes: columns ``group``, ``x`` and the
    channels (wheel: time on the data's clock, dig phase only; triaxial: strain, per sigma3; slip
    curve: one row per point, ``row`` its measured row, with each channel's steady ``_se``)."""
    if run.raw is None:
        raise EngineError(f"run {run.case_id} has no output")
    if measured.states_only:  # a published number: the run's summary, not its curves
        from regomech.calibration.states_only import states_frame

        return states_frame(run, measured)
    align = MODEL_FRAMES.get(measured.kind)
    if align is None:
        raise ConfigError(f"no model output alignment for a {measured.kind!r} measurement")
    frame = align(run, run.raw, measured)
    if measured.states:  # states next to the curve: the same run's values (regomech.calibration.curve_states)
        from regomech.calibration.curve_states import STATES_ATTR, model_states

        frame.attrs[STATES_ATTR] = model_states({**run.summary, "bed": run.bed}, measured, run.case_id)
    return frame


def _wheel_frame(run: RunOutput, raw: pd.DataFrame, measured: Measured) -> pd.DataFrame:
    dt = float(run.summary.get("dt_s") or Study.model_validate(run.study).dt_s())
    settle_s = float(get_dotted(run.study, "wheel.settle_s", 0.0))
    t_spin = int(round(settle_s / dt)) * dt
    ts = raw.sort_values("time_s")
    sink = ts["sinkage_m"].to_numpy(dtype=float)
    if measured.sinkage_zero == "spin_start":
        sink = sink - float(np.interp(t_spin, ts["time_s"].to_numpy(), sink))
    out = pd.DataFrame({
        "group": 0.0,
        "x": ts["time_s"].to_numpy(dtype=float) - t_spin + measured.spin_start_s,
        "torque_Nm": ts["torque_Nm"].to_numpy(dtype=float),
        "sinkage_m": sink,
        "force_z_N": ts["force_z_N"].to_numpy(dtype=float),
    })
    phase = ts["phase"].astype(str).to_numpy()
    return out[phase == "dig"].reset_index(drop=True)


def _triaxial_frame(run: RunOutput, raw: pd.DataFrame, measured: Measured) -> pd.DataFrame:
    groups = np.array(measured.groups)
    rows = []
    for s3, g in raw.groupby("sigma3_Pa"):
        j = int(np.argmin(np.abs(groups - s3)))
        if abs(groups[j] - s3) > 0.02 * groups[j]:
            continue
        g = g.sort_values("axial_strain")
        part = pd.DataFrame({"group": groups[j], "x": g["axial_strain"].to_numpy(dtype=float)})
        for c in ("deviator_stress_Pa", "volumetric_strain"):
            if c in g.columns:
                part[c] = g[c].to_numpy(dtype=float)
        rows.append(part)
    if not rows:
        raise EngineError(f"run {run.case_id}: no triaxial test matches the measured confining pressures {list(groups)}")
    return pd.concat(rows, ignore_index=True)


def _points_frame(run: RunOutput, raw: pd.DataFrame, measured: Measured) -> pd.DataFrame:
    return raw.copy()  # combined from the points' steady.json on the measured axes (regomech.calibration.points)


#: per measurement kind: the model's output on the measurement's axes
MODEL_FRAMES: dict[str, Callable[[RunOutput, pd.DataFrame, Measured], pd.DataFrame]] = {
    "wheel": _wheel_frame, "triaxial": _triaxial_frame, "slip_curve": _points_frame,
}


# ---------------------------------------------------------------- comparison
def _strain_window(m: Measured, group: float) -> tuple[np.ndarray, float, float, float]:
    """Triaxial: the rows of one confining pressure, over their strain range."""
    rows = np.flatnonzero(m.frame["sigma3_Pa"].to_numpy() == group)
    x = m.frame[m.x_column].to_numpy()[rows]
    return rows, float(x.min()), float(x.max()), m.compare.bin_strain


def _time_window(m: Measured, group: float) -> tuple[np.ndarray, float, float, float]:
    """Wheel: the rows from the spin start to the end (or compare.t_max_s)."""
    t = m.frame[m.x_column].to_numpy()
    t1 = float(t[-1]) if m.compare.t_max_s is None else min(float(t[-1]), m.compare.t_max_s)
    return np.flatnonzero((t >= m.spin_start_s) & (t <= t1)), m.spin_start_s, t1, m.compare.bin_s


#: per binned kind: the measured rows, axis range and bin width of one group
BIN_WINDOWS: dict[str, Callable[[Measured, float], tuple[np.ndarray, float, float, float]]] = {
    "wheel": _time_window, "triaxial": _strain_window,
}


@dataclass
class _Series:
    channel: str
    group: float
    sel: np.ndarray  # measured rows in the window (indices into the frame)
    bin_of: np.ndarray  # bin of each selected row
    counts: np.ndarray
    centres: np.ndarray
    meas: np.ndarray  # measured bin means
    sigma: np.ndarray  # measurement noise of each bin mean
    scale: float  # normalisation of this series' RMSE
    offset: int  # position in the bin vector


@dataclass(frozen=True)
class _FrameLayout:
    """The rows of :meth:`Comparison.to_frame`: its fixed columns and each series' row range."""

    n_rows: int
    columns: dict[str, np.ndarray]  # group, x, bin
    channels: list[str]
    rows: dict[tuple[float, str], tuple[int, int]]


class Comparison:
    """Bins of a measurement, and the errors of any model output against them (see module doc)."""

    def __init__(self, measured: Measured) -> None:
        self.m = measured
        self.series: list[_Series] = self._build_series(measured)
        self.size = sum(len(x.meas) for x in self.series)
        if self.size < 3:
            raise ConfigError(f"{measured.data_path}: fewer than 3 comparison bins; use smaller compare bins or more data")
        self.meas = np.concatenate([s.meas for s in self.series])
        self.sigma2 = np.concatenate([s.sigma**2 for s in self.series])
        self.model_var = np.zeros(self.size)
        #: each series' common level (start, stop, variance): the model noise's correlated part
        self.levels: list[Level] = []
        self.model_noise: dict[str, Any] = {"method": "none (no replicate run)", "per_channel": {}}

    def _build_series(self, measured: Measured) -> list[_Series]:
        """Binned series of a time or strain axis, one per (group, channel)."""
        df = measured.frame
        xcol = measured.x_column
        series: list[_Series] = []
        offset = 0
        window = BIN_WINDOWS.get(measured.kind)
        if window is None:
            raise ConfigError(f"no binned comparison for a {measured.kind!r} measurement")
        for group in measured.groups:
            rows, x0, x1, width = window(measured, group)
            x = df[xcol].to_numpy()[rows]
            n_full = int(math.floor((x1 - x0) / width + 1e-9))
            extra = (x1 - x0) - n_full * width
            n_bins = max(1, n_full + (1 if extra >= 0.5 * width else 0))
            b = np.floor((x - x0) / width + 1e-12).astype(int)
            b = np.where(b == n_full, min(n_full, n_bins - 1), b)
            keep = (b >= 0) & (b < n_bins)
            rows, x, b = rows[keep], x[keep], b[keep]
            counts = np.bincount(b, minlength=n_bins)
            good = np.flatnonzero(counts >= 2)
            remap = -np.ones(n_bins, dtype=int)
            remap[good] = np.arange(len(good))
            keep = remap[b] >= 0
            rows, x, b = rows[keep], x[keep], remap[b[keep]]
            counts = np.bincount(b, minlength=len(good))
            centres = np.bincount(b, weights=x, minlength=len(good)) / counts
            for c in measured.channels:
                v = df[c].to_numpy()[rows]
                meas = np.bincount(b, weights=v, minlength=len(good)) / counts
                sig = measured.noise[c] / np.sqrt(counts)
                lo, hi = np.percentile(v, [1, 99]) if len(v) else (0.0, 0.0)
                span = float(hi - lo)
                if not span > 0:
                    span = float(np.max(np.abs(v))) if len(v) and np.max(np.abs(v)) > 0 else 1.0
                series.append(_Series(c, float(group), rows, b, counts, centres, meas, sig, span, offset))
                offset += len(good)
        return series

    # -- model vectors
    def bins_of(self, frame: pd.DataFrame) -> np.ndarray:
        """Model bin means (the model interpolated onto the measured samples, then binned)."""
        xcol = self.m.x_column
        x_all = self.m.frame[xcol].to_numpy()
        y = np.empty(self.size)
        for s in self.series:
            part = frame[frame["group"] == s.group] if "group" in frame.columns else frame
            if len(part) < 2 or s.channel not in part.columns:
                raise EngineError(f"model output has no {s.channel} for group {s.group:g}")
            mx = part["x"].to_numpy(dtype=float)
            order = np.argsort(mx, kind="stable")
            vals = np.interp(x_all[s.sel], mx[order], part[s.channel].to_numpy(dtype=float)[order])
            y[s.offset:s.offset + len(s.meas)] = np.bincount(s.bin_of, weights=vals, minlength=len(s.meas)) / s.counts
        return y

    @functools.cached_property
    def _layout(self) -> _FrameLayout:
        """Where each series sits in :meth:`to_frame`'s rows (built once: the loop's fits and
        bootstrap call :meth:`apply_outputs` some 10^4 times per loop; the series are fixed at
        construction)."""
        starts: dict[float, tuple[int, int]] = {}
        cols: dict[str, list[np.ndarray]] = {"group": [], "x": [], "bin": []}
        n = 0
        for s in self.series:
            if s.group not in starts:
                m = len(s.centres)
                starts[s.group] = (n, m)
                cols["group"].append(np.full(m, s.group, dtype=float))
                cols["x"].append(np.asarray(s.centres, dtype=float))
                cols["bin"].append(np.arange(m))
                n += m
        rows = {(s.group, s.channel): (starts[s.group][0], starts[s.group][0] + len(s.meas)) for s in self.series}
        return _FrameLayout(n, {k: np.concatenate(v) for k, v in cols.items()},
                            list(dict.fromkeys(s.channel for s in self.series)), rows)

    def to_frame(self, y: np.ndarray) -> pd.DataFrame:
        """Bin vector -> wide frame (group, x, bin, channels; a group's rows in bin order, the groups
        in series order; NaN where a group lacks a channel) for output effects."""
        lay = self._layout
        data: dict[str, np.ndarray] = dict(lay.columns)
        for c in lay.channels:
            data[c] = np.full(lay.n_rows, np.nan)
        for s in self.series:
            a, b = lay.rows[(s.group, s.channel)]
            data[s.channel][a:b] = y[s.offset:s.offset + len(s.meas)]
        return pd.DataFrame(data)

    def from_frame(self, frame: pd.DataFrame) -> np.ndarray:
        """Frame -> bin vector. A frame with :meth:`to_frame`'s rows (what an output effect returns:
        it changes values, not rows) is read by position; any other by group and bin."""
        y = np.empty(self.size)
        lay = self._layout
        if (len(frame) == lay.n_rows and np.array_equal(frame["group"].to_numpy(), lay.columns["group"])
                and np.array_equal(frame["bin"].to_numpy(), lay.columns["bin"])):
            for s in self.series:
                a, b = lay.rows[(s.group, s.channel)]
                y[s.offset:s.offset + len(s.meas)] = frame[s.channel].to_numpy(dtype=float)[a:b]
            return y
        for s in self.series:
            part = frame[frame["group"] == s.group].sort_values("bin")
            y[s.offset:s.offset + len(s.meas)] = part[s.channel].to_numpy(dtype=float)
        return y

    def apply_outputs(self, y: np.ndarray, outputs: Sequence[tuple[Effect, dict[str, float]]]) -> np.ndarray:
        """The bin vector with the output effects applied in order: on the vector itself when every
        one declares its ``output_offsets``, else through :meth:`to_frame` and ``Effect.output``."""
        if not outputs:
            return y
        if all(e.output_offsets is not None for e, _ in outputs):
            out = np.array(y, dtype=float)
            for e, values in outputs:
                offsets = e.output_offsets(values)  # type: ignore[misc]  # checked just above
                for s in self.series:
                    if s.channel in offsets:
                        out[s.offset:s.offset + len(s.meas)] += float(offsets[s.channel])
            return out
        frame = self.to_frame(y)
        for effect, values in outputs:
            frame = effect.output(frame, values)
        return self.from_frame(frame)

    # -- errors
    def variance(self, extra: np.ndarray | None = None) -> np.ndarray:
        """Each bin's own variance: noise^2 + the model noise not shared by its series (+ ``extra``)."""
        v = self.sigma2 + self.model_var
        return v if extra is None else v + extra

    def solve(self, v: np.ndarray, extra: np.ndarray | None = None) -> np.ndarray:
        """``C^-1 v``: C the bins' covariance (:meth:`variance` plus each series' common level)."""
        return level_solve(v, self.variance(extra), self.levels)

    def quad(self, r: np.ndarray, extra: np.ndarray | None = None) -> float:
        """``r^T C^-1 r`` of a residual (or any difference of bin vectors), ``extra`` per-bin variance added."""
        return level_quad(r, self.variance(extra), self.levels)

    def log_det(self) -> float:
        """``ln det C`` (the Gaussian deviance's normalisation): per series with a common level,
        ``det(D + var 1 1^T) = det D (1 + var sum 1/d)``. Two models compared under different
        covariances differ by it as well as by chi2 (``bench/crust_noise.py``: each candidate under its own
        realisation scatter)."""
        d = self.variance()
        out = float(np.sum(np.log(d)))
        for a, b, var in self.levels:
            if var > 0:
                out += math.log1p(var * float(np.sum(1.0 / d[a:b])))
        return out

    def marginal_sd(self) -> np.ndarray:
        """Each bin's whole standard deviation (its own variance and its series' level), for bands."""
        v = self.variance().copy()
        for a, b, var in self.levels:
            v[a:b] += var
        return np.sqrt(v)

    def chi2(self, y: np.ndarray) -> float:
        return self.quad(y - self.meas)

    def errors(self, y: np.ndarray) -> dict[str, Any]:
        r = y - self.meas
        series = []
        per_channel: dict[str, list[float]] = {}
        ss = 0.0
        for s in self.series:
            rs = r[s.offset:s.offset + len(s.meas)]
            if self.m.compare.normalisation == "noise":
                e = float(np.sqrt(np.mean((rs / s.sigma) ** 2)))
            else:
                e = float(np.sqrt(np.mean(rs**2)) / s.scale)
            ss += float(np.mean((rs / s.scale) ** 2))
            per_channel.setdefault(s.channel, []).append(e)
            series.append({"channel": s.channel, "group": s.group, "nrmse": e, "bins": int(len(rs)),
                           "rmse": float(np.sqrt(np.mean(rs**2))), "scale": s.scale})
        channels = {c: float(np.mean(v)) for c, v in per_channel.items()}
        return {"total": float(np.mean(list(channels.values()))), "channels": channels, "series": series, "ss": ss}

    def set_run_noise(self, frame: pd.DataFrame) -> None:
        """The model's own noise from one run's output (none for binned series; see PointComparison)."""

    def set_model_noise(self, y_ref: np.ndarray, *y_reps: np.ndarray) -> None:
        """Model noise from replicates of the reference at other bed seeds: per series a common level
        and per bin the rest, each 2 x the realisations' variance, the rest smoothed within its series
        (:func:`~regomech.calibration.realisations.level_split`)."""
        ys = [y_ref, *y_reps]
        v, self.levels = level_split(ys, [slice(s.offset, s.offset + len(s.meas)) for s in self.series])
        self.model_var = v
        level_at = {a: var for a, _, var in self.levels}
        info: dict[str, Any] = {}
        lev: dict[str, Any] = {}
        for s in self.series:
            own = float(np.mean(v[s.offset:s.offset + len(s.meas)]))
            lvar = level_at.get(s.offset, 0.0)
            info.setdefault(s.channel, []).append(math.sqrt(own + lvar))
            lev.setdefault(s.channel, []).append(math.sqrt(lvar))
        self.model_noise = {
            "method": f"replicates: {len(ys)} DEM realisations differing only in bed.seed (the reference and "
                      f"{len(y_reps)} replicate(s)); per series a common level, 2 x the variance (ddof 1) of the "
                      f"series means, shared by its bins; per bin the rest, 2 x its variance, smoothed over "
                      f"{SMOOTH_BINS} bins, floored at {VAR_FLOOR_FRACTION:g} x the series mean",
            "realisations": len(ys),
            "per_channel": {c: float(np.mean(v)) for c, v in info.items()},
            "per_channel_level": {c: float(np.mean(v)) for c, v in lev.items()},
        }
