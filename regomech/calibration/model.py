"""The model study of a measurement: the base study, its conditions and the measured test's steps."""
from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from typing import Any


from regomech.study.load import study_from_dict
from regomech.calibration.measured import Measured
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


def model_study_dict(base: Mapping[str, Any], measured: Measured) -> dict[str, Any]:
    """The study the model runs for ``measured``: the base deep-merged with its conditions, the steps
    set to fill + the test, long enough to cover the data. Validated (ConfigError on a problem)."""
    d = deep_merge(dict(base), measured.conditions)
    if measured.kind == "wheel":
        t_end = float(measured.frame["time_s"].iloc[-1])
        if measured.compare.t_max_s is not None:
            t_end = min(t_end, measured.compare.t_max_s)
        complete_model_dict(d, "wheel", x_end=t_end, spin_start_s=measured.spin_start_s,
                            bin_width=measured.compare.bin_s, declared=measured.conditions)
    else:
        complete_model_dict(d, "triaxial", x_end=float(measured.frame["axial_strain"].max()),
                            bin_width=measured.compare.bin_strain, groups=measured.groups, declared=measured.conditions)
    study_from_dict(copy.deepcopy(d), source=f"model of {measured.sidecar_path.name}")
    return d


# ---------------------------------------------------------------- predictions for the other test
def soil_of(study_dict: Mapping[str, Any]) -> dict[str, Any]:
    """The parts of a calibrated study that are properties of the soil and carry over to the other test."""
    out: dict[str, Any] = {"contact": copy.deepcopy(dict(study_dict.get("contact", {})))}
    shape = get_dotted(study_dict, "grains.shape")
    if shape is not None:
        out["grains"] = {"shape": copy.deepcopy(shape)}
    return out


