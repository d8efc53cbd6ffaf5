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

(and the other columns of :mod:`regomech.analysis.triaxial_data`'s convention). Slip curve
(``kind = "slip_curve"``), one row per trial or averaged point: ``slip``, optional
``slip_angle_deg``, any of ``drawbar_pull_N``, ``side_force_N``, ``normal_load_N``,
``torque_Nm``, ``sinkage_m`` (at least one force or sinkage), each with optional ``_sd`` or
``_se`` and ``n``: see :mod:`regomech.calibration.measured_slip`. The table ``regomech collect`` writes for a
testbed sweep (``slip_curve.csv``) is read as it is.

The sidecar (``NAME.toml``)
---------------------------
::

    kind = "wheel"                      # or "triaxial", "slip_curve"
    data = "wheel_rig.csv"              # relative to the sidecar (none: [states] alone, states_only)
    study = "base_wheel.toml"           # optional: the loop's base study for this measurement,
                                        # relative to the sidecar (else regomech loop --study)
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

    [noise]                             # 1-sigma measurement noise per channel (estimated from the
    torque_Nm = 0.004                   # signal when not given): a number is absolute (channel units),
    sinkage_m = "3%"                    # "3%" relative to the value at each row, and
    # force_z_N = { absolute = 0.5, relative = "2%" }   # both, in quadrature

    [free]                              # parameters to calibrate: dotted study fields, [low, high]
    "contact.friction" = [0.2, 0.9]

    [compare]                           # optional
    bin_s = 0.05                        # wheel: residual bins (s)
    bin_strain = 0.01                   # triaxial: residual bins (strain)
    slip_tol = 0.005                    # slip curve: rows within this slip ...
    slip_angle_tol_deg = 0.5            # ... and this slip angle are replicates (averaged)
    normalisation = "range"             # NRMSE / (1st-99th percentile span) or "noise"
    channels = ["torque_Nm", "sinkage_m"]

    [states]                            # optional: scalar states as data, with a 1-sigma sd
    static_sinkage_m = { value = 0.004, sd = 0.0003 }   # (see regomech.calibration.measured_states)
    bed_bulk_density_kgm3 = { value = 1660.0, sd = "1%" } # the prepared bed's, weighed

    [effects]                           # optional: candidates left out, bounds changed
    exclude = ["dense_layer_at_depth"]
    bounds = { "cohesion:energy_density_Jm3" = [0.0, 1e5] }

    [priors]                            # optional: beliefs, not switches (regomech.calibration.priors)
    "contact.rolling_friction" = { value = 0.1, sd = 0.05 }
    [ties]                              # optional: a field that follows another
    "walls.friction" = "contact.friction"

Slip-curve sidecars describe the rig in ``[conditions.testbed]`` (geometry, load, carriage
speed); ``testbed.slip`` and ``testbed.slip_angle_deg`` come from the rows and may not be set
there. For a slip curve the noise is added in quadrature to each point's standard error (see
:mod:`regomech.calibration.measured_slip`).

Triaxial sidecars give the confining pressures in ``[conditions.triaxial]`` or leave them to
the CSV (its distinct ``sigma3_Pa`` values). ``[conditions]`` may not set ``steps``,
``engine``, ``name`` or ``sweep`` (they are not test conditions), and a field cannot be both a
condition and free.

Checks, each a :class:`~regomech.errors.ConfigError` naming the file, the column and the row
(data row and file line): missing columns; a column in other units (``torque_Nmm``,
``sinkage_mm``, ``sigma3_kPa``, ``axial_strain_pct``, ``slip_pct``, ...) with the factor to SI;
non-numeric, empty or NaN cells; time not strictly increasing; sinkage larger than the wheel;
confining pressures that match none declared; the triaxial rules of
:func:`regomech.analysis.triaxial_data.validate_triaxial_curves` (the same as for
:func:`regomech.analysis.mohr_coulomb.read_triaxial_csv`); the slip-curve rules of
:mod:`regomech.calibration.measured_slip` (slip in [-1, 1], slip angle in [0, 90] degrees, negative
spreads, ...).
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from regomech.errors import ConfigError
from regomech.util import deep_merge
from regomech.io.tables import (
    NoiseSpec,
    check_units,
    flatten,
    numeric_column,
    parse_noise,
    read_table,
    toml_dumps,
    where,
)
from regomech.calibration.measured_slip import (
    DEFAULT_ANGLE_TOL_DEG,
    DEFAULT_SLIP_TOL,
    SlipChannels,
    add_sigma,
    average_replicates,
    read_slip_rows,
)
from regomech.calibration.measured_states import ScalarState, parse_states
from regomech.calibration.priors import Priors, read_priors
from regomech.analysis.triaxial_data import MIN_SIGMA3_PA, OPTIONAL_COLUMNS, validate_triaxial_curves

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
    "NoiseSpec",
    "SlipChannels",
    "ScalarState",
    "MIN_SIGMA3_PA",
]

