"""The model study of a measurement: the base study, its conditions and the measured test's steps."""
from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any


from regomech.errors import ConfigError
from regomech.study.load import study_from_dict
from regomech.calibration.measured import Measured
from regomech.calibration.priors import apply_priors
from regomech.util import deep_merge, get_dotted


# ---------------------------------------------------------------- the model study
def complete_model_dict(
    d: dict[str, Any], kind: str, *, x_end: float, spin_start_s: float = 0.0, bin_width: float,
    groups: Sequence[float] = (), declared: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Set the steps and the run lengths of a model study dict so it covers data ending at ``x_end``
    (time on the data's clock, or axial strain). Shared by the loop and the synthetic generator, so
    both build the same study (and DEM run) for the same parameters."""
    declared = declared or {}
    d.pop("sweep", None)
    d["steps"] = ["fill", kind]
    if kind == "wheel":
        w = d.setdefault("wheel", {})
        w["render"] = False
        dig = math.ceil((x_end - spin_start_s + 0.01) * 100.0) / 100.0
        dec = (declared.get("wheel") or {}).get("dig_s")
        w["dig_s"] = max(dig, float(dec)) if dec is not None else dig
        w["output_every_s"] = min(float(w.get("output_every_s", 0.005)), bin_width / 8.0)
    else:
        t = d.setdefault("triaxial", {})
        if "confining_pressures_Pa" not in (declared.get("triaxial") or {}) and groups:
            t["confining_pressures_Pa"] = [float(g) for g in groups]
        if float(t.get("max_axial_strain", 0.0)) < x_end + 0.002:
            t["max_axial_strain"] = math.ceil((x_end + 0.004) * 1000.0) / 1000.0
        t["output_every_strain"] = min(float(t.get("output_every_strain", 0.001)), bin_width / 4.0)
    return d


def _complete_wheel(d: dict[str, Any], measured: Measured) -> None:
    t_end = float(measured.frame["time_s"].iloc[-1])
    if measured.compare.t_max_s is not None:
        t_end = min(t_end, measured.compare.t_max_s)
    complete_model_dict(d, "wheel", x_end=t_end, spin_start_s=measured.spin_start_s,
                        bin_width=measured.compare.bin_s, declared=measured.conditions)


def _complete_triaxial(d: dict[str, Any], measured: Measured) -> None:
    if measured.states_only:  # no curve to cover: the study's own strains and pressures
        d.pop("sweep", None)
        d["steps"] = ["fill", "triaxial"]
        return
    complete_model_dict(d, "triaxial", x_end=float(measured.frame["axial_strain"].max()),
                        bin_width=measured.compare.bin_strain, groups=measured.groups, declared=measured.conditions)


def _complete_slip_curve(d: dict[str, Any], measured: Measured) -> None:
    d.pop("sweep", None)
    d["steps"] = ["fill", "testbed"]
    tb = d.setdefault("testbed", {})
    tb["render"] = False
    drive = tb.get("drive", "slip")
    if drive != "slip":
        raise ConfigError(f"{measured.sidecar_path}: testbed.drive = {drive!r}: the loop runs each slip-curve point at "
                          "its prescribed slip (drive = 'slip'); leave testbed.drive out of the conditions and the study")
    kept, _ = slip_points(measured)
    if not kept:
        raise ConfigError(f"{measured.sidecar_path}: no point of the slip curve is at a slip the testbed can run "
                          f"(slip <= {slip_cap():g})")
    tb["slip"], tb["slip_angle_deg"] = _point_key(measured, kept[0])


#: how the model study of each measurement kind is completed (steps, run length, test settings)
MODEL_COMPLETION: dict[str, Callable[[dict[str, Any], Measured], None]] = {
    "wheel": _complete_wheel, "triaxial": _complete_triaxial, "slip_curve": _complete_slip_curve,
}


def model_study_dict(base: Mapping[str, Any], measured: Measured) -> dict[str, Any]:
    """The study the model runs for ``measured``: the base deep-merged with its conditions, the steps
    set to fill + the test, long enough to cover the data, with the priors' values and the ties
    (:func:`~regomech.calibration.priors.apply_priors`: a prior's value is the model's until fitted).
    Validated (ConfigError on a problem). A slip curve's study is its first point's; :func:`model_points`
    gives one study per point."""
    d = apply_priors(deep_merge(dict(base), measured.conditions), measured.priors, measured.conditions)
    complete = MODEL_COMPLETION.get(measured.kind)
    if complete is None:
        raise ConfigError(f"{measured.sidecar_path}: the loop has no model for a {measured.kind!r} measurement "
                          f"(it knows {', '.join(MODEL_COMPLETION)})")
    complete(d, measured)
    study_from_dict(copy.deepcopy(d), source=f"model of {measured.sidecar_path.name}")
    return d


# ---------------------------------------------------------------- slip curves: one case per point
def slip_cap() -> float:
    """The largest slip the testbed runs (the upper bound of ``testbed.slip`` in the study model)."""
    from regomech.calibration.checks import field_bounds

    return min((b for op, b in field_bounds("testbed.slip") if op in ("le", "lt")), default=1.0)


def _point_key(measured: Measured, row: int) -> tuple[float, float]:
    f = measured.frame
    return float(f["slip"].iloc[row]), float(f["slip_angle_deg"].iloc[row])


def slip_points(measured: Measured) -> tuple[list[int], list[dict[str, float]]]:
    """Rows of a slip curve the model runs, and those it skips (slip above :func:`slip_cap`), each
    skipped one as ``{slip, slip_angle_deg, line, reason}``."""
    cap = slip_cap()
    kept: list[int] = []
    skipped: list[dict[str, Any]] = []
    for row in range(len(measured.frame)):
        slip, beta = _point_key(measured, row)
        if slip > cap:
            skipped.append({"slip": slip, "slip_angle_deg": beta, "line": int(measured.lines[row]),
                            "reason": f"slip {slip:g} above the testbed's cap {cap:g} (testbed.slip)"})
        else:
            kept.append(row)
    return kept, skipped


def _slip_curve_points(d: Mapping[str, Any], measured: Measured) -> list[tuple[int, dict[str, Any]]]:
    out = []
    for row in slip_points(measured)[0]:
        p = copy.deepcopy(dict(d))
        slip, beta = _point_key(measured, row)
        tb = p.setdefault("testbed", {})
        tb["slip"], tb["slip_angle_deg"] = slip, beta
        out.append((row, p))
    return out


#: kinds whose model is one DEM case per measured point (all on one bed: only the test's fields differ)
POINT_MODELS: dict[str, Callable[[Mapping[str, Any], Measured], list[tuple[int, dict[str, Any]]]]] = {
    "slip_curve": _slip_curve_points,
}


def model_points(d: Mapping[str, Any], measured: Measured) -> list[tuple[int, dict[str, Any]]] | None:
    """One ``(measured row, study dict)`` per point for a point-wise kind (slip curve), else None
    (the model is the one study ``d``)."""
    expand = POINT_MODELS.get(measured.kind)
    return expand(d, measured) if expand is not None else None


def model_notes(measured: Measured) -> list[str]:
    """What the model study does with the measurement's declarations that a user should be told."""
    notes: list[str] = []
    dec = get_dotted(measured.conditions, "wheel.dig_s")
    if measured.kind == "wheel" and dec is not None and measured.compare.t_max_s is not None:
        need = measured.compare.t_max_s - measured.spin_start_s
        if float(dec) > need + 0.01:
            notes.append(f"conditions.wheel.dig_s = {float(dec):g} s is longer than compare.t_max_s = "
                         f"{measured.compare.t_max_s:g} s needs ({need:.3g} s after the spin start): the model digs "
                         f"{float(dec):g} s, only up to t_max_s is compared")
    return notes


# ---------------------------------------------------------------- predictions for the other test
def soil_of(study_dict: Mapping[str, Any]) -> dict[str, Any]:
    """The parts of a calibrated study that are properties of the soil and carry over to the other test."""
    out: dict[str, Any] = {"contact": copy.deepcopy(dict(study_dict.get("contact", {})))}
    shape = get_dotted(study_dict, "grains.shape")
    if shape is not None:
        out["grains"] = {"shape": copy.deepcopy(shape)}
    return out


