"""Scalar states as data: single measured numbers that carry a signal of their own (issue #15, item 3).

Declared in a measurement's sidecar, next to its curves, each with a 1-sigma ``sd`` given as
``[noise]`` gives one (a number in the state's units, ``"5%"`` of the value, or
``{ absolute = ..., relative = "..%" }``)::

    [states]                                            # wheel, slip_curve
    static_sinkage_m = { value = 0.0042, sd = 0.0003 }  # sinkage under the load before the spin
    bed_bulk_density_kgm3 = { value = 1660.0, sd = "1%" } # the prepared bed's (mass over volume of the bin)

    [states.consolidated_void_ratio]                    # triaxial: one per confining pressure (Pa)
    "2000" = { value = 0.712, sd = 0.01 }
    "6000" = { value = 0.695, sd = "1.5%" }

A triaxial measurement may be *only* states, with no curve file (a published number: a friction
angle and its band, a density; :mod:`regomech.calibration.states_only`)::

    kind = "triaxial"                                   # no data = "..."
    [states]
    friction_angle_peak_deg = { value = 37.5, sd = 0.5 }
    bulk_density_kgm3 = { value = 1660.0, sd = 20.0 }   # the specimen's (a core's: triaxial/core.json)

The model's counterpart of each state is in :data:`STATES` (the summary field that reports it).
States given next to a curve are compared with it, one bin each, in chi2 and BIC
(:mod:`regomech.calibration.curve_states`); a measurement of states alone is compared by
:mod:`regomech.calibration.states_only`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from regomech.errors import ConfigError
from regomech.io.tables import NoiseSpec, parse_noise

__all__ = ["STATES", "ScalarState", "parse_states"]

#: state name -> (kinds it belongs to, per confining pressure?, allowed (low, high), model summary field)
STATES: dict[str, tuple[tuple[str, ...], bool, tuple[float, float], str]] = {
    "static_sinkage_m": (("wheel", "slip_curve"), False, (-0.05, 1.0), "sinkage_at_spin_start_m"),
    "bed_bulk_density_kgm3": (("wheel", "slip_curve"), False, (100.0, 5000.0), "bed.bulk_density_kgm3"),
    "consolidated_void_ratio": (("triaxial",), True, (0.05, 5.0), "cells[].consolidated.void_ratio"),
    "friction_angle_peak_deg": (("triaxial",), False, (1.0, 80.0), "friction_angle_peak_deg"),
    "friction_angle_critical_deg": (("triaxial",), False, (1.0, 80.0), "friction_angle_critical_deg"),
    "bulk_density_kgm3": (("triaxial",), False, (100.0, 5000.0), "core.core_bulk_density_kgm3"),
}


@dataclass(frozen=True)
class ScalarState:
    """One measured scalar: ``value`` with its noise, at ``sigma3_Pa`` for per-pressure states."""

    name: str
    value: float
    noise: NoiseSpec
    sigma3_Pa: float | None = None

    @property
    def sigma(self) -> float:
        return float(self.noise.sigma(self.value))

    @property
    def model_field(self) -> str:
        return STATES[self.name][3]


def _one(source: str, key: str, entry: Any, lo: float, hi: float) -> tuple[float, NoiseSpec]:
    if not isinstance(entry, Mapping) or set(entry) != {"value", "sd"}:
        raise ConfigError(f"{source}: states.{key} must be {{ value = ..., sd = ... }} (got {entry!r})")
    value = entry["value"]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{source}: states.{key}.value = {value!r}: a finite number is needed")
    if not lo <= value <= hi:
        hint = "; is it in mm? (give metres)" if key.endswith("_m") and value > hi else ""
        raise ConfigError(f"{source}: states.{key}.value = {value:g} is outside the allowed range [{lo:g}, {hi:g}]{hint}")
    try:
        spec = parse_noise(f"{key}.sd", entry["sd"])
    except ValueError as err:
        raise ConfigError(f"{source}: states.{err}".replace("noise.", "", 1)) from None
    return float(value), spec


def parse_states(source: str, states: Mapping[str, Any], kind: str, groups: list[float]) -> tuple[ScalarState, ...]:
    """Validate ``[states]`` for a measurement of ``kind`` whose confining pressures are
    ``groups`` (triaxial); ConfigError naming the key."""
    out: list[ScalarState] = []
    for name, entry in states.items():
        if name not in STATES or kind not in STATES[name][0]:
            allowed = [k for k, v in STATES.items() if kind in v[0]]
            raise ConfigError(f"{source}: states.{name}: not a state of a {kind} measurement "
                              f"(allowed: {', '.join(allowed) or 'none'})")
        _, per_s3, (lo, hi), _ = STATES[name]
        if not per_s3:
            value, spec = _one(source, name, entry, lo, hi)
            out.append(ScalarState(name, value, spec))
            continue
        if not isinstance(entry, Mapping) or not entry:
            raise ConfigError(f"{source}: states.{name} is a table of confining pressures in Pa, "
                              '"2000" = { value = ..., sd = ... }')
        for s3_text, item in entry.items():
            try:
                s3 = float(s3_text)
            except ValueError:
                raise ConfigError(f"{source}: states.{name}.{s3_text}: the key is a confining pressure in Pa") from None
            match = [g for g in groups if abs(g - s3) <= 0.02 * max(g, 1.0)]
            if not match:
                raise ConfigError(f"{source}: states.{name}.{s3_text}: {s3:g} Pa is none of the data's confining "
                                  f"pressures ({', '.join(f'{g:g}' for g in groups)})")
            value, spec = _one(source, f"{name}.{s3_text}", item, lo, hi)
            out.append(ScalarState(name, value, spec, sigma3_Pa=match[0]))
    return tuple(out)