Kind = Literal["wheel", "triaxial", "slip_curve"]

# (required, optional) columns of each kind
COLUMNS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "wheel": (("time_s", "torque_Nm", "sinkage_m"), ("force_z_N",)),
    "triaxial": (("sigma3_Pa", "axial_strain", "deviator_stress_Pa"), OPTIONAL_COLUMNS),
}
DEFAULT_CHANNELS = {"wheel": ("torque_Nm", "sinkage_m"), "triaxial": ("deviator_stress_Pa", "volumetric_strain")}
X_COLUMN = {"wheel": "time_s", "triaxial": "axial_strain", "slip_curve": "slip"}
GROUP_COLUMN = {"triaxial": "sigma3_Pa", "slip_curve": "slip_angle_deg"}
#: the testbed study fields a slip curve's rows give (not conditions)
SLIP_FROM_DATA = ("testbed.slip", "testbed.slip_angle_deg")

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
    slip_tol: float = Field(DEFAULT_SLIP_TOL, ge=0.0, le=0.1, description="slip curve: rows within this slip are replicates")
    slip_angle_tol_deg: float = Field(
        DEFAULT_ANGLE_TOL_DEG, ge=0.0, le=5.0, description="slip curve: rows within this slip angle are replicates"
    )


class EffectOptions(_M):
    exclude: tuple[str, ...] = ()
    bounds: dict[str, tuple[float, float]] = {}


