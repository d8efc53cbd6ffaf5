"""Several measurements, one model: the legs of a joint loop and their joint comparison.

Each measurement (a *leg*) keeps its own base study, conditions and comparison. The model's
parameters are split as follows:

- ``[free]`` fields are study fields; a field free in several measurements is **one** shared
  parameter (bounds: the intersection of the declared ones) and must be a soil field
  (``contact.*``, ``grains.*``, ``bed.*``); any other field belongs to the one measurement that
  frees it (a rig field free in two sidecars is refused: say which rig it belongs to).
- soil effects (DEM reruns; ``Effect.soil``) are shared: one value, applied to every leg whose
  kind the effect acts on;
- apparatus effects (``soil = False``: rig torque, sensor offsets) belong to one measurement:
  each applicable leg gets its own candidate ``<effect>@<measurement name>``, acting on that
  leg's output only.

The likelihood is joint: chi2 is the sum of the legs' chi2, BIC = chi2 + k ln n with n the
total number of bins (points). A leg's error is its own mean NRMSE over channels; the joint
total error is the mean of the legs' errors. Which measurement constrained which parameter is
each leg's share of the Fisher information sum_i (dy_i/dp)^2 / sigma_i^2 at the final
parameters, with dy/dp from the surrogate (:func:`constraint_shares`).
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from regomech.calibration.compare import Comparison, _Series
from regomech.calibration.effects import CATALOGUE, Effect
from regomech.calibration.evaluator import RunOutput
from regomech.calibration.measured import Measured
from regomech.calibration.priors import Prior, Priors, prior_of_key
from regomech.calibration.realisations import Level
from regomech.errors import ConfigError

__all__ = ["Leg", "LegEffect", "JointComparison", "SOIL_PREFIXES", "merge_free", "leg_effect", "combine_legs",
           "constraint_shares", "merge_priors", "key_prior"]

#: study fields that are properties of the soil, shared between the measurements of a joint loop
SOIL_PREFIXES = ("contact.", "grains.", "bed.")
LEG_SEP = "@"


@dataclass
class Leg:
    """One measurement of a joint loop: the data, its base study, model study and comparison."""

    m: Measured
    base: Mapping[str, Any]
    model: dict[str, Any]
    comp: Comparison
    study_source: str = ""

    @property
    def name(self) -> str:
        return self.m.name


@dataclass(frozen=True)
class LegEffect(Effect):
    """An apparatus effect of one measurement (``name`` = ``<effect>@<leg>``)."""

    leg: str = ""
    base_name: str = ""


def leg_effect(e: Effect, leg: str) -> LegEffect:
    """The apparatus effect ``e`` of the measurement ``leg``."""
    kw = {f.name: getattr(e, f.name) for f in fields(e)}
    kw["name"] = f"{e.name}{LEG_SEP}{leg}"
    return LegEffect(**kw, leg=leg, base_name=e.name)


def merge_free(legs: Sequence[Leg]) -> tuple[dict[str, tuple[float, float]], dict[str, list[int]]]:
    """The joint ``[free]`` parameters (key -> bounds) and the legs each one acts on; ConfigError
    for disjoint bounds or a non-soil field free in two measurements."""
    bounds: dict[str, tuple[float, float]] = {}
    where: dict[str, list[int]] = {}
    for i, leg in enumerate(legs):
        for k, (lo, hi) in leg.m.free.items():
            if k in bounds:
                if not k.startswith(SOIL_PREFIXES):
                    raise ConfigError(
                        f"{leg.m.sidecar_path}: free.{k} is also free in {legs[where[k][0]].m.sidecar_path.name}: only a "
                        f"soil field ({', '.join(p + '*' for p in SOIL_PREFIXES)}) is shared between measurements; free a "
                        "rig field in the one measurement it belongs to")
                lo0, hi0 = bounds[k]
                lo, hi = max(lo, lo0), min(hi, hi0)
                if not lo < hi:
                    raise ConfigError(f"{leg.m.sidecar_path}: free.{k} = [{leg.m.free[k][0]:g}, {leg.m.free[k][1]:g}] does "
                                      f"not overlap the bounds [{lo0:g}, {hi0:g}] of the other measurement(s)")
            bounds[k] = (float(lo), float(hi))
            where.setdefault(k, []).append(i)
    names = [leg.name for leg in legs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"measurements of a joint loop need distinct names (the sidecar's name or file stem): {dup}")
    return bounds, where


class JointComparison(Comparison):
    """The legs' comparisons end to end: one bin vector, chi2 summed, errors per leg."""

    def __init__(self, legs: Sequence[Leg]) -> None:  # noqa: D107 - no call to Comparison.__init__: no own bins
        self.legs = list(legs)
        self.m = legs[0].m
        self.offsets: list[int] = []
        self.series: list[_Series] = []
        off = 0
        for leg in self.legs:
            self.offsets.append(off)
            self.series += [replace(s, offset=s.offset + off) for s in leg.comp.series]
            off += leg.comp.size
        self.size = off
        self.meas = np.concatenate([leg.comp.meas for leg in self.legs])
        self.sigma2 = np.concatenate([leg.comp.sigma2 for leg in self.legs])
        self.model_var = np.zeros(self.size)
        self.levels: list[Level] = []
        self.model_noise: dict[str, Any] = {}
        self._refresh()

    def part(self, i: int, y: np.ndarray) -> np.ndarray:
        """Leg ``i``'s slice of a joint vector."""
        return y[self.offsets[i]:self.offsets[i] + self.legs[i].comp.size]

    def leg_at(self, offset: int) -> str:
        """The measurement a joint bin belongs to."""
        i = max(j for j, o in enumerate(self.offsets) if o <= offset)
        return self.legs[i].name

    def _refresh(self) -> None:
        self.model_var = np.concatenate([leg.comp.model_var for leg in self.legs])
        self.levels = [(a + off, b + off, v) for off, leg in zip(self.offsets, self.legs) for a, b, v in leg.comp.levels]
        self.model_noise = {"method": "per measurement", "per_channel": {
            f"{leg.name}/{c}": v for leg in self.legs for c, v in leg.comp.model_noise.get("per_channel", {}).items()},
            "legs": {leg.name: leg.comp.model_noise for leg in self.legs}}

    def bins_of_legs(self, frames: Sequence[Any]) -> np.ndarray:
        return np.concatenate([leg.comp.bins_of(f) for leg, f in zip(self.legs, frames)])

    def apply_outputs(self, y: np.ndarray, outputs: Sequence[tuple[Effect, dict[str, float]]]) -> np.ndarray:
        if not outputs:
            return y
        parts = []
        for i, leg in enumerate(self.legs):
            mine = [(e, v) for e, v in outputs if not isinstance(e, LegEffect) or e.leg == leg.name]
            parts.append(leg.comp.apply_outputs(self.part(i, y), mine))
        return np.concatenate(parts)

    def chi2(self, y: np.ndarray) -> float:
        return float(sum(leg.comp.chi2(self.part(i, y)) for i, leg in enumerate(self.legs)))

    def errors(self, y: np.ndarray) -> dict[str, Any]:
        per = {leg.name: leg.comp.errors(self.part(i, y)) for i, leg in enumerate(self.legs)}
        series = [{**s, "measurement": n} for n, e in per.items() for s in e["series"]]
        channels = {f"{n}/{c}": v for n, e in per.items() for c, v in e["channels"].items()}
        return {"total": float(np.mean([e["total"] for e in per.values()])), "channels": channels, "series": series,
                "ss": float(sum(e["ss"] for e in per.values())),
                "legs": {n: {"total": e["total"], "channels": e["channels"],
                             **({"states": e["states"]} if "states" in e else {})} for n, e in per.items()},
                **({"states": [{**st, "measurement": n} for n, e in per.items() for st in e.get("states", [])]}
                   if any("states" in e for e in per.values()) else {})}

    def set_leg_noise(self, frames: Sequence[Any]) -> None:
        for leg, f in zip(self.legs, frames):
            leg.comp.set_run_noise(f)
        self._refresh()

    def set_model_noise(self, y_ref: np.ndarray, *y_reps: np.ndarray) -> None:
        for i, leg in enumerate(self.legs):
            leg.comp.set_model_noise(self.part(i, y_ref), *(self.part(i, y) for y in y_reps))
        self._refresh()


