"""Slip-curve measurements: steady single-wheel testbed points, one row per trial or averaged point.

The CSV (``#`` comment lines and blank lines are skipped; SI, unit-suffixed names):

======================  ====  ===========================================================
``slip``                -     required: i = 1 - v / (omega r), a fraction in [-1, 1]
                                (negative: braked)
``slip_angle_deg``      deg   optional (default 0): yaw of the wheel, in [0, 90]
``drawbar_pull_N``      N     any of these channels, at least one force or ``sinkage_m``
``side_force_N``        N     (``torque_Nm`` alone is not enough); an empty cell is "not
``normal_load_N``       N     measured in this trial"; ``normal_load_N`` is positive
``torque_Nm``           N m
``sinkage_m``           m     positive down
``<channel>_sd``        same  optional: standard deviation of the ``n`` trials behind the row
``<channel>_se``        same  optional, instead of ``_sd``: standard error of the row's mean
                                (what ``regomech collect`` writes for a testbed sweep)
``n`` / ``<channel>_n``  -    optional: trials behind the row (default 1)
======================  ====  ===========================================================

Other columns (``case_id``, ``slip_measured``, coefficients, ``load_N``, ``steady``, ... from
``collect``) are read past and listed in :attr:`SlipChannels.ignored_columns`; rows whose
``steady`` column is false are listed in :attr:`SlipChannels.unsteady_rows`.

Replicates: rows whose slip angles agree within ``angle_tol_deg`` and slips within ``slip_tol``
(each group starts at its smallest value) are one point, keyed by the mean slip and slip angle
(rounded to 9 decimals).
Per channel the point has the n-weighted mean, its standard error ``_se`` and the trial count
``_n``. With k >= 2 rows, se^2 = max(pooled variance / N, sum (n_j se_j)^2 / N^2), the pooled
variance being (sum (n_j - 1) sd_j^2 + sum n_j (y_j - mean)^2) / (N - 1) when every row has an
sd, else the between-row variance sum n_j (y_j - mean)^2 / (k - 1). A single row keeps its own
se (``_se``, or ``_sd`` / sqrt n); without one it takes the channel's pooled replicate scatter
/ sqrt N where some point is replicated.

Noise (the sidecar's ``[noise]``, a :class:`~regomech.io.tables.NoiseSpec` per channel:
absolute, relative or both) is the part of the error that averaging does not remove (a sensor's
calibration). The comparison sigma of a point is ``_sigma`` = sqrt(se^2 + noise(mean)^2). A
channel with neither an se nor a declared noise at some point is refused.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
import pandas as pd

from regomech.errors import ConfigError
from regomech.io.tables import NoiseSpec, check_units, numeric_column, read_table, where

__all__ = [
    "CHANNELS",
    "FORCE_OR_SINKAGE",
    "KEY",
    "SLIP_RANGE",
    "SLIP_ANGLE_RANGE_DEG",
    "DEFAULT_SLIP_TOL",
    "DEFAULT_ANGLE_TOL_DEG",
    "SlipChannels",
    "read_slip_rows",
    "average_replicates",
    "add_sigma",
    "load_slip_curve",
]

#: channels of a slip curve, in the order of the testbed's ``collect`` table
CHANNELS: tuple[str, ...] = ("drawbar_pull_N", "side_force_N", "normal_load_N", "torque_Nm", "sinkage_m")
#: at least one of these must be present
FORCE_OR_SINKAGE: tuple[str, ...] = ("drawbar_pull_N", "side_force_N", "normal_load_N", "sinkage_m")
KEY: tuple[str, str] = ("slip", "slip_angle_deg")
SLIP_RANGE = (-1.0, 1.0)
SLIP_ANGLE_RANGE_DEG = (0.0, 90.0)
DEFAULT_SLIP_TOL = 0.005
DEFAULT_ANGLE_TOL_DEG = 0.5
KEY_DECIMALS = 9  # keys (group means) are rounded, so (0.199 + 0.2 + 0.201) / 3 is 0.2
_FALSE = ("false", "0", "no", "n", "f")


@dataclass(frozen=True)
class SlipChannels:
    """What a slip-curve file holds: channels present and where their uncertainties come from."""

    channels: tuple[str, ...]  # present, in CHANNELS order
    uncertainty: dict[str, str]  # channel -> how its _se was obtained
    slip_angles_deg: tuple[float, ...]  # distinct (grouped) slip angles
    n_points: int
    n_rows: int
    replicated_points: int  # points averaged from 2 or more rows
    has_slip_angle: bool  # the file has a slip_angle_deg column (else 0 for all)
    ignored_columns: tuple[str, ...] = ()
    unsteady_rows: tuple[int, ...] = ()  # data rows (1-based) whose 'steady' column is false
    first_lines: tuple[int, ...] = ()  # file line of each point's first row

    def has(self, channel: str) -> bool:
        return channel in self.channels


def _wanted() -> set[str]:
    cols = {"slip", "slip_angle_deg", "n", "steady"}
    for c in CHANNELS:
        cols |= {c, c + "_sd", c + "_se", c + "_n"}
    return cols


def _range_error(p: Path, col: str, values: np.ndarray, lines: np.ndarray, lo: float, hi: float, hint: str = "") -> None:
    bad = (values < lo) | (values > hi)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise ConfigError(f"{p}: column {col!r} is {values[row]:g} at {where(lines, row)}, outside the allowed "
                          f"range [{lo:g}, {hi:g}] ({int(bad.sum())} such row(s)){hint}")


def read_slip_rows(path: str | Path) -> tuple[pd.DataFrame, np.ndarray, SlipChannels]:
    """Read and check a slip-curve CSV, one row per file row (not averaged).

    Returns the rows (``slip``, ``slip_angle_deg``, and per channel present the value, ``_se``
    (NaN where unknown) and ``_n``), each row's file line, and the record (without the point
    counts, filled by :func:`average_replicates`). ConfigError names file, column, row and line.
    """
    p = Path(path)
    raw, lines = read_table(p, "slip-curve data")
    wanted = _wanted()
    check_units(p, list(raw.columns), wanted, known_only=True)
    if "slip" not in raw.columns:
        raise ConfigError(f"{p}: missing required column 'slip' for a slip-curve measurement "
                          f"(have {', '.join(repr(c) for c in raw.columns)})")
    present = tuple(c for c in CHANNELS if c in raw.columns)
    for col in raw.columns:
        for suffix in ("_sd", "_se", "_n"):
            stem = col[: -len(suffix)]
            if col.endswith(suffix) and stem in CHANNELS and stem not in raw.columns:
                raise ConfigError(f"{p}: column {col!r} has no channel column {stem!r}")
    if not any(c in present for c in FORCE_OR_SINKAGE):
        raise ConfigError(f"{p}: a slip-curve measurement needs at least one force or sinkage column "
                          f"({', '.join(FORCE_OR_SINKAGE)}); have {', '.join(repr(c) for c in raw.columns)}")
    out = pd.DataFrame(index=pd.RangeIndex(len(raw)))
    slip = numeric_column(raw["slip"], "slip", str(p), lines)
    hint = ""
    if np.all(np.abs(slip) <= 100.0) and np.max(np.abs(slip)) > 1.0:
        hint = "; slip is a fraction: these look like percent (multiply by 0.01)"
    _range_error(p, "slip", slip, lines, *SLIP_RANGE, hint=hint)
    out["slip"] = slip
    if "slip_angle_deg" in raw.columns:
        beta = numeric_column(raw["slip_angle_deg"], "slip_angle_deg", str(p), lines)
        _range_error(p, "slip_angle_deg", beta, lines, *SLIP_ANGLE_RANGE_DEG,
                     hint="; give the angle's magnitude (the side force's sign carries the direction)")
    else:
        beta = np.zeros(len(raw))
    out["slip_angle_deg"] = beta
    n_all = _counts(p, raw, "n", lines) if "n" in raw.columns else np.ones(len(raw))
    for c in present:
        y = numeric_column(raw[c], c, str(p), lines, allow_empty=True)
        if np.isnan(y).all():
            raise ConfigError(f"{p}: column {c!r} is empty in every row; drop the column or fill it")
        if c == "sinkage_m" and np.nanmax(np.abs(y), initial=0.0) > 1.0:
            row = int(np.nanargmax(np.abs(y)))
            raise ConfigError(f"{p}: column 'sinkage_m' reaches {y[row]:g} m at {where(lines, row)}: more than a "
                              "metre of sinkage; is it in mm? (give metres)")
        if c == "normal_load_N" and (y <= 0).any():
            row = int(np.flatnonzero(y <= 0)[0])
            raise ConfigError(f"{p}: column 'normal_load_N' is {y[row]:g} at {where(lines, row)}: the normal load is "
                              "the (positive) load the wheel carries")
        if c + "_sd" in raw.columns and c + "_se" in raw.columns:
            raise ConfigError(f"{p}: columns {c + '_sd'!r} and {c + '_se'!r}: give one of them (an sd of the trials "
                              "behind a row, or the standard error of its mean)")
        n = _counts(p, raw, c + "_n", lines) if c + "_n" in raw.columns else n_all
        se = np.full(len(raw), np.nan)
        for suffix in ("_sd", "_se"):
            if c + suffix in raw.columns:
                s = numeric_column(raw[c + suffix], c + suffix, str(p), lines, allow_empty=True)
                if (s < 0).any():
                    row = int(np.flatnonzero(s < 0)[0])
                    raise ConfigError(f"{p}: column {c + suffix!r} is negative ({s[row]:g}) at {where(lines, row)}; "
                                      "a spread is >= 0")
                se = s / np.sqrt(n) if suffix == "_sd" else s
        out[c] = y
        out[c + "_se"] = se
        out[c + "_n"] = n
    values = out[list(present)].to_numpy()
    empty = ~np.isfinite(values).any(axis=1)
    if empty.any():
        row = int(np.flatnonzero(empty)[0])
        raise ConfigError(f"{p}: {where(lines, row)} has no channel value (all of {', '.join(present)} are empty)")
    unsteady: tuple[int, ...] = ()
    if "steady" in raw.columns:
        flags = raw["steady"].astype(str).str.strip().str.lower()
        unsteady = tuple(int(i) + 1 for i in np.flatnonzero(flags.isin(_FALSE).to_numpy()))
    info = SlipChannels(
        channels=present, uncertainty={}, slip_angles_deg=(), n_points=0, n_rows=len(out), replicated_points=0,
        has_slip_angle="slip_angle_deg" in raw.columns,
        ignored_columns=tuple(c for c in raw.columns if c not in wanted),
        unsteady_rows=unsteady,
    )
    return out, lines, info


def _counts(p: Path, raw: pd.DataFrame, col: str, lines: np.ndarray) -> np.ndarray:
    n = numeric_column(raw[col], col, str(p), lines, allow_empty=True)
    n = np.where(np.isnan(n), 1.0, n)
    bad = (n < 1) | (n != np.round(n))
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise ConfigError(f"{p}: column {col!r} is {n[row]:g} at {where(lines, row)}: a trial count is a whole "
                          "number >= 1")
    return n


def _cluster(values: np.ndarray, tol: float) -> np.ndarray:
    """Group labels: sorted values, a new group when a value is more than ``tol`` above the
    group's first (smallest) value."""
    order = np.argsort(values, kind="stable")
    labels = np.empty(len(values), dtype=np.int64)
    label, start = -1, -np.inf
    for i in order:
        if values[i] - start > tol:
            label, start = label + 1, values[i]
        labels[i] = label
    return labels