class Sidecar(_M):
    kind: Kind
    data: str | None = Field(None, min_length=1, description="the CSV; none: [states] alone (states_only)")
    study: str | None = Field(None, min_length=1, description="base study of the loop, relative to the sidecar")
    name: str | None = Field(None, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
    description: str = ""
    spin_start_s: float = Field(0.0, ge=0.0, description="wheel: spin start on the data's clock")
    sinkage_zero: Literal["contact", "spin_start"] = "contact"
    conditions: dict[str, Any] = {}
    noise: dict[str, float | str | dict[str, float | str]] = {}
    free: dict[str, tuple[float, float]] = {}
    compare: CompareOptions = CompareOptions()
    effects: EffectOptions = EffectOptions()
    states: dict[str, Any] = {}  # scalar states as data (regomech.calibration.measured_states)
    priors: dict[str, Any] = {}  # read by regomech.calibration.priors.read_priors
    ties: dict[str, Any] = {}

    @field_validator("noise")
    @classmethod
    def _noise_specs(cls, v: dict[str, Any]) -> dict[str, Any]:
        for k, s in v.items():
            parse_noise(k, s)
        return v

    @field_validator("free")
    @classmethod
    def _bounds(cls, v: dict[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
        for k, (lo, hi) in v.items():
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"free.{k} = [{lo}, {hi}]: need [low, high] with low < high")
        return v

    def noise_specs(self) -> dict[str, NoiseSpec]:
        """``[noise]`` parsed: channel -> absolute and relative sigma."""
        return {k: parse_noise(k, s) for k, s in self.noise.items()}


# ---------------------------------------------------------------- the measurement
@dataclass
class Measured:
    """A validated measurement: the data (SI) and what the sidecar says.

    ``frame`` is one row per sample (wheel, triaxial) or per averaged point (slip curve: the
    columns of :func:`regomech.calibration.measured_slip.average_replicates` plus ``C_sigma``). ``noise``
    holds one sigma per channel: the declared absolute one, the estimated one, or for a relative
    or slip-curve noise a representative value (the median over the rows); the per-row sigma
    is :meth:`noise_sigma`."""

    kind: str
    name: str
    description: str
    sidecar_path: Path
    data_path: Path
    frame: pd.DataFrame
    lines: np.ndarray  # file line of each row of ``frame`` (slip curve: of each point's first row)
    conditions: dict[str, Any]
    noise: dict[str, float]
    noise_source: dict[str, str]
    free: dict[str, tuple[float, float]]
    channels: tuple[str, ...]
    spin_start_s: float = 0.0
    sinkage_zero: str = "contact"
    compare: CompareOptions = field(default_factory=CompareOptions)
    effects: EffectOptions = field(default_factory=EffectOptions)
    noise_spec: dict[str, NoiseSpec] = field(default_factory=dict)  # as declared
    slip: SlipChannels | None = None  # slip curve: what the file holds
    states: tuple[ScalarState, ...] = ()  # scalar states as data ([states])
    study_path: Path | None = None  # the sidecar's own base study (``study = "..."``), resolved
    priors: Priors = field(default_factory=Priors)  # [priors] and [ties], validated
    states_only: bool = False  # no curve: the data are [states] (regomech.calibration.states_only)

    @property
    def x_column(self) -> str:
        return X_COLUMN[self.kind]

    @property
    def group_column(self) -> str | None:
        """The column whose values are the groups (None: one group)."""
        return None if self.states_only else GROUP_COLUMN.get(self.kind)

    @property
    def groups(self) -> list[float]:
        """Triaxial: the confining pressures; slip curve: the slip angles; wheel: one group (0.0). Sorted."""
        if self.kind == "triaxial" and not self.states_only:
            return sorted(float(s) for s in self.frame["sigma3_Pa"].unique())
        if self.kind == "slip_curve":
            return sorted(float(b) for b in self.frame["slip_angle_deg"].unique())
        return [0.0]

    def channel_scale(self) -> dict[str, float]:
        """99th percentile of |channel| (scales of effects in the units of a channel)."""
        return {c: float(np.nanpercentile(np.abs(self.frame[c].to_numpy()), 99)) for c in self.channels}

    def noise_sigma(self, channel: str) -> np.ndarray:
        """The 1-sigma measurement noise at each row of ``frame`` (NaN where the channel is not measured)."""
        if self.kind == "slip_curve":
            return self.frame[channel + "_sigma"].to_numpy(dtype=float)
        spec = self.noise_spec.get(channel)
        if spec is None:
            return np.full(len(self.frame), self.noise[channel])
        return spec.sigma(self.frame[channel].to_numpy())

    def summary(self) -> dict[str, Any]:
        out = {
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
        if self.states:
            out["states"] = [{"name": st.name, "value": st.value, "sigma": st.sigma, "sigma3_Pa": st.sigma3_Pa}
                             for st in self.states]
        if self.slip is not None:
            out["slip_curve"] = {"points": self.slip.n_points, "rows": self.slip.n_rows,
                                 "replicated_points": self.slip.replicated_points,
                                 "uncertainty": self.slip.uncertainty, "unsteady_rows": list(self.slip.unsteady_rows),
                                 "ignored_columns": list(self.slip.ignored_columns)}
        return out


def read_measured_csv(path: str | Path, kind: str) -> tuple[pd.DataFrame, np.ndarray]:
    """Read and check a measured CSV of ``kind``; return the frame (float, SI) and each row's file line.

    A slip curve comes back averaged into points (default replicate tolerances, no ``_sigma``),
    with the line of each point's first row; :func:`regomech.calibration.measured_slip.load_slip_curve`
    gives its record and sigmas too.
    """
    p = Path(path)
    if kind == "slip_curve":
        points, record = average_replicates(*read_slip_rows(p))
        return points, np.array(record.first_lines, dtype=np.int64)
    if kind not in COLUMNS:
        raise ConfigError(f"{p}: unknown kind {kind!r} (wheel, triaxial or slip_curve)")
    raw, lines = read_table(p)
    required, optional = COLUMNS[kind]
    check_units(p, list(raw.columns), set(required) | set(optional))
    missing = [c for c in required if c not in raw.columns]
    if missing:
        raise ConfigError(
            f"{p}: missing required column(s) {', '.join(repr(c) for c in missing)} for a {kind} measurement "
            f"(have {', '.join(repr(c) for c in raw.columns)}; required {', '.join(required)}, "
            f"optional {', '.join(optional)})"
        )
    out = pd.DataFrame(index=pd.RangeIndex(len(raw)))
    for col in [c for c in (*required, *optional) if c in raw.columns]:
        out[col] = numeric_column(raw[col], col, str(p), lines)  # the loop compares every cell it reads
    if kind == "triaxial":
        return validate_triaxial_curves(out, str(p), lines=lines, warn_units=True), lines
    t = out["time_s"].to_numpy()
    if len(t) < 4:
        raise ConfigError(f"{p}: a wheel measurement needs at least 4 rows, got {len(t)}")
    step = np.diff(t)
    if (step <= 0).any():
        row = int(np.flatnonzero(step <= 0)[0]) + 1
        raise ConfigError(
            f"{p}: column 'time_s' is not strictly increasing at {where(lines, row)} ({t[row - 1]:g} -> {t[row]:g} s)"
        )
    s = out["sinkage_m"].to_numpy()
    if np.max(np.abs(s)) > 1.0:
        row = int(np.argmax(np.abs(s)))
        raise ConfigError(
            f"{p}: column 'sinkage_m' reaches {s[row]:g} m at {where(lines, row)}: more than a metre of "
            "sinkage; is it in mm? (give metres)"
        )
    return out, lines


def estimate_noise(x: np.ndarray) -> float:
    """Noise sigma from the high-frequency part of a signal: robust spread of its first differences
    (1.4826 MAD / sqrt 2, exact for white noise on a slowly varying signal). Genuine fast content
    (grain-scale torque fluctuations) counts as noise here, so it is an upper estimate."""
    d = np.diff(np.asarray(x, dtype=float))
    if d.size < 3:
        return float("nan")
    mad = float(np.median(np.abs(d - np.median(d))))
    return 1.4826 * mad / math.sqrt(2.0)


def _check_conditions(path: Path, conditions: dict[str, Any], kind: str) -> None:
    from regomech.study.models import Study
    from regomech.study.load import study_from_dict

    bad = [k for k in conditions if k in FORBIDDEN_CONDITIONS]
    if bad:
        raise ConfigError(
            f"{path}: [conditions] may not set {', '.join(bad)}: they are not test conditions "
            "(the loop chooses the steps; the engine comes from the study)"
        )
    if kind == "slip_curve":
        given = [k for k in SLIP_FROM_DATA if k in flatten(conditions)]
        if given:
            raise ConfigError(f"{path}: [conditions] may not set {', '.join(given)}: a slip curve's rows give them")
    merged = deep_merge(Study().model_dump(mode="json"), conditions)
    try:
        study_from_dict(merged, source=f"{path} [conditions]")
    except ConfigError as err:
        raise ConfigError(f"{err}\n  (field names are relative to [conditions]; they are merged over the study)") from None


def _read_sidecar(sp: Path) -> Sidecar:
    try:
        raw = tomllib.loads(sp.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{sp}: measured-data sidecar not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{sp}: cannot read sidecar: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{sp}: not valid TOML: {err}") from None
    if isinstance(raw.get("free"), dict):
        raw["free"] = flatten(raw["free"])
    if isinstance(raw.get("effects"), dict) and isinstance(raw["effects"].get("bounds"), dict):
        raw["effects"]["bounds"] = flatten(raw["effects"]["bounds"])
    try:
        return Sidecar.model_validate(raw)
    except ValidationError as err:
        problems = [f"{sp}: invalid measured-data sidecar ({err.error_count()} problem(s))"]
        seen: set[str] = set()
        for e in err.errors():
            loc = ".".join(str(x) for x in e["loc"]) or "<sidecar>"
            msg = e["msg"].removeprefix("Value error, ")
            if e["type"] == "extra_forbidden":
                msg = ("unknown key (allowed: kind, data, study, name, description, spin_start_s, sinkage_zero, "
                       "conditions, noise, free, compare, effects, states, priors, ties)")
            if loc.startswith("noise.") and e["type"] != "value_error":
                # one line per key, not one per member of the union
                loc = ".".join(str(x) for x in e["loc"][:2])
                msg = 'a noise sigma must be a positive number, "5%" or { absolute = ..., relative = "..%" }'
            if loc + msg in seen:
                continue
            seen.add(loc + msg)
            problems.append(f"  {loc}: {msg}")
        raise ConfigError("\n".join(problems)) from None


def load_measured(path: str | Path) -> Measured:
    """Read a sidecar TOML and its CSV; validate both. Raises ConfigError naming file, column and row."""
    from regomech.study.sweep import check_field_name

    sp = Path(path)
    side = _read_sidecar(sp)
    errors = []
    for name in side.free:
        try:
            check_field_name(name)
        except ConfigError as err:
            errors.append(str(err).replace("sweep.parameters", "free"))
    if errors:
        raise ConfigError(f"{sp}: invalid [free]\n  " + "\n  ".join(errors))
    flat_cond = flatten(side.conditions)
    both = [k for k in side.free if k in flat_cond or any(k.startswith(c + ".") for c in flat_cond)]
    if both:
        raise ConfigError(f"{sp}: {', '.join(both)} is both a known condition and a free parameter")
    _check_conditions(sp, side.conditions, side.kind)
    priors = read_priors(side.priors, side.ties, source=str(sp))
    for name in side.free:  # a free field is fitted: a prior may pull it, a fix or a tie contradicts it
        p = priors.prior(name)
        if (p is not None and p.fixed) or name in priors.ties:
            raise ConfigError(f"{sp}: free.{name} is {'fixed by its prior' if name not in priors.ties else 'tied'}: "
                              "a free parameter is fitted (give it sd > 0, or leave it out of [free])")
    if side.data is None:  # a published number, not a curve
        from regomech.calibration.states_only import states_only_measured

        return states_only_measured(sp, side, priors)
    data_path = (sp.parent / side.data).resolve() if not Path(side.data).is_absolute() else Path(side.data)
    specs = side.noise_specs()
    slip: SlipChannels | None = None
    if side.kind == "slip_curve":
        frame, slip = average_replicates(*read_slip_rows(data_path), slip_tol=side.compare.slip_tol,
                                         angle_tol_deg=side.compare.slip_angle_tol_deg)
        lines = np.array(slip.first_lines, dtype=np.int64)
        present = list(slip.channels)
        measured_cols = list(slip.channels)
    else:
        frame, lines = read_measured_csv(data_path, side.kind)
        present = [c for c in DEFAULT_CHANNELS[side.kind] if c in frame.columns]
        measured_cols = [k for k in frame.columns if k not in (X_COLUMN[side.kind], "sigma3_Pa")]
    channels = tuple(side.compare.channels) if side.compare.channels else tuple(present)
    for c in channels:
        if c not in measured_cols:
            raise ConfigError(
                f"{sp}: compare.channels names {c!r}, which is not a measured channel of {data_path.name} "
                f"(have {', '.join(measured_cols)})"
            )
    for c in side.noise:
        if c not in measured_cols:
            raise ConfigError(f"{sp}: noise.{c}: {data_path.name} has no column {c!r}")
    if side.kind == "triaxial":
        _check_declared_pressures(side, frame, lines, data_path)
    elif side.kind == "wheel":
        _check_wheel(side, frame, lines, data_path, "wheel")
    else:
        _check_wheel(side, frame, lines, data_path, "testbed")
    if slip is not None:
        frame = add_sigma(frame, slip, specs, str(data_path))
    noise, source = _noise(side, frame, channels, specs, slip)
    groups = sorted(float(v) for v in frame["sigma3_Pa"].unique()) if side.kind == "triaxial" else []
    states = parse_states(str(sp), side.states, side.kind, groups)
    return Measured(
        kind=side.kind, name=side.name or sp.stem, description=side.description, sidecar_path=sp.resolve(),
        data_path=data_path, frame=frame, lines=lines, conditions=side.conditions, noise=noise,
        noise_source=source, free=dict(side.free), channels=channels, spin_start_s=side.spin_start_s,
        sinkage_zero=side.sinkage_zero, compare=side.compare, effects=side.effects,
        noise_spec={c: specs[c] for c in channels if c in specs}, slip=slip, states=states,
        study_path=_study_path(sp, side.study), priors=priors,
    )


def _study_path(sp: Path, study: str | None) -> Path | None:
    """The sidecar's ``study`` resolved against its directory; ConfigError if it is not a file."""
    if study is None:
        return None
    p = Path(study) if Path(study).is_absolute() else (sp.parent / study).resolve()
    if not p.is_file():
        raise ConfigError(f"{sp}: study = {study!r}: no such file {p}")
    return p


def _check_declared_pressures(side: Sidecar, frame: pd.DataFrame, lines: np.ndarray, data_path: Path) -> None:
    declared = (side.conditions.get("triaxial") or {}).get("confining_pressures_Pa")
    if declared is None:
        return
    for s3 in sorted(frame["sigma3_Pa"].unique()):
        rel = min(abs(s3 - d) / d for d in declared)
        if rel > 0.02:
            row = int(np.flatnonzero(frame["sigma3_Pa"].to_numpy() == s3)[0])
            kpa = any(abs(s3 * 1000 - d) / d < 0.02 for d in declared)
            hint = " (it is 1000 x smaller than a declared one: kPa?)" if kpa else ""
            raise ConfigError(
                f"{data_path}: column 'sigma3_Pa' = {s3:g} Pa at {where(lines, row)} matches none of the "
                f"declared conditions.triaxial.confining_pressures_Pa {list(declared)}{hint}"
            )


def _check_wheel(side: Sidecar, frame: pd.DataFrame, lines: np.ndarray, data_path: Path, section: str) -> None:
    """Sinkage against the declared wheel diameter; the wheel's time axis against the spin start."""
    diam = ((side.conditions.get(section) or {}).get("geometry") or {}).get("diameter_m")
    if "sinkage_m" in frame.columns and diam is not None:
        s = np.nan_to_num(frame["sinkage_m"].to_numpy(), nan=0.0)
        if np.max(np.abs(s)) > diam:
            row = int(np.argmax(np.abs(s)))
            raise ConfigError(
                f"{data_path}: column 'sinkage_m' reaches {s[row]:g} m at {where(lines, row)}, more than the "
                f"wheel diameter {diam:g} m; is it in mm? (give metres)"
            )
    if section == "wheel" and frame["time_s"].iloc[-1] <= side.spin_start_s:
        raise ConfigError(
            f"{data_path}: column 'time_s' ends at {frame['time_s'].iloc[-1]:g} s, before spin_start_s = {side.spin_start_s:g} s"
        )


def _noise(side: Sidecar, frame: pd.DataFrame, channels: tuple[str, ...], specs: dict[str, NoiseSpec],
           slip: SlipChannels | None = None) -> tuple[dict[str, float], dict[str, str]]:
    """One sigma per channel (see :class:`Measured`) and where it comes from."""
    noise: dict[str, float] = {}
    source: dict[str, str] = {}
    for c in channels:
        spec = specs.get(c)
        if slip is not None:
            noise[c] = float(np.nanmedian(frame[c + "_sigma"].to_numpy()))
            how = f"declared {spec.describe()} in quadrature with " if spec else ""
            source[c] = f"per point: {how}the standard error of the point ({slip.uncertainty[c]}); median here"
        elif spec is not None and spec.relative == 0:
            noise[c] = spec.absolute
            source[c] = "declared"
        elif spec is not None:
            noise[c] = float(np.median(spec.sigma(frame[c].to_numpy())))
            source[c] = f"declared {spec.describe()} (relative: per row; median here)"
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
    return noise, source


# ---------------------------------------------------------------- writing sidecars
def write_sidecar(path: str | Path, sidecar: dict[str, Any], header: str = "") -> Path:
    """Write a sidecar dict as TOML (validated by :class:`Sidecar` first)."""
    from regomech.util import write_text_atomic

    Sidecar.model_validate({**sidecar, "free": flatten(sidecar.get("free", {}))})
    return write_text_atomic(Path(path), toml_dumps(sidecar, header))
