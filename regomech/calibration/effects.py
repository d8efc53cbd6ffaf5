"""Catalogue of model extensions ("effects") the measurement loop can add to a baseline model.

Every effect is OFF in the baseline, named, documented, and carries its parameters with
bounds. It acts in one of two ways:

- through the deck templates: :meth:`Effect.study` changes fields of a study dict that the
  existing templates already render (contact coefficients, grain shape, bed layers, pouring
  friction); a DEM run is needed to see its consequence;
- on the model's output: :meth:`Effect.output` transforms the model's channels (an
  apparatus effect outside the soil, e.g. a friction torque in the rig's drive train that the
  motor also has to overcome); no DEM rerun is needed. Output transforms must be affine per
  sample so they commute with the loop's bin averaging.

Adding an effect is one :class:`Effect` entry in :data:`CATALOGUE`.

Effects (``applies to``):

``cohesion`` (wheel, triaxial)
    SJKR cohesion energy density ``contact.cohesion_energy_density_Jm3`` (J/m3): a cohesive
    (e.g. cemented or moist) soil. OFF = 0.
``rolling_resistance`` (wheel, triaxial)
    Rolling friction ``contact.rolling_friction`` (EPSD2 model): the usual DEM proxy of grain
    angularity, which spheres lack. OFF = 0 (and ``rolling_model = "off"``).
``elongated_grains`` (wheel)
    Grains as rigid two-sphere clumps (``grains.shape = {kind = "multisphere", n_spheres = 2}``)
    with aspect ratio ``aspect_ratio`` (length / width). Interlocking of elongated grains.
    OFF = 1 (spheres). Fill and wheel decks integrate clumps with ``fix multisphere`` (clumps stay
    rigid through a dig); the triaxial cell refuses them for now, so it is a wheel-only candidate.
``bed_compaction`` (wheel, triaxial)
    The soil's packing, set the way the fill sets it: by the friction grains have while they are
    poured and settle (lower = denser; see README "Compaction"). Wheel: ``bed.fill_friction``;
    triaxial: ``triaxial.consolidation_friction``. Parameter ``pour_friction``; OFF = pouring with
    the contact friction. Every run's measured bulk density (``fill/bed.json``) is reported with
    it. Fitting the pouring friction directly (one fill per run) rather than a target density
    (several calibration fills per run) keeps the loop at one fill per DEM run.
``dense_layer_at_depth`` (wheel)
    A dense sublayer (``bed.layers``: a bottom layer poured at ``dense_fill_friction``, default 0,
    i.e. near random close packing) whose top lies ``depth_m`` below the surface, under the
    study's loose soil: a hard substrate or compacted horizon the wheel runs into.
    OFF = no sublayer (depth = the whole bed).
``rig_friction_torque`` (wheel; apparatus)
    A constant drive / bearing friction torque ``T_rig_Nm`` that the rig's motor torque sensor
    reads on top of the soil's torque. Output effect: the model torque channel gets ``+ T_rig``.
    Bounds scale with the measured torque (``0 .. 0.8 x`` its 99th percentile of ``|torque|``).
"""
from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import pandas as pd

from regomech.errors import ConfigError
from regomech.util import get_dotted, set_dotted

__all__ = ["Param", "Effect", "CATALOGUE", "get_effect", "effects_for", "kind_of"]

StudyDict = dict[str, Any]


def kind_of(study_dict: Mapping[str, Any]) -> str:
    """The experiment kind a study dict runs: 'wheel' or 'triaxial' (from its steps)."""
    steps = list(study_dict.get("steps") or ())
    if "wheel" in steps:
        return "wheel"
    if "triaxial" in steps:
        return "triaxial"
    raise ConfigError(f"study steps {steps} run neither a wheel dig nor a triaxial test")


@dataclass(frozen=True)
class Param:
    """One parameter of an effect.

    ``lo``/``hi`` are the bounds of the fit; ``off`` the value that switches the effect off (a
    number, or a callable of the study dict, e.g. "the contact friction"). ``design`` are the
    fractions of the way from ``off`` to the bound farthest from it at which the loop runs its
    two design points (see ``toward``). ``scale_channel``: the bounds are multiples of the 99th percentile of
    ``|measured channel|`` (for effects in the units of a measured channel); ``scale_field``:
    they are multiples of a study field (e.g. a depth as a fraction of the bed height).
    """

    name: str
    unit: str
    lo: float
    hi: float
    off: float | Callable[[Mapping[str, Any]], float]
    description: str = ""
    design: tuple[float, ...] = (0.4, 1.0)
    scale_channel: str | None = None
    scale_field: str | None = None
    toward: str = "far"  # "lo" | "hi" | "far": which bound the design points head for

    def design_values(self, off: float, lo: float, hi: float) -> list[float]:
        """The design points: ``design`` fractions of the way from ``off`` toward a bound."""
        if self.toward == "lo":
            end = lo
        elif self.toward == "hi":
            end = hi
        else:
            end = lo if abs(lo - off) > abs(hi - off) else hi
        return [off + f * (end - off) for f in self.design]

    def off_value(self, study_dict: Mapping[str, Any]) -> float:
        return float(self.off(study_dict)) if callable(self.off) else float(self.off)


