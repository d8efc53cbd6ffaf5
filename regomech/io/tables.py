"""File formats shared by every kind of measurement: reading a measured table, noise specs, TOML.

- :func:`read_table` reads a CSV whose ``#`` comment lines and blank lines are skipped, as text,
  with the file line of each data row, so that every later error can name column, data row and
  line (:func:`where`).
- :func:`numeric_column` turns one text column into floats with such an error for an empty, NaN,
  non-numeric or non-finite cell.
- :func:`check_units` refuses a column whose name says it is in other units than the SI column
  regomech reads, with the factor to convert it.
- :class:`NoiseSpec` is one channel's declared 1-sigma measurement noise, absolute, relative or
  both (``[noise]`` in a sidecar).
- :func:`toml_dumps` writes plain tables as TOML (``tomli_w``), under a comment header.

This module imports nothing from regomech but :mod:`regomech.errors`.
"""
from __future__ import annotations

import io
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd
import tomli_w

from regomech.errors import ConfigError

__all__ = [
    "UNITS",
    "NoiseSpec",
    "check_units",
    "flatten",
    "numeric_column",
    "parse_noise",
    "read_table",
    "toml_dumps",
    "where",
]

# quantity stem -> (SI column, {unit suffix (lower case) -> factor to SI})
_PRESSURE = {"kpa": 1e3, "mpa": 1e6, "psi": 6894.757, "bar": 1e5}
_PERCENT = {"pct": 1e-2, "percent": 1e-2, "%": 1e-2}
_FORCE = {"kn": 1e3, "mn": 1e-3, "lbf": 4.448222, "kgf": 9.80665, "gf": 9.80665e-3}
UNITS: dict[str, tuple[str, dict[str, float]]] = {
    "time": ("time_s", {"ms": 1e-3, "min": 60.0, "h": 3600.0, "us": 1e-6}),
    "torque": ("torque_Nm", {"nmm": 1e-3, "n_mm": 1e-3, "ncm": 1e-2, "n_cm": 1e-2, "knm": 1e3, "kn_m": 1e3,
                             "mnm": 1e-3, "lbfin": 0.112985, "lbf_in": 0.112985, "ftlbf": 1.355818, "ozin": 0.00706155}),
    "sinkage": ("sinkage_m", {"mm": 1e-3, "cm": 1e-2, "um": 1e-6, "in": 0.0254}),
    "force_z": ("force_z_N", _FORCE),
    "drawbar_pull": ("drawbar_pull_N", _FORCE),
    "side_force": ("side_force_N", _FORCE),
    "normal_load": ("normal_load_N", _FORCE),
    "slip": ("slip", _PERCENT),
    "slip_angle": ("slip_angle_deg", {"rad": 180.0 / math.pi}),
    "sigma3": ("sigma3_Pa", _PRESSURE),
    "deviator_stress": ("deviator_stress_Pa", _PRESSURE),
    "axial_strain": ("axial_strain", _PERCENT),
    "volumetric_strain": ("volumetric_strain", _PERCENT),
}
_NULLS = ("nan", "na", "n/a", "null", "none")


def where(lines: np.ndarray, row: int) -> str:
    """``data row N (line M)``: a data row (1-based) and its line in the file."""
    return f"data row {row + 1} (line {int(lines[row])})"


