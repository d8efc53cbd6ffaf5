"""Point-wise measurements in the loop: a slip curve's model is one testbed case per measured point.

Each measured (slip, slip_angle_deg) point the testbed can run (slip up to the cap of
``testbed.slip``; the others are skipped and listed) is one DEM case of the model study with
``testbed.slip`` and ``testbed.slip_angle_deg`` set, every case on the same bed (only the test's
fields differ, so they share one fill). A model evaluation is the set of its points,
:func:`combine_points` makes them one :class:`~regomech.calibration.evaluator.RunOutput` whose
output has one row per point: the steady-state means and standard errors of ``steady.json``.

:class:`PointComparison` compares each channel present, per point (no binning): the residual of
a point has variance ``C_sigma^2`` (the measurement: its standard error and declared noise) plus
the model's own steady-state ``se^2`` (from the reference run; a replicate run's mean-square
difference per channel replaces it where larger). A model point whose window is not steady is
kept in the comparison and listed (``unsteady_points``), never silently used.
"""
from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from regomech.calibration.compare import Comparison, _Series
from regomech.calibration.evaluator import RunOutput
from regomech.calibration.measured import Measured
from regomech.calibration.model import slip_points
from regomech.errors import EngineError

__all__ = ["PointComparison", "comparison_for", "combine_points"]


class PointComparison(Comparison):
    """A point-wise measurement (slip curve) against model points; one series per (channel, slip angle)."""

    def _build_series(self, measured: Measured) -> list[_Series]:
        df = measured.frame
        kept = np.array(slip_points(measured)[0], dtype=int)
        series: list[_Series] = []
        offset = 0
        for c in measured.channels:
            have = kept[np.isfinite(df[c].to_numpy()[kept])]
            v_all = df[c].to_numpy()[have]
            lo, hi = np.percentile(v_all, [1, 99]) if len(v_all) else (0.0, 0.0)
            span = float(hi - lo)
            if not span > 0:
                span = float(np.max(np.abs(v_all))) if len(v_all) and np.max(np.abs(v_all)) > 0 else 1.0
            beta = df["slip_angle_deg"].to_numpy()
            for group in measured.groups:
                rows = have[beta[have] == group]
                if not len(rows):
                    continue
                n = len(rows)
                series.append(_Series(c, float(group), rows, np.arange(n), np.ones(n, dtype=int),
                                      df["slip"].to_numpy(dtype=float)[rows], df[c].to_numpy(dtype=float)[rows],
                                      measured.noise_sigma(c)[rows], span, offset))
                offset += n
        return series

    def bins_of(self, frame: pd.DataFrame) -> np.ndarray:
        """The model's value at each compared point (``frame`` from :func:`combine_points`)."""
        by_row = frame.set_index("row")
        y = np.empty(self.size)
        for s in self.series:
            if s.channel not in by_row.columns or not set(s.sel) <= set(by_row.index):
                raise EngineError(f"model output has no {s.channel} at every point of slip angle {s.group:g}")
            y[s.offset:s.offset + len(s.meas)] = by_row.loc[s.sel, s.channel].to_numpy(dtype=float)
        if not np.isfinite(y).all():
            raise EngineError("model output has a non-finite steady value at a compared point")
        return y

    def to_frame(self, y: np.ndarray) -> pd.DataFrame:
        """Vector -> one row per measured point (``row``, ``group``, ``x``, ``bin``, channels; NaN where not compared)."""
        rows = sorted({int(r) for s in self.series for r in s.sel})
        f = self.m.frame
        out = pd.DataFrame({"row": rows, "group": f["slip_angle_deg"].to_numpy()[rows],
                            "x": f["slip"].to_numpy()[rows], "bin": np.arange(len(rows))})
        at = {r: i for i, r in enumerate(rows)}
        for c in self.m.channels:
            out[c] = np.nan
        for s in self.series:
            out.loc[[at[int(r)] for r in s.sel], s.channel] = y[s.offset:s.offset + len(s.meas)]
        return out

    def from_frame(self, frame: pd.DataFrame) -> np.ndarray:
        return self.bins_of(frame)

    def set_run_noise(self, frame: pd.DataFrame) -> None:
        """The model's steady-state se^2 at each point (from ``frame``'s ``C_se`` columns)."""
        by_row = frame.set_index("row")
        info: dict[str, list[float]] = {}
        for s in self.series:
            col = s.channel + "_se"
            se = by_row.loc[s.sel, col].to_numpy(dtype=float) if col in by_row.columns else np.zeros(len(s.sel))
            se = np.where(np.isfinite(se), se, 0.0)
            self.model_var[s.offset:s.offset + len(s.meas)] = se**2
            info.setdefault(s.channel, []).extend((se**2).tolist())
        self.model_noise = {
            "method": "the model's own steady-state standard error at each point (reference run, block averages)",
            "per_channel": {c: math.sqrt(float(np.mean(v))) for c, v in info.items()},
        }

    def set_model_noise(self, y_ref: np.ndarray, *y_reps: np.ndarray) -> None:
        """Replicates (bed seed + 1 ..): 2 x the realisations' variance (ddof 1), averaged per series,
        replaces the steady se^2 where larger (with one replicate: its mean-square difference)."""
        ys = np.vstack([y_ref, *y_reps])
        var = 2.0 * np.var(ys, axis=0, ddof=1)
        info: dict[str, list[float]] = {}
        for s in self.series:
            sl = slice(s.offset, s.offset + len(s.meas))
            v = float(np.mean(var[sl]))
            self.model_var[sl] = np.maximum(self.model_var[sl], v)
            info.setdefault(s.channel, []).extend(self.model_var[sl].tolist())
        self.model_noise = {
            "method": "max of the model's steady-state se^2 (reference run) and 2 x the variance of "
                      f"{len(ys)} realisations (bed.seed + 0..{len(ys) - 1}) per channel and slip angle",
            "realisations": len(ys),
            "per_channel": {c: math.sqrt(float(np.mean(v))) for c, v in info.items()},
        }


