"""Loop inputs checked before the first DEM run (issue 13 item 10).

``regomech loop`` spends hours of DEM runs on a measurement; a ``[free]`` bound outside the
field's allowed range, or data in the wrong unit, used to surface only after the first batch
(or as "fewer than 3 comparison bins"). These checks run on the sidecar and the base study
alone and raise ConfigError naming the field or the column and the likely unit.
"""
from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import numpy as np

from regomech.study.models import Study
from regomech.study.load import _field_info, study_from_dict
from regomech.errors import ConfigError
from regomech.calibration.measured import Measured

#: Digging torque stays below about W r (the wheel's weight times its radius; T/(W r) < 1 in
#: every rig test we know); a column this many times above it is in another unit (N mm is 1000x).
TORQUE_SLIP_FACTOR = 20.0
#: A time axis this many times longer than the declared dig is in another unit (ms is 1000x).
TIME_SLIP_FACTOR = 5.0

_OPS = {"gt": (lambda v, b: v > b, ">"), "ge": (lambda v, b: v >= b, ">="),
        "lt": (lambda v, b: v < b, "<"), "le": (lambda v, b: v <= b, "<=")}


def field_bounds(key: str) -> list[tuple[str, float]]:
    """The (operator, bound) constraints of the study field ``key`` (dotted), as the Study model
    declares them; empty when the field has none or cannot be found."""
    loc = tuple(int(p) if p.isdigit() else p for p in key.split("."))
    info = _field_info(loc)
    if info is None:
        return []
    out = []
    for meta in info.metadata:
        for name in _OPS:
            bound = getattr(meta, name, None)
            if bound is not None:
                out.append((name, float(bound)))
    return out


def check_free_bounds(measured: Measured, model: Mapping[str, Any]) -> None:
    """Each ``[free]`` bound within its field's allowed range, and the model study valid at both
    ends (cross-field checks such as the cohesion limit); ConfigError naming ``free.<field>``."""
    from regomech.util import set_dotted

    where = measured.sidecar_path
    for key, (lo, hi) in measured.free.items():
        for value in (lo, hi):
            for name, bound in field_bounds(key):
                ok, sym = _OPS[name]
                if not ok(value, bound):
                    allowed = " and ".join(f"{_OPS[n][1]} {b:g}" for n, b in field_bounds(key))
                    raise ConfigError(
                        f"{where}: free.{key} = [{lo:g}, {hi:g}]: {value:g} is outside the allowed range of {key} "
                        f"({allowed}); narrow the bounds"
                    )
        for value in (lo, hi):
            d = copy.deepcopy(dict(model))
            set_dotted(d, key, float(value))
            try:
                study_from_dict(d, source=f"{where.name}: the model at free.{key} = {value:g}")
            except ConfigError as err:
                raise ConfigError(f"{where}: free.{key} = [{lo:g}, {hi:g}] is not a valid study at {value:g}:\n{err}") from None


def check_unit_slips(measured: Measured, study: Study) -> None:
    """Wheel data in the wrong unit: torque in N mm (far above the wheel's weight x radius) or
    time in ms (far longer than the declared dig). ConfigError naming the column and the unit."""
    if measured.kind != "wheel":
        return
    frame = measured.frame
    lines = measured.lines
    path = measured.data_path
    if "torque_Nm" in frame.columns and study.wheel.stl_file is None:
        weight = study.wheel.effective_mass_kg * study.gravity_ms2
        radius = study.wheel.geometry.outer_radius_m
        limit = TORQUE_SLIP_FACTOR * weight * radius
        torque = np.abs(frame["torque_Nm"].to_numpy())
        row = int(np.argmax(torque))
        if torque[row] > limit:
            raise ConfigError(
                f"{path}: column 'torque_Nm' reaches {torque[row]:g} at line {int(lines[row])}, "
                f"{torque[row] / (weight * radius):.3g} x the wheel's weight x radius ({weight:.4g} N x {radius:.4g} m = "
                f"{weight * radius:.4g} N m), which a digging wheel cannot make: is it in N mm? (give N m: divide by 1000)"
            )
    dig = (measured.conditions.get("wheel") or {}).get("dig_s")
    t = frame["time_s"].to_numpy()
    span = float(t[-1] - measured.spin_start_s)
    if dig is not None and span > TIME_SLIP_FACTOR * float(dig):
        raise ConfigError(
            f"{path}: column 'time_s' runs {span:g} s after the spin start (to line {int(lines[-1])}), "
            f"{span / float(dig):.3g} x the declared conditions.wheel.dig_s = {float(dig):g} s: is it in ms? "
            "(give seconds: divide by 1000)"
        )


def check_loop_inputs(measured: Measured, model: Mapping[str, Any]) -> Study:
    """Every check that needs no DEM run; returns the validated model study."""
    study = study_from_dict(copy.deepcopy(dict(model)), source=f"model of {measured.sidecar_path.name}")
    check_unit_slips(measured, study)
    check_free_bounds(measured, model)
    return study