def read_table(path: str | Path, what: str = "measured data") -> tuple[pd.DataFrame, np.ndarray]:
    """Read a CSV as text cells (stripped column names) and each data row's file line.

    ``#`` comment lines and blank lines are skipped. Raises ConfigError for a missing or
    unreadable file, no header, no data rows or a file that is not CSV.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: {what} file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{p}: cannot read {what}: {err}") from None
    kept: list[tuple[int, str]] = [
        (i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")
    ]
    if not kept:
        raise ConfigError(f"{p}: no header line (the file is empty or only comments)")
    try:
        raw = pd.read_csv(io.StringIO("\n".join(ln for _, ln in kept)), dtype=str, skipinitialspace=True,
                          keep_default_na=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as err:
        raise ConfigError(f"{p}: not a valid CSV: {err}") from None
    raw.columns = [str(c).strip() for c in raw.columns]
    if len(raw) == 0:
        raise ConfigError(f"{p}: no data rows")
    lines = np.array([ln for ln, _ in kept[1:]], dtype=np.int64)
    if len(lines) != len(raw):  # pragma: no cover - quoted newlines
        lines = np.arange(len(raw)) + kept[0][0] + 1
    return raw, lines


def numeric_column(cells: pd.Series, col: str, source: str, lines: np.ndarray | None = None,
                   allow_empty: bool = False) -> np.ndarray:
    """Floats of a column of text (or numbers); ConfigError at the first bad cell.

    Every cell must be a finite number; with ``allow_empty`` an empty cell (or a missing value
    in a frame) is NaN, "not measured". A literal NaN, inf or text is always an error.
    """
    if cells.dtype.kind in "fiub":  # numbers already (a DEM frame): no text to parse
        values = cells.to_numpy(dtype=float)
        bad = ~np.isfinite(values) & ~(np.isnan(values) & allow_empty)
        if not bad.any():
            return values
        text = pd.Series(["" if math.isnan(v) else repr(v) for v in values], index=cells.index)
    else:
        text = cells.map(lambda c: "" if c is None or (isinstance(c, float) and math.isnan(c)) else str(c).strip())
        values = pd.to_numeric(text.where(text != "", None), errors="coerce").to_numpy(dtype=float)
    empty = (text == "").to_numpy()
    bad = ~np.isfinite(values) & ~(empty & allow_empty)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        cell = str(text.iloc[row])
        if cell == "":
            what = "is empty (a missing value, NaN)"
        elif cell.lower() in _NULLS:
            what = "is NaN"
        else:
            what = f"has a non-numeric or non-finite value {cell!r}"
        at = where(lines, row) if lines is not None else f"data row {row + 1}"
        raise ConfigError(f"{source}: column {col!r} {what} at {at} ({int(bad.sum())} such cell(s))")
    return values


def check_units(path: str | Path, columns: list[str], wanted: set[str], known_only: bool = False) -> None:
    """Refuse columns whose name says they are in other units than the SI one regomech reads.

    ``wanted`` are the SI columns of the kind. A column named like a wanted quantity with another
    unit suffix (``torque_Nmm``, ``sinkage_mm``, ``sigma3_kPa``, ``slip_pct``) is refused, with
    the factor to SI where the unit is known. With ``known_only`` a suffix that is not a known
    unit (``slip_measured``, ``drawbar_pull_coefficient``) is left alone: the column is another
    quantity, not ours in other units.
    """
    for col in columns:
        if col in wanted:
            continue
        low = col.lower()
        for stem, (si, factors) in UNITS.items():
            if si not in wanted:
                continue
            if low in (stem, si.lower()):
                raise ConfigError(
                    f"{path}: column {col!r}: regomech reads {stem.replace('_', ' ')} as column {si!r} "
                    f"(SI, unit-suffixed); rename it"
                )
            if low.startswith(stem + "_") or low.startswith(stem + "["):
                unit = low[len(stem) + 1:].strip("[]() ")
                factor = factors.get(unit)
                if factor is None and known_only:
                    continue
                if low.startswith(si.lower() + "_"):
                    continue  # e.g. torque_Nm_se: a suffix on the SI column, not another unit
                hint = f" (multiply by {factor:g})" if factor is not None else ""
                raise ConfigError(
                    f"{path}: column {col!r} is {stem.replace('_', ' ')} in {unit!r}; regomech needs SI: "
                    f"convert it to column {si!r}{hint}"
                )


# ---------------------------------------------------------------- noise
@dataclass(frozen=True)
class NoiseSpec:
    """A channel's declared 1-sigma noise: ``absolute`` (channel units) and ``relative`` (a
    fraction of the value), combined in quadrature: sigma = sqrt(a^2 + (r |y|)^2)."""

    absolute: float = 0.0
    relative: float = 0.0

    def sigma(self, values: np.ndarray | float) -> np.ndarray:
        """The noise sigma at each value."""
        y = np.abs(np.asarray(values, dtype=float))
        return np.sqrt(self.absolute ** 2 + (self.relative * y) ** 2)

    def describe(self) -> str:
        parts = ([f"{self.absolute:g}"] if self.absolute else []) + ([f"{100 * self.relative:g} %"] if self.relative else [])
        return " + ".join(parts)


def _percent(text: str, where_: str) -> float:
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*%\s*", text)
    if not m:
        raise ValueError(f"{where_} = {text!r}: a relative noise is a string like \"5%\"")
    r = float(m.group(1)) / 100.0
    if not (0.0 < r <= 1.0):
        raise ValueError(f"{where_} = {text!r}: a relative noise is between 0 and 100 %")
    return r


def parse_noise(name: str, value: Any) -> NoiseSpec:
    """One ``[noise]`` entry: a number (absolute sigma, channel units), a string ``"5%"``
    (relative: 5 % of the value at each point), or a table ``{ absolute = 0.2, relative = "5%" }``
    (both, in quadrature). Raises ValueError with the key."""
    key = f"noise.{name}"
    if isinstance(value, bool):
        raise ValueError(f"{key} = {value!r}: a noise sigma must be a positive number or a percentage")
    if isinstance(value, (int, float)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{key} = {value!r}: a noise sigma must be a positive number")
        return NoiseSpec(absolute=float(value))
    if isinstance(value, str):
        return NoiseSpec(relative=_percent(value, key))
    if isinstance(value, Mapping):
        extra = set(value) - {"absolute", "relative"}
        if extra or not value:
            raise ValueError(f"{key}: a noise table has the keys absolute and relative only (got {sorted(value)})")
        a = value.get("absolute", 0.0)
        if isinstance(a, bool) or not isinstance(a, (int, float)) or not math.isfinite(a) or a < 0:
            raise ValueError(f"{key}.absolute = {a!r}: a noise sigma must be a non-negative number")
        r = value.get("relative", "0%")
        rel = 0.0 if r in ("0%", 0) else _percent(str(r), f"{key}.relative")
        if a == 0 and rel == 0:
            raise ValueError(f"{key}: absolute and relative are both zero")
        return NoiseSpec(absolute=float(a), relative=rel)
    raise ValueError(f"{key} = {value!r}: a noise sigma must be a positive number, \"5%\" or "
                     "{ absolute = ..., relative = \"..%\" }")


# ---------------------------------------------------------------- dicts and TOML
def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested tables to dotted keys."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _plain(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        raise ValueError("TOML cannot hold NaN or inf here")
    if isinstance(v, np.generic):
        return _plain(v.item())
    return v


def toml_dumps(data: Mapping[str, Any], header: str = "") -> str:
    """Plain tables (numbers, strings, lists, nested tables) as TOML, ``header`` as comment lines."""
    head = "".join(f"# {ln}\n" if ln else "#\n" for ln in header.splitlines())
    return head + tomli_w.dumps(_plain(data))