def _mean_se(y: np.ndarray, se: np.ndarray, n: np.ndarray) -> tuple[float, float, float, float]:
    """(mean, se, trials, between-row variance of one trial or NaN) of one channel at one point."""
    ok = np.isfinite(y)
    y, se, n = y[ok], se[ok], n[ok]
    if y.size == 0:
        return np.nan, np.nan, 0.0, np.nan
    total = float(n.sum())
    mean = float(np.sum(n * y) / total)
    if y.size == 1:
        return mean, float(se[0]), total, np.nan
    between = float(np.sum(n * (y - mean) ** 2))
    var1 = between / (y.size - 1)
    sd = se * np.sqrt(n)
    pooled = (float(np.sum((n - 1) * sd ** 2)) + between) / (total - 1) if np.isfinite(sd).all() else var1
    se2 = pooled / total
    if np.isfinite(se).all():
        se2 = max(se2, float(np.sum((n * se) ** 2)) / total ** 2)
    return mean, float(np.sqrt(se2)), total, var1


def average_replicates(rows: pd.DataFrame, lines: np.ndarray, info: SlipChannels, *,
                       slip_tol: float = DEFAULT_SLIP_TOL,
                       angle_tol_deg: float = DEFAULT_ANGLE_TOL_DEG) -> tuple[pd.DataFrame, SlipChannels]:
    """Average the rows of :func:`read_slip_rows` into points keyed by (slip, slip_angle_deg).

    Columns: ``slip``, ``slip_angle_deg``, ``n_rows``, then per channel ``C``, ``C_se``,
    ``C_n``; sorted by slip angle, then slip; one row per key.
    """
    beta_label = _cluster(rows["slip_angle_deg"].to_numpy(), angle_tol_deg)
    point = np.empty(len(rows), dtype=np.int64)
    next_label = 0
    for b in np.unique(beta_label):
        idx = np.flatnonzero(beta_label == b)
        sub = _cluster(rows["slip"].to_numpy()[idx], slip_tol)
        point[idx] = sub + next_label
        next_label += int(sub.max()) + 1
    records: list[dict[str, float]] = []
    first: list[int] = []
    var1: dict[str, list[tuple[float, float]]] = {c: [] for c in info.channels}  # (variance, k - 1)
    for label in range(next_label):
        idx = np.flatnonzero(point == label)
        rec: dict[str, float] = {"slip": round(float(rows["slip"].iloc[idx].mean()), KEY_DECIMALS),
                                 "slip_angle_deg": round(float(rows["slip_angle_deg"].iloc[idx].mean()), KEY_DECIMALS),
                                 "n_rows": float(idx.size)}
        for c in info.channels:
            y = rows[c].to_numpy()[idx]
            m, se, total, v1 = _mean_se(y, rows[c + "_se"].to_numpy()[idx], rows[c + "_n"].to_numpy()[idx])
            rec.update({c: m, c + "_se": se, c + "_n": total})
            if np.isfinite(v1):
                var1[c].append((v1, float(np.isfinite(y).sum() - 1)))
        records.append(rec)
        first.append(int(lines[idx[0]]))
    points = pd.DataFrame.from_records(records)
    points["n_rows"] = points["n_rows"].astype(int)
    how: dict[str, str] = {}
    for c in info.channels:
        given = np.isfinite(rows[c + "_se"].to_numpy()) & np.isfinite(rows[c].to_numpy())
        parts = []
        if given.any():
            parts.append("the table's _se/_sd")
        if var1[c]:
            parts.append("replicate scatter")
        unknown = points[c].notna() & points[c + "_se"].isna()
        if unknown.any() and var1[c]:
            pooled = sum(v * dof for v, dof in var1[c]) / sum(dof for _, dof in var1[c])
            points.loc[unknown, c + "_se"] = np.sqrt(pooled / points.loc[unknown, c + "_n"])
            parts.append("pooled replicate scatter (single rows)")
        how[c] = ", ".join(parts) if parts else "none in the table"
    order = np.lexsort((points["slip"].to_numpy(), points["slip_angle_deg"].to_numpy()))
    points = points.iloc[order].reset_index(drop=True)
    record = SlipChannels(
        channels=info.channels, uncertainty=how,
        slip_angles_deg=tuple(sorted({float(b) for b in points["slip_angle_deg"]})),
        n_points=len(points), n_rows=info.n_rows, replicated_points=int((points["n_rows"] > 1).sum()),
        has_slip_angle=info.has_slip_angle, ignored_columns=info.ignored_columns, unsteady_rows=info.unsteady_rows,
        first_lines=tuple(first[i] for i in order),
    )
    return points, record