def combine_legs(params: Mapping[str, float], role: str, outs: Sequence[RunOutput]) -> RunOutput:
    """One joint evaluation from one RunOutput per leg (``summary['legs']`` their case IDs)."""
    ids = [o.case_id for o in outs]
    cid = "j-" + hashlib.sha256(json.dumps(ids).encode()).hexdigest()[:12]
    failed = [f"{o.case_id}: {o.reason.splitlines()[0] if o.reason else 'failed'}" for o in outs if not o.ok]
    return RunOutput(cid, dict(params), outs[0].study, role, not failed, "; ".join(failed), all(o.cached for o in outs),
                     None, {"legs": ids}, outs[0].bed, None)


def constraint_shares(comp: JointComparison, yfun: Callable[[np.ndarray], np.ndarray], keys: Sequence[str],
                      u: np.ndarray, bounds: Sequence[tuple[float, float]]) -> dict[str, dict[str, float]]:
    """Each leg's share of the Fisher information of each parameter at ``u``: sum over the leg's bins
    of dy/dp under the leg's covariance (dy^T C^-1 dy), dy/dp by central differences of ``yfun`` (1 % of the range)."""
    out: dict[str, dict[str, float]] = {}
    for k, key in enumerate(keys):
        lo, hi = bounds[k]
        h = 0.01 * (hi - lo)
        a, b = u.copy(), u.copy()
        a[k], b[k] = max(lo, u[k] - h), min(hi, u[k] + h)
        if not b[k] > a[k]:
            continue
        dy = (yfun(b) - yfun(a)) / (b[k] - a[k])
        info = [leg.comp.quad(comp.part(i, dy)) for i, leg in enumerate(comp.legs)]
        total = sum(info)
        out[key] = {leg.name: (v / total if total > 0 else 0.0) for leg, v in zip(comp.legs, info)}
    return out


