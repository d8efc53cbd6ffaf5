"""Measured data: one test as a CSV plus a TOML sidecar that says what it is.

A measurement is two files side by side. Everything is SI with unit-suffixed column names;
a column in other units is refused with the factor to convert it, never guessed.

The CSV (``#`` comment lines and blank lines are skipped)
----------------------------------------------------------
Wheel dig (``kind = "wheel"``), one row per sample:

=============  ====  ==========================================================
``time_s``     s     strictly increasing, on the data logger's clock
``torque_Nm``  N m   motor (axle) torque, positive when it opposes the spin
``sinkage_m``  m     drop of the wheel centre, positive down
``force_z_N``  N     optional: vertical force on the wheel
=============  ====  ==========================================================

Triaxial (``kind = "triaxial"``), long form, one block of rows per test:

========================  ====  ===============================================
``sigma3_Pa``             Pa    nominal confining pressure of the test
``axial_strain``          -     compression positive, a fraction (not %),
                                non-decreasing within a test
``deviator_stress_Pa``    Pa    sigma1 - sigma3
``volumetric_strain``     -     optional: contraction positive
========================  ====  ===============================================

The sidecar (``NAME.toml``)
---------------------------
::

    kind = "wheel"                      # or "triaxial"
    data = "wheel_rig.csv"              # relative to the sidecar
    description = "MER wheel, JSC-1A, dig in place"
    spin_start_s = 0.1                  # wheel: when the spin starts on the data's clock (default 0)
    sinkage_zero = "contact"            # wheel: sinkage is zero at first contact ("contact", as the
                                        # model reports it) or at the spin start ("spin_start")

    [conditions]                        # the test conditions the model needs: a partial study
    gravity = 9.81
    [conditions.grains]                 # grain information where known
    density_kgm3 = 2600.0
    [conditions.bed]                    # soil bin
    length_m = 0.24
    [conditions.wheel]                  # wheel geometry, effective mass, arm, rate, ...
    effective_mass_kg = 0.6
    spin_rate_rads = 4.0

    [noise]                             # 1-sigma measurement noise per channel, same units
    torque_Nm = 0.004                   # (estimated from the signal when not given)
    sinkage_m = 0.0002

    [free]                              # parameters to calibrate: dotted study fields, [low, high]
    "contact.friction" = [0.2, 0.9]

    [compare]                           # optional
    bin_s = 0.05                        # wheel: residual bins (s)
    bin_strain = 0.01                   # triaxial: residual bins (strain)
    normalisation = "range"             # NRMSE / (1st-99th percentile span) or "noise"
    channels = ["torque_Nm", "sinkage_m"]

    [effects]                           # optional: candidates left out, bounds changed
    exclude = ["dense_layer_at_depth"]
    bounds = { "cohesion:energy_density_Jm3" = [0.0, 1e5] }

Triaxial sidecars give the confining pressures in ``[conditions.triaxial]`` or leave them to
the CSV (its distinct ``sigma3_Pa`` values). ``[conditions]`` may not set ``steps``,
``engine``, ``name`` or ``sweep`` (they are not test conditions), and a field cannot be both a
condition and free.

Checks, each a :class:`~regomech.errors.ConfigError` naming the file, the column and the row
(data row and file line): missing columns; a column in other units (``torque_Nmm``,
``sinkage_mm``, ``sigma3_kPa``, ``axial_strain_pct``, ...) with the factor to SI; non-numeric,
empty or NaN cells; time not strictly increasing; strain decreasing within a test; negative
confining pressure; values that only make sense in other units (stresses far below a pascal
scale / kPa-looking pressures, strains above 1 i.e. percent, sinkage larger than the wheel);
confining pressures that match none declared.
"""
from __future__ import annotations

import io
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from regomech.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "COLUMNS",
    "Measured",
    "Sidecar",
    "CompareOptions",
    "load_measured",
    "read_measured_csv",
    "estimate_noise",
    "write_sidecar",
    "toml_dumps",
]

Kind = Literal["wheel", "triaxial"]

