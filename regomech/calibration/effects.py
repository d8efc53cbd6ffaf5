"""Catalogue of model extensions ("effects") the measurement loop can add to a baseline model.

Every effect is named, documented, declares the measurement kinds it acts on (``wheel``,
``triaxial``, ``slip_curve``; :data:`MEASUREMENT_KINDS`) with the reason it does not act on the
others, and carries its parameters with bounds and design magnitudes (``Param.design``: the
fractions of the way from the start value toward a bound at which the loop runs its design
points). It acts in one of two ways:

- through the deck templates: :meth:`Effect.study` changes fields of a study dict that the
  templates render (contact coefficients, grain shape, bed layers and their pair cohesion,
  pouring friction); a DEM run is needed to see its consequence;
- on the model's output: :meth:`Effect.output` transforms the model's channels (an apparatus
  effect outside the soil: a drive friction torque, a sensor offset, a load that varies with
  slip); no DEM rerun is needed. Output transforms are affine per sample (a per-sample factor
  and offset), so they commute with the loop's bin averaging.

**Priors, not switches.** A parameter starts from the value the study declares (its
``start_field``, e.g. ``contact.rolling_friction``), or the study's default where nothing is
declared: "rolling friction 0.1" makes 0.1 the start of ``rolling_resistance``, and the effect
stays a candidate. A declaration removes a candidate only where a prior fixes it (``sd = 0``,
:mod:`regomech.calibration.priors`), a tie makes it follow another field, or it conflicts with
how the effect is built (``excluded_by``: e.g. a declared target bulk density fixes the packing).

Adding an effect is one :class:`Effect` entry in :data:`CATALOGUE`; the catalogue's entries and
their kinds are listed in the README ("Effect catalogue"). :func:`considered` gives every effect
with whether it applies to a set of measurement kinds and why (the report's list).
"""
from __future__ import annotations

import copy
import math
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import pandas as pd

from regomech.errors import ConfigError
from regomech.util import get_dotted
from regomech.calibration.effect_transforms import (
    DENSE_LAYER_FILL_FRICTION, LOAD_SINKAGE_EXPONENT, MEASUREMENT_KINDS, StudyDict, apply_cohesion, apply_compaction,
    apply_crust, apply_dense_layer, apply_elongated, apply_rolling, apply_size_scale, apply_wall_friction,
    aspect_start,
    depth_off, dp_offset_output, pour_off, rig_output, rolling_start, sinkage_offset_output, slip_load_output,
    soil_cohesion, start, kind_of, study_default,
)

__all__ = [
    "MEASUREMENT_KINDS", "Param", "Effect", "CATALOGUE", "get_effect", "effects_for", "kind_of", "considered",
    "study_default",
]