@dataclass(frozen=True)
class Effect:
    """A named model extension, OFF in the baseline.

    ``apply(study_dict, values) -> study_dict`` changes study fields the deck templates render
    (a DEM rerun is needed); ``apply_output(frame, values) -> frame`` transforms model channels
    (no rerun). ``kinds`` lists the experiments it applies to; ``soil`` says whether it is a
    property of the soil (carried over to the other test by the loop) or of the apparatus.
    ``settings`` are fixed values the fit does not touch (documented defaults).
    """

    name: str
    description: str
    kinds: tuple[str, ...]
    params: tuple[Param, ...]
    apply: Callable[[StudyDict, Mapping[str, float]], StudyDict] | None = None
    apply_output: Callable[[pd.DataFrame, Mapping[str, float]], pd.DataFrame] | None = None
    soil: bool = True
    declared_by: tuple[str, ...] = ()  # study fields whose declaration in the conditions makes it inapplicable
    settings: Mapping[str, Any] = field(default_factory=dict)

    @property
    def needs_dem(self) -> bool:
        return self.apply is not None

    def key(self, param: str) -> str:
        """Name of a parameter in the loop's parameter vectors: ``effect:param``."""
        return f"{self.name}:{param}"

    def applicable(self, kind: str, conditions: Mapping[str, Any]) -> tuple[bool, str]:
        """Whether the effect can be a candidate for this experiment, and why not."""
        if kind not in self.kinds:
            return False, f"does not apply to a {kind} test (applies to: {', '.join(self.kinds)})"
        for dotted in self.declared_by:
            if get_dotted(conditions, dotted) is not None:
                return False, f"the measurement declares {dotted} (a known condition, not a candidate)"
        return True, ""

    def bounds(
        self, param: Param, channel_scale: Mapping[str, float] | None = None,
        study_dict: Mapping[str, Any] | None = None,
    ) -> tuple[float, float]:
        """The fit bounds of ``param`` (scaled by the measured channel or study field it names)."""
        lo, hi = param.lo, param.hi
        if param.scale_channel is not None:
            s = (channel_scale or {}).get(param.scale_channel)
            if s is None or not math.isfinite(s) or s <= 0:
                raise ConfigError(f"effect {self.name}: no measured {param.scale_channel} to scale its bounds")
            lo, hi = lo * s, hi * s
        if param.scale_field is not None:
            f = get_dotted(study_dict or {}, param.scale_field)
            if f is None:
                raise ConfigError(f"effect {self.name}: the study has no {param.scale_field} to scale its bounds")
            lo, hi = lo * float(f), hi * float(f)
        return float(lo), float(hi)

    def off_values(self, study_dict: Mapping[str, Any]) -> dict[str, float]:
        return {p.name: p.off_value(study_dict) for p in self.params}

    def study(self, study_dict: Mapping[str, Any], values: Mapping[str, float]) -> StudyDict:
        """A deep copy of ``study_dict`` with the effect applied (unchanged for output effects)."""
        d = copy.deepcopy(dict(study_dict))
        if self.apply is None:
            return d
        full = {**self.off_values(study_dict), **dict(values)}
        return self.apply(d, full)

    def output(self, frame: pd.DataFrame, values: Mapping[str, float]) -> pd.DataFrame:
        if self.apply_output is None:
            return frame
        return self.apply_output(frame.copy(), values)


# ---------------------------------------------------------------- the catalogue
def _apply_cohesion(d: StudyDict, v: Mapping[str, float]) -> StudyDict:
    set_dotted(d, "contact.cohesion_energy_density_Jm3", float(v["energy_density_Jm3"]))
    return d


def _apply_rolling(d: StudyDict, v: Mapping[str, float]) -> StudyDict:
    mu_r = float(v["rolling_friction"])
    model = get_dotted(d, "contact.rolling_model", "epsd2")
    if mu_r > 0 and model == "off":
        set_dotted(d, "contact.rolling_model", "epsd2")
    set_dotted(d, "contact.rolling_friction", mu_r)
    return d


def _apply_elongated(d: StudyDict, v: Mapping[str, float]) -> StudyDict:
    a = float(v["aspect_ratio"])
    if a <= 1.0 + 1e-9:
        set_dotted(d, "grains.shape", {"kind": "sphere"})
    else:
        set_dotted(d, "grains.shape", {"kind": "multisphere", "n_spheres": 2, "aspect_ratio": max(1.05, min(a, 2.0))})
    return d


def _pour_field(d: Mapping[str, Any]) -> str:
    return "bed.fill_friction" if kind_of(d) == "wheel" else "triaxial.consolidation_friction"