# (required, optional) columns of each kind
COLUMNS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "wheel": (("time_s", "torque_Nm", "sinkage_m"), ("force_z_N",)),
    "triaxial": (("sigma3_Pa", "axial_strain", "deviator_stress_Pa"), ("volumetric_strain",)),
}
DEFAULT_CHANNELS = {"wheel": ("torque_Nm", "sinkage_m"), "triaxial": ("deviator_stress_Pa", "volumetric_strain")}
X_COLUMN = {"wheel": "time_s", "triaxial": "axial_strain"}

# quantity stem -> (SI column, {unit suffix (lower case) -> factor to SI})
_UNITS: dict[str, tuple[str, dict[str, float]]] = {
    "time": ("time_s", {"ms": 1e-3, "min": 60.0, "h": 3600.0, "us": 1e-6}),
    "torque": ("torque_Nm", {"nmm": 1e-3, "n_mm": 1e-3, "ncm": 1e-2, "n_cm": 1e-2, "knm": 1e3, "kn_m": 1e3,
                             "mnm": 1e-3, "lbfin": 0.112985, "lbf_in": 0.112985, "ftlbf": 1.355818, "ozin": 0.00706155}),
    "sinkage": ("sinkage_m", {"mm": 1e-3, "cm": 1e-2, "um": 1e-6, "in": 0.0254}),
    "force_z": ("force_z_N", {"kn": 1e3, "mn": 1e-3, "lbf": 4.448222, "kgf": 9.80665}),
    "sigma3": ("sigma3_Pa", {"kpa": 1e3, "mpa": 1e6, "psi": 6894.757, "bar": 1e5}),
    "deviator_stress": ("deviator_stress_Pa", {"kpa": 1e3, "mpa": 1e6, "psi": 6894.757, "bar": 1e5}),
    "axial_strain": ("axial_strain", {"pct": 1e-2, "percent": 1e-2, "%": 1e-2}),
    "volumetric_strain": ("volumetric_strain", {"pct": 1e-2, "percent": 1e-2, "%": 1e-2}),
}
# Below this a confining pressure cannot be modelled (triaxial.confining_pressures_Pa >= 50 Pa):
# such values are pressures typed in kPa.
MIN_SIGMA3_PA = 50.0
FORBIDDEN_CONDITIONS = ("steps", "engine", "name", "sweep", "description")