def add_sigma(points: pd.DataFrame, record: SlipChannels, noise: Mapping[str, NoiseSpec], source: str) -> pd.DataFrame:
    """Add ``C_sigma`` = sqrt(se^2 + noise(mean)^2) per channel; ConfigError where a point of a
    channel has neither an se nor a declared noise."""
    out = points.copy()
    for c in record.channels:
        se = out[c + "_se"].to_numpy()
        spec = noise.get(c)
        extra = spec.sigma(out[c].to_numpy()) if spec is not None else np.zeros(len(out))
        sigma = np.sqrt(np.where(np.isnan(se), 0.0, se) ** 2 + extra ** 2)
        unknown = out[c].notna().to_numpy() & (np.isnan(se) if spec is None else np.zeros(len(out), dtype=bool))
        if unknown.any():
            i = int(np.flatnonzero(unknown)[0])
            raise ConfigError(
                f"{source}: channel {c!r} has no uncertainty at the point slip = {out['slip'].iloc[i]:g}, "
                f"slip_angle_deg = {out['slip_angle_deg'].iloc[i]:g} (line {record.first_lines[i]}): give a "
                f"{c + '_se'!r} or {c + '_sd'!r} column, replicate rows, or [noise] {c} in the sidecar"
            )
        out[c + "_sigma"] = np.where(out[c].notna(), sigma, np.nan)
    return out


def load_slip_curve(path: str | Path, noise: Mapping[str, NoiseSpec] | None = None, *,
                    slip_tol: float = DEFAULT_SLIP_TOL,
                    angle_tol_deg: float = DEFAULT_ANGLE_TOL_DEG) -> tuple[pd.DataFrame, SlipChannels]:
    """Read, check and average a slip-curve CSV: the points (see :func:`average_replicates`,
    plus ``C_sigma`` per channel) and the record of what it holds."""
    rows, lines, info = read_slip_rows(path)
    points, record = average_replicates(rows, lines, info, slip_tol=slip_tol, angle_tol_deg=angle_tol_deg)
    unknown = set(noise or {}) - set(record.channels)
    if unknown:
        raise ConfigError(f"{path}: noise for {', '.join(sorted(unknown))}, which the file does not have "
                          f"(channels: {', '.join(record.channels)})")
    return add_sigma(points, record, noise or {}, str(path)), record
