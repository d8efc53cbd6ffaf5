"""The study and output transforms of the effect catalogue (:mod:`regomech.calibration.effects`) and
the start values its parameters read from a study dict (declared, else the study's default)."""
from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from typing import Any

import pandas as pd

from regomech.errors import ConfigError
from regomech.util import get_dotted, set_dotted

StudyDict = dict[str, Any]

#: The measurement kinds an effect can act on.
MEASUREMENT_KINDS = ("wheel", "triaxial", "slip_curve")
#: The experiment step of a study that runs each measurement kind.
_KIND_OF_STEP = {"wheel": "wheel", "triaxial": "triaxial", "testbed": "slip_curve"}


def kind_of(study_dict: Mapping[str, Any]) -> str:
    """The measurement kind a study dict runs: 'wheel', 'triaxial' or 'slip_curve' (from its steps)."""
    steps = list(study_dict.get("steps") or ())
    for step, kind in _KIND_OF_STEP.items():
        if step in steps:
            return kind
    raise ConfigError(f"study steps {steps} run neither a wheel dig, a triaxial test nor a testbed slip curve")


_DEFAULTS: dict[str, Any] = {}


def study_default(name: str) -> Any:
    """The default of a study field (dotted) as the study models give it; None if it has none
    ('' gives the whole default study, not to be changed)."""
    if not _DEFAULTS:
        from regomech.study.models import Study

        _DEFAULTS.update(Study().model_dump(mode="json"))
    return _DEFAULTS if name == "" else get_dotted(_DEFAULTS, name)


def declared_or_default(study_dict: Mapping[str, Any], name: str) -> Any:
    v = get_dotted(study_dict, name)
    return study_default(name) if v is None else v


# ---------------------------------------------------------------- start values (the declared ones)
def start(name: str, fallback: float = 0.0) -> Callable[[Mapping[str, Any]], float]:
    def read(d: Mapping[str, Any]) -> float:
        v = declared_or_default(d, name)
        return float(v) if v is not None else fallback

    return read


def rolling_start(d: Mapping[str, Any]) -> float:
    if declared_or_default(d, "contact.rolling_model") == "off":
        return 0.0
    return float(declared_or_default(d, "contact.rolling_friction"))


def aspect_start(d: Mapping[str, Any]) -> float:
    shape = get_dotted(d, "grains.shape") or {}
    return float(shape.get("aspect_ratio", 1.5)) if shape.get("kind") == "multisphere" else 1.0


def top_layer(d: Mapping[str, Any]) -> Mapping[str, Any] | None:
    layers = get_dotted(d, "bed.layers") or []
    return layers[-1] if layers else None


def soil_cohesion(d: Mapping[str, Any]) -> float:
    """The own cohesion of the bed's top soil (its layer's override, else the study's)."""
    top = top_layer(d)
    v = get_dotted(top, "contact.cohesion_energy_density_Jm3") if top is not None else None
    return float(v) if v is not None else float(declared_or_default(d, "contact.cohesion_energy_density_Jm3"))


# ---------------------------------------------------------------- the catalogue: soil
def apply_cohesion(d: StudyDict, v: Mapping[str, float]) -> StudyDict:
    set_dotted(d, "contact.cohesion_energy_density_Jm3", float(v["energy_density_Jm3"]))
    return d


def apply_rolling(d: StudyDict, v: Mapping[str, float]) -> StudyDict:
    mu_r = float(v["rolling_friction"])
    model = get_dotted(d, "contact.rolling_model", "epsd2")
    if mu_r == 0 and model == "off":
        return d  # at its start: "off" stays off (set_dotted would add a rolling_friction field)
    if mu_r > 0 and model == "off":
        set_dotted(d, "contact.rolling_model", "epsd2")
    set_dotted(d, "contact.rolling_friction", mu_r)
    return d


def apply_elongated(d: StudyDict, v: Mapping[str, float]) -> StudyDict:
    a = float(v["aspect_ratio"])
    if abs(a - aspect_start(d)) <= 1e-12:
        return d
    if a <= 1.0 + 1e-9:
        set_dotted(d, "grains.shape", {"kind": "sphere"})
    else:
        set_dotted(d, "grains.shape", {"kind": "multisphere", "n_spheres": 2, "aspect_ratio": max(1.05, min(a, 2.0))})
    return d