# ---------------------------------------------------------------- sidecar model
class _M(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CompareOptions(_M):
    """How model and measurement are compared (see :mod:`regomech.calibration.loop`)."""

    bin_s: float = Field(0.05, gt=0.0, le=100.0, description="wheel: width of the residual bins in time")
    bin_strain: float = Field(0.01, gt=0.0, le=0.2, description="triaxial: width of the residual bins in axial strain")
    normalisation: Literal["range", "noise"] = Field(
        "range", description="NRMSE per channel / its 1st-99th percentile span, or RMS of residual / noise"
    )
    channels: tuple[str, ...] | None = Field(None, description="channels compared (default: all measured ones)")
    t_max_s: float | None = Field(None, gt=0.0, description="wheel: compare up to this time only")


class EffectOptions(_M):
    exclude: tuple[str, ...] = ()
    bounds: dict[str, tuple[float, float]] = {}


class Sidecar(_M):
    kind: Kind
    data: str = Field(..., min_length=1)
    name: str | None = Field(None, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
    description: str = ""
    spin_start_s: float = Field(0.0, ge=0.0, description="wheel: spin start on the data's clock")
    sinkage_zero: Literal["contact", "spin_start"] = "contact"
    conditions: dict[str, Any] = {}
    noise: dict[str, float] = {}
    free: dict[str, tuple[float, float]] = {}
    compare: CompareOptions = CompareOptions()
    effects: EffectOptions = EffectOptions()

    @field_validator("noise")
    @classmethod
    def _positive(cls, v: dict[str, float]) -> dict[str, float]:
        for k, s in v.items():
            if not (isinstance(s, (int, float)) and math.isfinite(s) and s > 0):
                raise ValueError(f"noise.{k} = {s!r}: a noise sigma must be a positive number")
        return v

    @field_validator("free")
    @classmethod
    def _bounds(cls, v: dict[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
        for k, (lo, hi) in v.items():
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"free.{k} = [{lo}, {hi}]: need [low, high] with low < high")
        return v


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


# ---------------------------------------------------------------- the measurement
@dataclass
class Measured:
    """A validated measurement: the data (SI, one row per sample) and what the sidecar says."""

    kind: str
    name: str
    description: str
    sidecar_path: Path
    data_path: Path
    frame: pd.DataFrame
    lines: np.ndarray  # file line of each row of ``frame``
    conditions: dict[str, Any]
    noise: dict[str, float]
    noise_source: dict[str, str]
    free: dict[str, tuple[float, float]]
    channels: tuple[str, ...]
    spin_start_s: float = 0.0
    sinkage_zero: str = "contact"
    compare: CompareOptions = field(default_factory=CompareOptions)
    effects: EffectOptions = field(default_factory=EffectOptions)

    @property
    def x_column(self) -> str:
        return X_COLUMN[self.kind]

    @property
    def groups(self) -> list[float]:
        """Triaxial: the confining pressures (sorted); wheel: one group (0.0)."""
        if self.kind == "triaxial":
            return sorted(float(s) for s in self.frame["sigma3_Pa"].unique())
        return [0.0]

    def channel_scale(self) -> dict[str, float]:
        """99th percentile of |channel| (scales of effects in the units of a channel)."""
        return {c: float(np.percentile(np.abs(self.frame[c].to_numpy()), 99)) for c in self.channels}

    def summary(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "name": self.name,
            "sidecar": str(self.sidecar_path),
            "data": str(self.data_path),
            "rows": int(len(self.frame)),
            "channels": list(self.channels),
            "noise": self.noise,
            "noise_source": self.noise_source,
            "free": {k: list(v) for k, v in self.free.items()},
            "groups": self.groups,
        }


def _where(lines: np.ndarray, row: int) -> str:
    return f"data row {row + 1} (line {int(lines[row])})"


def _check_units(path: Path, columns: list[str], kind: str) -> None:
    """Refuse columns whose name says they are in other units than the SI one regomech reads."""
    required, optional = COLUMNS[kind]
    wanted = set(required) | set(optional)
    for col in columns:
        if col in wanted:
            continue
        low = col.lower()
        for stem, (si, factors) in _UNITS.items():
            if si not in wanted:
                continue
            if low == stem or low == si.lower():
                if col != si:
                    raise ConfigError(
                        f"{path}: column {col!r}: regomech reads {stem.replace('_', ' ')} as column {si!r} "
                        f"(SI, unit-suffixed); rename it"
                    )
            if low.startswith(stem + "_") or low.startswith(stem + "["):
                unit = low[len(stem) + 1:].strip("[]() ")
                if low == si.lower():
                    continue
                factor = factors.get(unit)
                hint = f" (multiply by {factor:g})" if factor is not None else ""
                raise ConfigError(
                    f"{path}: column {col!r} is {stem.replace('_', ' ')} in {unit!r}; regomech needs SI: "
                    f"convert it to column {si!r}{hint}"
                )


def read_measured_csv(path: str | Path, kind: str) -> tuple[pd.DataFrame, np.ndarray]:
    """Read and check a measured CSV of ``kind``; return the frame (float, SI) and each row's file line."""
    p = Path(path)
    if kind not in COLUMNS:
        raise ConfigError(f"{p}: unknown kind {kind!r} (wheel or triaxial)")
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: measured data file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{p}: cannot read measured data: {err}") from None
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
    lines = np.array([ln for ln, _ in kept[1:]], dtype=np.int64)
    _check_units(p, list(raw.columns), kind)
    required, optional = COLUMNS[kind]
    missing = [c for c in required if c not in raw.columns]
    if missing:
        raise ConfigError(
            f"{p}: missing required column(s) {', '.join(repr(c) for c in missing)} for a {kind} measurement "
            f"(have {', '.join(repr(c) for c in raw.columns)}; required {', '.join(required)}, "
            f"optional {', '.join(optional)})"
        )
    if len(raw) == 0:
        raise ConfigError(f"{p}: no data rows")
    if len(lines) != len(raw):  # pragma: no cover - quoted newlines
        lines = np.arange(len(raw)) + kept[0][0] + 1
    out = pd.DataFrame(index=pd.RangeIndex(len(raw)))
    for col in [c for c in (*required, *optional) if c in raw.columns]:
        cells = raw[col].astype(str).str.strip()
        values = pd.to_numeric(cells, errors="coerce")
        bad = ~np.isfinite(values.to_numpy(dtype=float))
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            cell = cells.iloc[row]
            what = "is empty" if cell == "" else ("is NaN" if cell.lower() in ("nan", "na", "n/a", "null") else
                                                 f"has a non-numeric or non-finite value {cell!r}")
            raise ConfigError(f"{p}: column {col!r} {what} at {_where(lines, row)} ({int(bad.sum())} such cell(s))")
        out[col] = values.to_numpy(dtype=float)
    _check_values(p, out, lines, kind)
    return out, lines


def _check_values(p: Path, df: pd.DataFrame, lines: np.ndarray, kind: str) -> None:
    if kind == "wheel":
        t = df["time_s"].to_numpy()
        if len(t) < 4:
            raise ConfigError(f"{p}: a wheel measurement needs at least 4 rows, got {len(t)}")
        step = np.diff(t)
        if (step <= 0).any():
            row = int(np.flatnonzero(step <= 0)[0]) + 1
            raise ConfigError(
                f"{p}: column 'time_s' is not strictly increasing at {_where(lines, row)} "
                f"({t[row - 1]:g} -> {t[row]:g} s)"
            )
        s = df["sinkage_m"].to_numpy()
        if np.max(np.abs(s)) > 1.0:
            row = int(np.argmax(np.abs(s)))
            raise ConfigError(
                f"{p}: column 'sinkage_m' reaches {s[row]:g} m at {_where(lines, row)}: more than a metre of "
                "sinkage; is it in mm? (give metres)"
            )
        return
    s3 = df["sigma3_Pa"].to_numpy()
    if (s3 < 0).any():
        row = int(np.flatnonzero(s3 < 0)[0])
        raise ConfigError(f"{p}: column 'sigma3_Pa' is negative ({s3[row]:g}) at {_where(lines, row)}; compression is positive")
    if np.max(s3) < MIN_SIGMA3_PA:
        row = int(np.argmax(s3))
        raise ConfigError(
            f"{p}: column 'sigma3_Pa' peaks at {s3[row]:g} Pa ({_where(lines, row)}), below {MIN_SIGMA3_PA:g} Pa: "
            "these look like kPa; give pascals (multiply by 1000)"
        )
    for col in ("axial_strain", "volumetric_strain"):
        if col in df.columns:
            e = df[col].to_numpy()
            if np.max(np.abs(e)) > 1.0:
                row = int(np.argmax(np.abs(e)))
                raise ConfigError(
                    f"{p}: column {col!r} reaches {e[row]:g} at {_where(lines, row)}: strains are fractions; "
                    "these look like percent (multiply by 0.01)"
                )
    eps = df["axial_strain"].to_numpy()
    if (eps < -1e-3).any():
        row = int(np.flatnonzero(eps < -1e-3)[0])
        raise ConfigError(f"{p}: column 'axial_strain' is negative ({eps[row]:g}) at {_where(lines, row)}; compression is positive")
    q = df["deviator_stress_Pa"].to_numpy()
    for value in np.unique(s3):
        idx = np.flatnonzero(s3 == value)
        if len(idx) < 3:
            raise ConfigError(f"{p}: the test at sigma3_Pa = {value:g} has {len(idx)} row(s); at least 3 are needed")
        drops = np.flatnonzero(np.diff(eps[idx]) < 0)
        if drops.size:
            row = int(idx[drops[0] + 1])
            raise ConfigError(
                f"{p}: column 'axial_strain' decreases within sigma3_Pa = {value:g} at {_where(lines, row)} "
                f"({eps[idx[drops[0]]]:g} -> {eps[row]:g}); each test must be in loading order"
            )
        qmax = float(np.max(np.abs(q[idx])))
        if value > 0 and qmax > 0 and (qmax > 1000.0 * value or qmax < 1e-3 * value):
            row = int(idx[np.argmax(np.abs(q[idx]))])
            raise ConfigError(
                f"{p}: column 'deviator_stress_Pa' reaches {qmax:g} Pa in the test at sigma3_Pa = {value:g} "
                f"({_where(lines, row)}): a factor of ~1000 between the stress columns; is one of them in kPa?"
            )


def estimate_noise(x: np.ndarray) -> float:
    """Noise sigma from the high-frequency part of a signal: robust spread of its first differences
    (1.4826 MAD / sqrt 2, exact for white noise on a slowly varying signal). Genuine fast content
    (grain-scale torque fluctuations) counts as noise here, so it is an upper estimate."""
    d = np.diff(np.asarray(x, dtype=float))
    if d.size < 3:
        return float("nan")
    mad = float(np.median(np.abs(d - np.median(d))))
    return 1.4826 * mad / math.sqrt(2.0)


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _check_conditions(path: Path, conditions: dict[str, Any]) -> None:
    from regomech.study.models import Study
    from regomech.study.load import study_from_dict

    bad = [k for k in conditions if k in FORBIDDEN_CONDITIONS]
    if bad:
        raise ConfigError(
            f"{path}: [conditions] may not set {', '.join(bad)}: they are not test conditions "
            "(the loop chooses the steps; the engine comes from the study)"
        )
    merged = _deep_merge(Study().model_dump(mode="json"), conditions)
    try:
        study_from_dict(merged, source=f"{path} [conditions]")
    except ConfigError as err:
        raise ConfigError(f"{err}\n  (field names are relative to [conditions]; they are merged over the study)") from None


def load_measured(path: str | Path) -> Measured:
    """Read a sidecar TOML and its CSV; validate both. Raises ConfigError naming file, column and row."""
    from regomech.study.sweep import check_field_name

    sp = Path(path)
    try:
        raw = tomllib.loads(sp.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{sp}: measured-data sidecar not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{sp}: cannot read sidecar: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{sp}: not valid TOML: {err}") from None
    if isinstance(raw.get("free"), dict):
        raw["free"] = _flatten(raw["free"])
    if isinstance(raw.get("effects"), dict) and isinstance(raw["effects"].get("bounds"), dict):
        raw["effects"]["bounds"] = _flatten(raw["effects"]["bounds"])
    try:
        side = Sidecar.model_validate(raw)
    except ValidationError as err:
        problems = [f"{sp}: invalid measured-data sidecar ({err.error_count()} problem(s))"]
        for e in err.errors():
            loc = ".".join(str(x) for x in e["loc"]) or "<sidecar>"
            msg = e["msg"].removeprefix("Value error, ")
            if e["type"] == "extra_forbidden":
                msg = ("unknown key (allowed: kind, data, name, description, spin_start_s, sinkage_zero, "
                       "conditions, noise, free, compare, effects)")
            problems.append(f"  {loc}: {msg}")
        raise ConfigError("\n".join(problems)) from None
    data_path = (sp.parent / side.data).resolve() if not Path(side.data).is_absolute() else Path(side.data)
    frame, lines = read_measured_csv(data_path, side.kind)
    required, optional = COLUMNS[side.kind]
    present = [c for c in DEFAULT_CHANNELS[side.kind] if c in frame.columns]
    channels = tuple(side.compare.channels) if side.compare.channels else tuple(present)
    for c in channels:
        if c not in frame.columns or c == X_COLUMN[side.kind] or c == "sigma3_Pa":
            raise ConfigError(
                f"{sp}: compare.channels names {c!r}, which is not a measured channel of {data_path.name} "
                f"(have {', '.join(k for k in frame.columns if k not in (X_COLUMN[side.kind], 'sigma3_Pa'))})"
            )
    for c in side.noise:
        if c not in frame.columns:
            raise ConfigError(f"{sp}: noise.{c}: {data_path.name} has no column {c!r}")
    errors = []
    for name in side.free:
        try:
            check_field_name(name)
        except ConfigError as err:
            errors.append(str(err).replace("sweep.parameters", "free"))
    if errors:
        raise ConfigError(f"{sp}: invalid [free]\n  " + "\n  ".join(errors))
    flat_cond = _flatten(side.conditions)
    both = [k for k in side.free if k in flat_cond or any(k.startswith(c + ".") for c in flat_cond)]
    if both:
        raise ConfigError(f"{sp}: {', '.join(both)} is both a known condition and a free parameter")
    _check_conditions(sp, side.conditions)
    if side.kind == "triaxial":
        declared = (side.conditions.get("triaxial") or {}).get("confining_pressures_Pa")
        if declared is not None:
            for s3 in sorted(frame["sigma3_Pa"].unique()):
                rel = min(abs(s3 - d) / d for d in declared)
                if rel > 0.02:
                    row = int(np.flatnonzero(frame["sigma3_Pa"].to_numpy() == s3)[0])
                    kpa = any(abs(s3 * 1000 - d) / d < 0.02 for d in declared)
                    hint = " (it is 1000 x smaller than a declared one: kPa?)" if kpa else ""
                    raise ConfigError(
                        f"{data_path}: column 'sigma3_Pa' = {s3:g} Pa at {_where(lines, row)} matches none of the "
                        f"declared conditions.triaxial.confining_pressures_Pa {list(declared)}{hint}"
                    )
    else:
        diam = ((side.conditions.get("wheel") or {}).get("geometry") or {}).get("diameter_m")
        s = frame["sinkage_m"].to_numpy()
        if diam is not None and np.max(np.abs(s)) > diam:
            row = int(np.argmax(np.abs(s)))
            raise ConfigError(
                f"{data_path}: column 'sinkage_m' reaches {s[row]:g} m at {_where(lines, row)}, more than the "
                f"wheel diameter {diam:g} m; is it in mm? (give metres)"
            )
        if frame["time_s"].iloc[-1] <= side.spin_start_s:
            raise ConfigError(
                f"{data_path}: column 'time_s' ends at {frame['time_s'].iloc[-1]:g} s, before spin_start_s = {side.spin_start_s:g} s"
            )
    noise: dict[str, float] = {}
    source: dict[str, str] = {}
    for c in channels:
        if c in side.noise:
            noise[c] = float(side.noise[c])
            source[c] = "declared"
        else:
            if side.kind == "triaxial":
                est = [estimate_noise(g[c].to_numpy()) for _, g in frame.groupby("sigma3_Pa")]
                sigma = float(np.nanmedian(est))
            else:
                sel = frame["time_s"] >= side.spin_start_s
                sigma = estimate_noise(frame.loc[sel, c].to_numpy())
            if not math.isfinite(sigma) or sigma <= 0:
                sigma = 1e-12 + 1e-6 * float(np.ptp(frame[c].to_numpy()))
            noise[c] = sigma
            source[c] = "estimated from the high-frequency part of the signal (robust spread of first differences)"
    return Measured(
        kind=side.kind,
        name=side.name or sp.stem,
        description=side.description,
        sidecar_path=sp.resolve(),
        data_path=data_path,
        frame=frame,
        lines=lines,
        conditions=side.conditions,
        noise=noise,
        noise_source=source,
        free=dict(side.free),
        channels=channels,
        spin_start_s=side.spin_start_s,
        sinkage_zero=side.sinkage_zero,
        compare=side.compare,
        effects=side.effects,
    )


# ---------------------------------------------------------------- writing sidecars
_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_key(k: str) -> str:
    return k if _BARE.match(k) else '"' + k.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError("TOML cannot hold NaN or inf here")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if hasattr(v, "item"):
        return _toml_value(v.item())
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def toml_dumps(data: dict[str, Any], header: str = "") -> str:
    """A small TOML writer for sidecars and studies: scalars first, then tables (nested)."""
    out: list[str] = [f"# {ln}" if ln else "#" for ln in header.splitlines()]

    def table(d: dict[str, Any], path: list[str]) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict) and not _is_table_list(v)}
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        arrays = {k: v for k, v in d.items() if _is_table_list(v)}
        if path and (scalars or not tables):
            out.append("")
            out.append("[" + ".".join(_toml_key(p) for p in path) + "]")
        for k, v in scalars.items():
            out.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in tables.items():
            table(v, [*path, k])
        for k, items in arrays.items():
            for item in items:
                out.append("")
                out.append("[[" + ".".join(_toml_key(p) for p in [*path, k]) + "]]")
                for kk, vv in item.items():
                    out.append(f"{_toml_key(kk)} = {_toml_value(vv)}")

    table(data, [])
    return "\n".join(out).lstrip("\n") + "\n"


def _is_table_list(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, dict) for x in v)


def write_sidecar(path: str | Path, sidecar: dict[str, Any], header: str = "") -> Path:
    """Write a sidecar dict as TOML (validated by :class:`Sidecar` first)."""
    from regomech.util import write_text_atomic

    Sidecar.model_validate({**sidecar, "free": _flatten(sidecar.get("free", {}))})
    return write_text_atomic(Path(path), toml_dumps(sidecar, header))