def _why_not(e: Effect, m: Measured) -> str:
    """Why ``e`` is not a candidate for ``m`` ('' when it is): as :func:`regomech.calibration.effects.considered`
    with the measurement's priors (a field fixed by sd = 0 or tied; an own parameter fixed)."""
    ok, why = e.applicable(m.kind, m.conditions, m.priors.fixed_fields(), m.priors.ties)
    base = getattr(e, "base_name", "") or e.name
    own = [f"{base}:{p.name}" for p in e.params if (pr := m.priors.prior(f"{base}:{p.name}")) is not None and pr.fixed]
    if ok and own:
        ok, why = False, f"{', '.join(own)} is fixed by its prior (sd = 0): not a candidate"
    if ok and e.name in m.effects.exclude:
        ok, why = False, "excluded by the sidecar ([effects] exclude)"
    missing = [p.scale_channel for p in e.params if p.scale_channel and p.scale_channel not in m.channels]
    if ok and missing:
        ok, why = False, f"the measurement has no {', '.join(missing)} (the channel it acts on)"
    return "" if ok else why


def effect_legs(legs: Sequence[Leg], e: Effect) -> list[int]:
    """The legs a shared (soil) effect acts on: those it is a candidate for."""
    return [i for i, leg in enumerate(legs) if not _why_not(e, leg.m)]


def select_candidates(legs: Sequence[Leg], pool: Sequence[Effect]) -> tuple[list[Effect], list[dict[str, str]]]:
    """The candidate effects of the loop and those left out (with why). One leg: each effect that
    applies to it. Several: a soil effect once, when it applies to one leg at least; an apparatus
    effect once per leg it applies to (:func:`leg_effect`)."""
    cands: list[Effect] = []
    left: list[dict[str, str]] = []
    for e in pool:
        whys = [_why_not(e, leg.m) for leg in legs]
        if len(legs) == 1:
            (cands.append(e) if not whys[0] else left.append({"name": e.name, "reason": whys[0]}))
        elif e.soil:
            if any(not w for w in whys):
                cands.append(e)
            else:
                left.append({"name": e.name, "reason": "; ".join(f"{leg.name}: {w}" for leg, w in zip(legs, whys))})
        else:
            for leg, w in zip(legs, whys):
                (cands.append(leg_effect(e, leg.name)) if not w
                 else left.append({"name": f"{e.name}{LEG_SEP}{leg.name}", "reason": w}))
    for leg in legs:
        for key in leg.m.effects.bounds:
            eff = key.split(":", 1)[0]
            if eff not in CATALOGUE:
                raise ConfigError(f"{leg.m.sidecar_path}: [effects] bounds names unknown effect {eff!r}")
    return cands, left


def merge_priors(legs: Sequence[Leg]) -> Priors:
    """The loop's priors of shared parameters (study fields, soil effects): each leg's, one per key;
    ConfigError where two measurements give one key different priors. An apparatus effect's own
    prior stays its measurement's (:func:`key_prior`)."""
    if len(legs) == 1:
        return legs[0].m.priors
    out: dict[str, Prior] = {}
    for leg in legs:
        for k, p in leg.m.priors.priors.items():
            eff = k.split(":", 1)[0] if ":" in k else ""
            if eff and eff in CATALOGUE and not CATALOGUE[eff].soil:
                continue
            if k in out and out[k] != p:
                raise ConfigError(f"{leg.m.sidecar_path}: [priors] {p.describe()} differs from another measurement's "
                                  f"{out[k].describe()}: a shared parameter has one prior")
            out[k] = p
    return Priors(out, ())


def key_prior(key: str, legs: Sequence[Leg], shared: Priors) -> Prior | None:
    """The prior of a loop parameter: an apparatus effect of one measurement (``<effect>@<leg>:param``)
    takes that measurement's, anything else the shared one."""
    eff, _, par = key.partition(":")
    if par and LEG_SEP in eff:
        base, _, name = eff.partition(LEG_SEP)
        leg = next((g for g in legs if g.name == name), None)
        return prior_of_key(f"{base}:{par}", leg.m.priors) if leg is not None else None
    return prior_of_key(key, shared)