#: comparisons that are not binned series of a time or strain axis
COMPARISONS: dict[str, type[Comparison]] = {"slip_curve": PointComparison}


def comparison_for(measured: Measured) -> Comparison:
    """The comparison of a measurement's kind (of its states, for [states] alone)."""
    if measured.states_only:
        from regomech.calibration.states_only import StateComparison

        return StateComparison(measured)
    comp = COMPARISONS.get(measured.kind, Comparison)(measured)
    if measured.states:  # states next to the curve: one more bin each (regomech.calibration.curve_states)
        from regomech.calibration.curve_states import WithStates

        return WithStates(comp, measured)
    return comp


def combine_points(params: Mapping[str, float], role: str, study: dict[str, Any], rows: Sequence[int],
                   outs: Sequence[RunOutput], measured: Measured, channels: Sequence[str]) -> RunOutput:
    """One model evaluation from its point runs: ``raw`` has one row per point (``row``, ``group`` =
    slip angle, ``x`` = slip, each channel and its ``_se``, ``steady``); ``summary['points']`` the
    point cases, ``summary['unsteady_points']`` those whose steady-state test failed."""
    ids = [o.case_id for o in outs]
    cid = "p-" + hashlib.sha256(json.dumps(ids).encode()).hexdigest()[:12]
    f = measured.frame
    points: list[dict[str, Any]] = []
    recs: list[dict[str, Any]] = []
    failed = []
    for row, o in zip(rows, outs):
        key = {"slip": float(f["slip"].iloc[row]), "slip_angle_deg": float(f["slip_angle_deg"].iloc[row])}
        points.append({**key, "row": int(row), "case_id": o.case_id, "ok": o.ok,
                       "steady": bool(o.summary.get("steady")) if o.ok else None})
        if not o.ok:
            failed.append(f"point slip {key['slip']:g}, slip angle {key['slip_angle_deg']:g} deg ({o.case_id}): "
                          + (o.reason.splitlines()[0] if o.reason else "failed"))
            continue
        rec: dict[str, Any] = {"row": int(row), "group": key["slip_angle_deg"], "x": key["slip"],
                               "steady": bool(o.summary.get("steady"))}
        for c in channels:
            v, se = o.summary.get(c), o.summary.get(c + "_se")
            rec[c] = float(v) if v is not None else math.nan
            rec[c + "_se"] = float(se) if se is not None else math.nan
        recs.append(rec)
    unsteady = [{k: p[k] for k in ("slip", "slip_angle_deg", "case_id")} for p in points if p["steady"] is False]
    summary: dict[str, Any] = {"points": points, "unsteady_points": unsteady}
    static = [float(o.summary["static_sinkage_m"]) for o in outs if o.ok and o.summary.get("static_sinkage_m") is not None]
    if static:  # the sinkage under the load before the drive, mean over the points (a state of the slip curve)
        summary["static_sinkage_m"] = float(np.mean(static))
    ok = not failed
    raw = pd.DataFrame.from_records(recs) if recs else None
    first = next((o for o in outs if o.ok), outs[0] if outs else None)
    return RunOutput(cid, dict(params), study, role, ok, "; ".join(failed), all(o.cached for o in outs),
                     None, summary, first.bed if first is not None else {}, raw)