@dataclass(frozen=True)
class Param:
    """One parameter of an effect.

    ``lo``/``hi`` are the bounds of the fit; ``off`` the start value (the baseline's: the value
    declared in the study, read by a callable of the study dict, or a number). ``start_field`` is the
    study field the parameter is (its prior, :mod:`regomech.calibration.priors`, is that field's).
    ``design``: the design magnitudes, fractions of the way from the start toward the bound
    ``toward`` names. ``scale_channel``: the bounds are multiples of the 99th percentile of
    ``|measured channel|``; ``scale_field``: multiples of a study field (e.g. the bed height).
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
    start_field: str | None = None

    def design_values(self, off: float, lo: float, hi: float, runs: int | None = None) -> list[float]:
        """The design points: ``design`` fractions of the way from ``off`` toward a bound (``runs``
        of them: :func:`~regomech.calibration.design.design_magnitudes`; default its own)."""
        from regomech.calibration.design import design_magnitudes

        fractions = self.design if runs is None else design_magnitudes(self.design, runs)
        if self.toward == "lo":
            end = lo
        elif self.toward == "hi":
            end = hi
        else:
            end = lo if abs(lo - off) > abs(hi - off) else hi
        return [off + f * (end - off) for f in fractions]

    def off_value(self, study_dict: Mapping[str, Any]) -> float:
        """The start value: declared in the study (or its default), else ``off``."""
        return float(self.off(study_dict)) if callable(self.off) else float(self.off)


@dataclass(frozen=True)
class Effect:
    """A named model extension, at its start value in the baseline.

    ``apply(study_dict, values) -> study_dict`` changes study fields the deck templates render
    (a DEM rerun is needed); ``apply_output(frame, values) -> frame`` transforms model channels
    (no rerun). ``kinds`` lists the measurement kinds it acts on, ``not_for`` why it does not act
    on another kind. ``soil``: a property of the soil (shared across measurements) or of one
    measurement's apparatus. ``excluded_by``: study fields whose declaration conflicts with how the
    effect is built (not a candidate then). ``settings`` are fixed values the fit does not touch.
    ``joint_design``: the parameters act only together (a crust needs a thickness and a cohesion),
    so :meth:`design_points` varies them together. ``separated_by``: the measurement that would tell
    the effect from the free parameters it trades against, said when the data cannot
    (:func:`~regomech.calibration.attribution.confounded_with_free`). ``output_offsets(values) ->
    {channel: offset}``: an output effect that adds constants to channels says so, and is applied to
    the bin vector directly (the loop's fits and bootstrap apply outputs some 10^4 times per loop);
    ``apply_output`` stays its definition, and tests/test_effects.py checks that the two agree.
    """

    name: str
    description: str
    kinds: tuple[str, ...]
    params: tuple[Param, ...]
    apply: Callable[[StudyDict, Mapping[str, float]], StudyDict] | None = None
    apply_output: Callable[[pd.DataFrame, Mapping[str, float]], pd.DataFrame] | None = None
    soil: bool = True
    excluded_by: tuple[str, ...] = ()
    not_for: Mapping[str, str] = field(default_factory=dict)
    settings: Mapping[str, Any] = field(default_factory=dict)
    joint_design: bool = False
    separated_by: str = ""  # what would tell the effect from the free parameters it trades against
    output_offsets: Callable[[Mapping[str, float]], Mapping[str, float]] | None = None

    def __post_init__(self) -> None:
        bad = [k for k in self.kinds if k not in MEASUREMENT_KINDS]
        if bad:
            raise ValueError(f"effect {self.name}: unknown measurement kinds {bad} (known: {MEASUREMENT_KINDS})")

    @property
    def needs_dem(self) -> bool:
        return self.apply is not None

    @property
    def declared_by(self) -> tuple[str, ...]:
        """The study fields the effect's parameters are (their declared values are its start)."""
        return tuple(p.start_field for p in self.params if p.start_field)

    def key(self, param: str) -> str:
        """Name of a parameter in the loop's parameter vectors: ``effect:param``."""
        return f"{self.name}:{param}"

    def param(self, name: str) -> Param:
        for p in self.params:
            if p.name == name:
                return p
        raise ConfigError(f"effect {self.name} has no parameter {name!r} (it has: {', '.join(p.name for p in self.params)})")

    def why_not_for(self, kind: str) -> str:
        """Why the effect does not act on ``kind`` data ('' if it does)."""
        if kind in self.kinds:
            return ""
        why = self.not_for.get(kind, "")
        return f"does not act on {kind} data (acts on: {', '.join(self.kinds)})" + (f": {why}" if why else "")

    def applicable(
        self, kind: str, conditions: Mapping[str, Any], fixed: Collection[str] = (),
        tied: Mapping[str, str] | None = None,
    ) -> tuple[bool, str]:
        """Whether the effect can be a candidate for a ``kind`` measurement, and why not.

        A value ``conditions`` declares for one of its parameters is its start, not a reason to
        drop it. It is dropped when a parameter's field is in ``fixed`` (a prior with sd 0), is
        tied to another field (``tied``: field -> the field it follows), or ``conditions`` declare
        a field in ``excluded_by``."""
        if kind not in self.kinds:
            return False, self.why_not_for(kind)
        for dotted in self.excluded_by:
            if get_dotted(conditions, dotted) is not None:
                return False, f"the measurement declares {dotted}, which fixes what this effect would change"
        for p in self.params:
            if p.start_field and p.start_field in fixed:
                return False, f"{p.start_field} is fixed by its prior (sd = 0): not a candidate"
            if p.start_field and tied and p.start_field in tied:
                return False, f"{p.start_field} is tied to {tied[p.start_field]} ([ties]): it follows that field"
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
                f = study_default(param.scale_field)
            if f is None:
                raise ConfigError(f"effect {self.name}: the study has no {param.scale_field} to scale its bounds")
            lo, hi = lo * float(f), hi * float(f)
        return float(lo), float(hi)

    def off_values(self, study_dict: Mapping[str, Any]) -> dict[str, float]:
        return {p.name: p.off_value(study_dict) for p in self.params}

    def design_points(
        self, study_dict: Mapping[str, Any], channel_scale: Mapping[str, float] | None = None,
        start: Mapping[str, float] | None = None, bounds: Mapping[str, tuple[float, float]] | None = None,
        runs: int | None = None,
    ) -> list[dict[str, float]]:
        """The effect's design runs, each a full ``{param: value}``: one parameter at a time from the
        start (a star), or, for a ``joint_design`` effect, all parameters at their k-th design
        magnitude together plus, per parameter, its last magnitude with the others at their first.
        ``start`` and ``bounds`` (per parameter) replace the study's start and the effect's bounds
        (the loop's: a prior's value, the sidecar's and the prior's bounds); ``runs`` the design
        runs per parameter (the loop's design size; default each parameter's own magnitudes)."""
        start = {**self.off_values(study_dict), **dict(start or {})}
        lims = {p.name: (bounds or {}).get(p.name) or self.bounds(p, channel_scale, study_dict) for p in self.params}
        values = {p.name: p.design_values(start[p.name], *lims[p.name], runs) for p in self.params}
        if not self.joint_design:
            return [{**start, p.name: v} for p in self.params for v in values[p.name]]
        n = min(len(v) for v in values.values())
        points = [{p.name: values[p.name][k] for p in self.params} for k in range(n)]
        for p in self.params:
            pt = {q.name: values[q.name][0] for q in self.params}
            pt[p.name] = values[p.name][-1]
            if pt not in points:
                points.append(pt)
        return points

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


_NO_CELL_LAYERS = "the triaxial cell drops bed layers (one soil type; regomech.experiments.triaxial)"
_NO_CELL_WALL_FRICTION = "the triaxial cell's walls are frictionless by design (regomech.experiments.triaxial)"
_NOT_THIS_RIG = "a sensor of another rig"

CATALOGUE: dict[str, Effect] = {
    e.name: e
    for e in (
        Effect(
            name="cohesion",
            description="SJKR cohesion between grains (cemented or moist soil): contact.cohesion_energy_density_Jm3",
            kinds=("wheel", "triaxial", "slip_curve"),
            params=(Param("energy_density_Jm3", "J/m3", 0.0, 4.0e5, start("contact.cohesion_energy_density_Jm3"),
                          "SJKR cohesion energy density", design=(0.35, 0.8),
                          start_field="contact.cohesion_energy_density_Jm3"),),
            # 5e5 J/m3 on 5 MPa grains no longer settles in the fill (check_cohesion refuses it above 4.5e5)
            apply=apply_cohesion,
        ),
        Effect(
            name="rolling_resistance",
            description="rolling friction between grains (EPSD2), the DEM proxy of grain angularity: contact.rolling_friction",
            kinds=("wheel", "triaxial", "slip_curve"),
            params=(Param("rolling_friction", "-", 0.0, 0.5, rolling_start, "coefficient of rolling friction",
                          start_field="contact.rolling_friction"),),
            apply=apply_rolling,
        ),
        Effect(
            name="elongated_grains",
            description="elongated grains as rigid two-sphere clumps with an aspect ratio: grains.shape multisphere",
            kinds=("wheel", "slip_curve"),
            params=(Param("aspect_ratio", "-", 1.1, 1.8, aspect_start, "clump length / width", design=(0.5, 0.9),
                          start_field="grains.shape.aspect_ratio"),),
            apply=apply_elongated,
            not_for={"triaxial": "not offered on triaxial data yet: clumps run in the cell, but a clump cell costs about 1.4x "
                      "a sphere cell and no triaxial loop case has been checked with this effect"},
        ),
        Effect(
            name="bed_compaction",
            description="denser packing of the soil, by its pouring friction: bed.fill_friction (wheel, slip curve) or "
            "triaxial.consolidation_friction (triaxial); lower = denser",
            kinds=("wheel", "triaxial", "slip_curve"),
            params=(
                Param("pour_friction", "-", 0.0, 1.0, pour_off, "friction while the soil is poured and settles",
                      design=(0.5, 1.0), toward="lo"),
            ),
            apply=apply_compaction,
            separated_by="the prepared bed's bulk density measured beside the test ([states] bed_bulk_density_kgm3; for a "
            "cell, consolidated_void_ratio)",
            excluded_by=("bed.target_bulk_density_kgm3", "bed.target_porosity", "bed.fill_friction",
                         "bed.layers", "triaxial.consolidation_friction"),
        ),
        Effect(
            name="dense_layer_at_depth",
            description="a dense sublayer (poured at friction 0) whose top lies depth_m below the surface: bed.layers",
            kinds=("wheel", "slip_curve"),
            params=(
                Param("depth_m", "m", 0.2, 0.85, depth_off, "depth of the top of the dense layer below the surface",
                      design=(0.4, 0.7), scale_field="bed.fill_height_m", toward="lo"),
            ),
            apply=apply_dense_layer,
            excluded_by=("bed.layers", "bed.target_bulk_density_kgm3", "bed.target_porosity"),
            settings={"dense_fill_friction": DENSE_LAYER_FILL_FRICTION},
            not_for={"triaxial": _NO_CELL_LAYERS},
        ),
        Effect(
            name="crust",
            description="a cohesive crust: the top thickness_m of the bed with cohesion within it only (bed.layers "
            "'crust' and bed.pair_cohesion: crust-soil the weaker own cohesion)",
            kinds=("wheel", "slip_curve"),
            params=(
                Param("thickness_m", "m", 0.1, 0.6, 0.0, "thickness of the crust", design=(0.4, 0.8),
                      scale_field="bed.fill_height_m", toward="hi"),
                Param("cohesion_energy_density_Jm3", "J/m3", 0.0, 4.0e5, soil_cohesion,
                      "SJKR cohesion within the crust", design=(0.35, 0.8)),
            ),
            apply=apply_crust,
            joint_design=True,
            not_for={"triaxial": _NO_CELL_LAYERS},
        ),
        Effect(
            name="wall_friction",
            description="the wheel's and the box walls' friction with the grains as its own parameter: contact.wall_friction",
            kinds=("wheel", "slip_curve"),
            params=(Param("friction", "-", 0.0, 1.2, start("contact.wall_friction", 0.5), "grain-wall and grain-wheel friction",
                          design=(0.5, 1.0), start_field="contact.wall_friction"),),
            apply=apply_wall_friction,
            not_for={"triaxial": _NO_CELL_WALL_FRICTION},
        ),
        Effect(
            name="grain_size_scale",
            description="the grains' size, the coarse-graining scale of the DEM soil: every radius in grains.size x scale "
            "(mass fractions and spread kept; the time step follows the smallest grain)",
            kinds=("wheel", "triaxial", "slip_curve"),
            params=(Param("scale", "-", 0.8, 1.25, 1.0, "factor on every grain radius", design=(0.5, 0.9)),),
            apply=apply_size_scale,
        ),
        Effect(
            name="rig_friction_torque",
            description="apparatus: a constant drive/bearing friction torque read by the motor torque sensor "
            "on top of the soil torque (model torque + T_rig; no DEM rerun)",
            kinds=("wheel", "slip_curve"),
            params=(
                Param("T_rig_Nm", "N m", 0.0, 0.8, 0.0, "friction torque of the rig's drive", scale_channel="torque_Nm"),
            ),
            apply_output=rig_output,
            output_offsets=lambda v: {"torque_Nm": float(v["T_rig_Nm"])},
            soil=False,
            not_for={"triaxial": "a triaxial cell has no drive torque"},
        ),
        Effect(
            name="drawbar_pull_offset",
            description="apparatus: a constant offset of the drawbar-pull sensor (model drawbar pull + offset)",
            kinds=("slip_curve",),
            params=(Param("offset_N", "N", -0.2, 0.2, 0.0, "drawbar-pull sensor offset", design=(0.5, 1.0),
                          scale_channel="drawbar_pull_N"),),
            apply_output=dp_offset_output,
            output_offsets=lambda v: {"drawbar_pull_N": float(v["offset_N"])},
            soil=False,
            not_for={"wheel": "a wheel dig on an arm measures no drawbar pull", "triaxial": _NOT_THIS_RIG},
        ),
        Effect(
            name="sinkage_offset",
            description="apparatus: a constant offset of the sinkage zero (model sinkage + offset)",
            kinds=("wheel", "slip_curve"),
            params=(Param("offset_m", "m", -0.3, 0.3, 0.0, "sinkage zero offset", design=(0.5, 1.0),
                          scale_channel="sinkage_m"),),
            apply_output=sinkage_offset_output,
            output_offsets=lambda v: {"sinkage_m": float(v["offset_m"])},
            soil=False,
            not_for={"triaxial": "a triaxial test has no sinkage"},
        ),
        Effect(
            name="slip_dependent_load",
            description="apparatus: a normal load linear in slip, W(i) = W (1 + load_slope i); forces and torque "
            "scale with the load, sinkage as load^(2/3)",
            kinds=("slip_curve",),
            params=(Param("load_slope", "1/slip", -0.5, 0.5, 0.0, "relative load change per unit slip", design=(0.5, 1.0)),),
            apply_output=slip_load_output,
            soil=False,
            settings={"sinkage_exponent": LOAD_SINKAGE_EXPONENT},
            not_for={"wheel": "a wheel dig has no slip axis", "triaxial": _NOT_THIS_RIG},
        ),
    )
}


def get_effect(name: str) -> Effect:
    try:
        return CATALOGUE[name]
    except KeyError:
        raise ConfigError(f"unknown effect {name!r}; the catalogue has: {', '.join(CATALOGUE)}") from None


def effects_for(kind: str) -> list[Effect]:
    """Every catalogue effect that acts on a kind of measurement, in catalogue order."""
    return [e for e in CATALOGUE.values() if kind in e.kinds]


def considered(
    kinds: Iterable[str], conditions: Mapping[str, Any] | None = None, fixed: Collection[str] = (),
    tied: Mapping[str, str] | None = None, exclude: Collection[str] = (), channels: Collection[str] | None = None,
) -> list[tuple[Effect, bool, str]]:
    """Every catalogue effect with whether it is a candidate for measurements of ``kinds`` and why.

    An effect applies when it acts on at least one of the kinds and nothing drops it there
    (:meth:`Effect.applicable` with ``conditions``, the prior-fixed fields ``fixed`` and the ties
    ``tied``; ``exclude``: names the user excluded; ``channels``: the measured channels, where
    given, for effects whose bounds scale with a channel). The reason of an applicable effect names
    the kinds it acts on; of another, why not (per kind, joined by '; ')."""
    kinds = list(dict.fromkeys(kinds))
    bad = [k for k in kinds if k not in MEASUREMENT_KINDS]
    if bad:
        raise ConfigError(f"unknown measurement kinds {bad} (known: {', '.join(MEASUREMENT_KINDS)})")
    out: list[tuple[Effect, bool, str]] = []
    for e in CATALOGUE.values():
        if e.name in exclude:
            out.append((e, False, "excluded by the user ([effects] exclude)"))
            continue
        missing = [p.scale_channel for p in e.params
                   if channels is not None and p.scale_channel and p.scale_channel not in channels]
        if missing:
            out.append((e, False, f"the measurements have no {', '.join(missing)} channel (it acts on that channel)"))
            continue
        acts: list[str] = []
        why: list[str] = []
        for k in kinds:
            ok, reason = e.applicable(k, conditions or {}, fixed, tied)
            if ok:
                acts.append(k)
            else:
                why.append(reason)
        if acts:
            out.append((e, True, f"acts on {', '.join(acts)} data"))
        else:
            out.append((e, False, "; ".join(dict.fromkeys(why)) or "no measurement kinds given"))
    return out