def _pour_off(d: Mapping[str, Any]) -> float:
    v = get_dotted(d, _pour_field(d))
    return float(v) if v is not None else float(get_dotted(d, "contact.friction", 0.5))


def _apply_compaction(d: StudyDict, v: Mapping[str, float]) -> StudyDict:
    mu = float(v["pour_friction"])
    if abs(mu - _pour_off(d)) <= 1e-12:
        return d  # off: poured with the contact friction, as the baseline
    if kind_of(d) == "wheel":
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


def _depth_off(d: Mapping[str, Any]) -> float:
    return float(get_dotted(d, "bed.fill_height_m", 0.1))


def _apply_dense_layer(d: StudyDict, v: Mapping[str, float]) -> StudyDict:
    bed = d.setdefault("bed", {})
    h = float(bed.get("fill_height_m", 0.1))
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


def _rig_output(frame: pd.DataFrame, v: Mapping[str, float]) -> pd.DataFrame:
    if "torque_Nm" in frame.columns:
        frame["torque_Nm"] = frame["torque_Nm"] + float(v["T_rig_Nm"])
    return frame


DENSE_LAYER_FILL_FRICTION = 0.0

CATALOGUE: dict[str, Effect] = {
    e.name: e
    for e in (
        Effect(
            name="cohesion",
            description="SJKR cohesion between grains (cemented or moist soil): contact.cohesion_energy_density_Jm3",
            kinds=("wheel", "triaxial"),
            params=(Param("energy_density_Jm3", "J/m3", 0.0, 4.0e5, 0.0, "SJKR cohesion energy density",
                           design=(0.35, 0.8)),),  # 5e5 J/m3 on 5 MPa grains no longer settles in the fill
            # (config.check_cohesion refuses it: above 4.5e5 J/m3 at 5 MPa)
            apply=_apply_cohesion,
            declared_by=("contact.cohesion_energy_density_Jm3",),
        ),
        Effect(
            name="rolling_resistance",
            description="rolling friction between grains (EPSD2), the DEM proxy of grain angularity: contact.rolling_friction",
            kinds=("wheel", "triaxial"),
            params=(Param("rolling_friction", "-", 0.0, 0.5, 0.0, "coefficient of rolling friction"),),
            apply=_apply_rolling,
            declared_by=("contact.rolling_friction",),
        ),
        Effect(
            name="elongated_grains",
            description="elongated grains as rigid two-sphere clumps with an aspect ratio: grains.shape multisphere",
            kinds=("wheel",),  # the triaxial cell refuses clumps for now (regomech.experiments.triaxial); add it back then
            params=(Param("aspect_ratio", "-", 1.1, 1.8, 1.0, "clump length / width", design=(0.5, 0.9)),),
            apply=_apply_elongated,
            declared_by=("grains.shape",),
        ),
        Effect(
            name="bed_compaction",
            description="denser packing of the soil, by its pouring friction: bed.fill_friction (wheel) or "
            "triaxial.consolidation_friction (triaxial); lower = denser",
            kinds=("wheel", "triaxial"),
            params=(
                Param("pour_friction", "-", 0.0, 1.0, _pour_off, "friction while the soil is poured and settles",
                      design=(0.5, 1.0), toward="lo"),
            ),
            apply=_apply_compaction,
            declared_by=("bed.target_bulk_density_kgm3", "bed.target_porosity", "bed.fill_friction",
                         "bed.layers", "triaxial.consolidation_friction"),
        ),
        Effect(
            name="dense_layer_at_depth",
            description="a dense sublayer (poured at friction 0) whose top lies depth_m below the surface: bed.layers",
            kinds=("wheel",),
            params=(
                Param("depth_m", "m", 0.2, 0.85, _depth_off, "depth of the top of the dense layer below the surface",
                      design=(0.4, 0.7), scale_field="bed.fill_height_m", toward="lo"),
            ),
            apply=_apply_dense_layer,
            declared_by=("bed.layers", "bed.target_bulk_density_kgm3", "bed.target_porosity"),
            settings={"dense_fill_friction": DENSE_LAYER_FILL_FRICTION},
        ),
        Effect(
            name="rig_friction_torque",
            description="apparatus: a constant drive/bearing friction torque read by the motor torque sensor "
            "on top of the soil torque (model torque + T_rig; no DEM rerun)",
            kinds=("wheel",),
            params=(
                Param("T_rig_Nm", "N m", 0.0, 0.8, 0.0, "friction torque of the rig's drive", scale_channel="torque_Nm"),
            ),
            apply_output=_rig_output,
            soil=False,
        ),
    )
}


def get_effect(name: str) -> Effect:
    try:
        return CATALOGUE[name]
    except KeyError:
        raise ConfigError(f"unknown effect {name!r}; the catalogue has: {', '.join(CATALOGUE)}") from None


def effects_for(kind: str) -> list[Effect]:
    """Every catalogue effect that applies to a kind of experiment, in catalogue order."""
    return [e for e in CATALOGUE.values() if kind in e.kinds]