def apply_size_scale(d: StudyDict, v: Mapping[str, float]) -> StudyDict:
    """Every grain radius x ``scale`` (a discrete distribution's radii, a log-normal's median; mass
    fractions and the spread kept): the coarse-graining scale of the DEM soil. At 1 the study is
    left as declared."""
    f = float(v["scale"])
    if abs(f - 1.0) <= 1e-12:
        return d
    size = dict(get_dotted(d, "grains.size") or {})
    if size.get("kind", "discrete") == "lognormal":
        size["median_radius_m"] = float(f"{float(size['median_radius_m']) * f:.12g}")
    else:
        size["radii_m"] = [float(f"{float(r) * f:.12g}") for r in size["radii_m"]]
    set_dotted(d, "grains.size", size)
    return d


def pour_field(d: Mapping[str, Any]) -> str:
    return "triaxial.consolidation_friction" if kind_of(d) == "triaxial" else "bed.fill_friction"


def pour_off(d: Mapping[str, Any]) -> float:
    v = get_dotted(d, pour_field(d))
    return float(v) if v is not None else float(get_dotted(d, "contact.friction", 0.5))


def apply_compaction(d: StudyDict, v: Mapping[str, float]) -> StudyDict:
    mu = float(v["pour_friction"])
    if abs(mu - pour_off(d)) <= 1e-12:
        return d  # at its start: poured as the baseline
    if kind_of(d) != "triaxial":
        bed = d.setdefault("bed", {})
        bed.pop("target_bulk_density_kgm3", None)
        bed.pop("target_porosity", None)
        if bed.get("layers"):
            for layer in bed["layers"]:
                if layer.get("target_bulk_density_kgm3") is None:
                    layer["fill_friction"] = mu
        else:
            bed["fill_friction"] = mu
    else:
        set_dotted(d, "triaxial.consolidation_friction", mu)
    return d


def depth_off(d: Mapping[str, Any]) -> float:
    return float(declared_or_default(d, "bed.fill_height_m"))


def apply_dense_layer(d: StudyDict, v: Mapping[str, float]) -> StudyDict:
    bed = d.setdefault("bed", {})
    h = float(bed.get("fill_height_m", study_default("bed.fill_height_m")))
    depth = float(v["depth_m"])
    if depth >= h * (1 - 1e-6):
        return d
    depth = max(depth, 0.05 * h)
    top: dict[str, Any] = {"name": "soil", "thickness_m": depth}
    if bed.get("fill_friction") is not None:
        top["fill_friction"] = bed.pop("fill_friction")
    if bed.get("target_bulk_density_kgm3") is not None:
        top["target_bulk_density_kgm3"] = bed.pop("target_bulk_density_kgm3")
    dense = {"name": "dense", "thickness_m": h - depth, "fill_friction": float(DENSE_LAYER_FILL_FRICTION)}
    bed["layers"] = [dense, top]
    return d


CRUST_LAYER = "crust"
#: A crust thinner than this fraction of the top layer is no crust; the soil below keeps at least it.
CRUST_MIN_FRACTION = 0.05


def apply_crust(d: StudyDict, v: Mapping[str, float]) -> StudyDict:
    """Split a crust of ``thickness_m`` off the top of the bed (its top layer, or the whole bed):
    the crust has cohesion ``cohesion_energy_density_Jm3`` within it; between crust and every other
    layer the weaker of the two own cohesions (``bed.pair_cohesion``). At the soil's own cohesion or
    a zero thickness there is no crust (the study is unchanged)."""
    k = float(v["cohesion_energy_density_Jm3"])
    t = float(v["thickness_m"])
    soil_k = soil_cohesion(d)
    bed = d.setdefault("bed", {})
    h = float(bed.get("fill_height_m", study_default("bed.fill_height_m")))
    if t <= CRUST_MIN_FRACTION * h or abs(k - soil_k) <= 1e-9 * max(1.0, soil_k):
        return d
    if not bed.get("layers"):
        layer: dict[str, Any] = {"name": "soil", "thickness_m": h}
        for key in ("fill_friction", "target_bulk_density_kgm3"):
            if bed.get(key) is not None:
                layer[key] = bed.pop(key)
        if bed.get("target_porosity") is not None:
            rho = float(declared_or_default(d, "grains.density_kgm3"))
            layer["target_bulk_density_kgm3"] = (1.0 - float(bed.pop("target_porosity"))) * rho
        bed["layers"] = [layer]
    layers = bed["layers"]
    names = {ly["name"] for ly in layers}
    if CRUST_LAYER in names:
        raise ConfigError(f"effect crust: the bed already has a layer named {CRUST_LAYER!r}")
    top = layers[-1]
    t = min(t, (1.0 - CRUST_MIN_FRACTION) * float(top["thickness_m"]))
    crust = copy.deepcopy(top)
    crust["name"] = CRUST_LAYER
    crust["thickness_m"] = t
    crust.setdefault("contact", {})["cohesion_energy_density_Jm3"] = k
    top["thickness_m"] = float(top["thickness_m"]) - t
    layers.append(crust)
    pairs = bed.setdefault("pair_cohesion", {})
    for ly in layers[:-1]:
        own = get_dotted(ly, "contact.cohesion_energy_density_Jm3")
        own = float(own) if own is not None else float(declared_or_default(d, "contact.cohesion_energy_density_Jm3"))
        pairs[f"{CRUST_LAYER}-{ly['name']}"] = min(k, own)
    return d


def apply_wall_friction(d: StudyDict, v: Mapping[str, float]) -> StudyDict:
    mu = float(v["friction"])
    if abs(mu - float(declared_or_default(d, "contact.wall_friction"))) > 1e-12:
        set_dotted(d, "contact.wall_friction", mu)
    return d


# ---------------------------------------------------------------- the catalogue: apparatus
def rig_output(frame: pd.DataFrame, v: Mapping[str, float]) -> pd.DataFrame:
    if "torque_Nm" in frame.columns:
        frame["torque_Nm"] = frame["torque_Nm"] + float(v["T_rig_Nm"])
    return frame


def dp_offset_output(frame: pd.DataFrame, v: Mapping[str, float]) -> pd.DataFrame:
    if "drawbar_pull_N" in frame.columns:
        frame["drawbar_pull_N"] = frame["drawbar_pull_N"] + float(v["offset_N"])
    return frame


def sinkage_offset_output(frame: pd.DataFrame, v: Mapping[str, float]) -> pd.DataFrame:
    if "sinkage_m" in frame.columns:
        frame["sinkage_m"] = frame["sinkage_m"] + float(v["offset_m"])
    return frame


#: Channels a load that varies with slip scales in proportion (force coefficients independent of load).
LOAD_SCALED_CHANNELS = ("drawbar_pull_N", "side_force_N", "normal_load_N", "torque_Nm")
#: Sinkage grows as load^(2/(2n+1)) (Bekker); n = 1 gives 2/3.
LOAD_SINKAGE_EXPONENT = 2.0 / 3.0


def slip_load_output(frame: pd.DataFrame, v: Mapping[str, float]) -> pd.DataFrame:
    slip_col = "slip" if "slip" in frame.columns else "x"
    if slip_col not in frame.columns:
        raise ConfigError("effect slip_dependent_load: the model frame has no slip column ('slip' or 'x')")
    factor = 1.0 + float(v["load_slope"]) * frame[slip_col].astype(float)
    if (factor <= 0).any():
        raise ConfigError(f"effect slip_dependent_load: load_slope {v['load_slope']} makes the load negative at some slip")
    for c in LOAD_SCALED_CHANNELS:
        if c in frame.columns:
            frame[c] = frame[c] * factor
    if "sinkage_m" in frame.columns:
        frame["sinkage_m"] = frame["sinkage_m"] * factor**LOAD_SINKAGE_EXPONENT
    return frame


DENSE_LAYER_FILL_FRICTION = 0.0
