"""Priors and ties of a measurement's model: what the modeller believes of a parameter, not a switch.

TOML (a measurement sidecar, next to ``[conditions]``)::

    [priors]
    "contact.rolling_friction" = { value = 0.1, sd = 0.05 }        # believed 0.1, may differ
    "contact.friction" = { value = 0.5, sd = 0.1, lo = 0.3, hi = 0.7 }   # truncated to [lo, hi]
    "contact.cohesion_energy_density_Jm3" = { value = 0.0, sd = 0.0 }    # fixed (or fixed = true)
    "sinkage_offset:offset_m" = { value = 0.0, sd = 0.001 }        # an effect's parameter

    [ties]
    "walls.friction" = "contact.friction"                          # wall friction = grain friction
    "contact.wall_friction" = { to = "contact.friction", factor = 0.8 }

A prior's key is a study field (dotted, as in ``[conditions]``) or an effect parameter
(``effect:param``, :mod:`regomech.calibration.effects`); ``walls.friction`` is an alias of
``contact.wall_friction``. ``value`` is the centre and the effect's start; ``sd`` >= 0 its
standard deviation (0 or ``fixed = true``: the value is fixed and the effect that moves the field
is no candidate); optional ``lo``/``hi`` truncate it (``lo <= value <= hi``). A tie makes a field
follow another: ``field = factor x target`` (factor 1 by default); a tied field has no prior of
its own, ties do not chain into cycles, and a field cannot be tied to itself.

The loop uses :func:`read_priors` on the sidecar's tables, :func:`apply_priors` to put the values
into the model study (declared values first, then ties), :meth:`Priors.fixed_fields` and
:attr:`Priors.ties` for :func:`regomech.calibration.effects.considered`,
:func:`params_penalty` (per key :func:`prior_of_key`) for the objective and :func:`prior_bounds` to keep a
fit within the prior's support.
"""
from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from regomech.errors import ConfigError
from regomech.util import get_dotted, set_dotted
from regomech.calibration.effects import CATALOGUE, Effect, study_default

__all__ = ["ALIASES", "Prior", "Tie", "Priors", "read_priors", "apply_ties", "apply_priors", "effect_prior", "prior_of_key",
           "params_penalty", "prior_bounds"]

#: Readable names of study fields accepted in [priors] and [ties].
ALIASES = {"walls.friction": "contact.wall_friction", "wheel.friction": "contact.wall_friction"}
_PRIOR_KEYS = {"value", "sd", "lo", "hi", "fixed"}
_TIE_KEYS = {"to", "factor"}
#: Fields of variants the default study does not hold (checked by the study's validation).
_VARIANT_PREFIXES = ("grains.shape.", "grains.size.", "bed.layers.", "bed.pair_cohesion.")


@dataclass(frozen=True)
class Prior:
    """A Gaussian prior ``value`` +- ``sd`` on ``field``, truncated to [lo, hi]; ``sd`` = 0 is fixed."""

    field: str
    value: float
    sd: float
    lo: float = -math.inf
    hi: float = math.inf

    @property
    def fixed(self) -> bool:
        return self.sd == 0.0

    def penalty(self, x: float) -> float:
        """((x - value) / sd)^2, the prior's chi-square term (inf outside [lo, hi]; 0 if fixed at x)."""
        if not (self.lo <= x <= self.hi):
            return math.inf
        if self.fixed:
            return 0.0 if x == self.value else math.inf
        return ((x - self.value) / self.sd) ** 2

    def describe(self) -> str:
        if self.fixed:
            return f"{self.field} = {self.value:g} (fixed)"
        trunc = f" in [{self.lo:g}, {self.hi:g}]" if math.isfinite(self.lo) or math.isfinite(self.hi) else ""
        return f"{self.field} = {self.value:g} +- {self.sd:g}{trunc}"


@dataclass(frozen=True)
class Tie:
    """``field`` follows ``to``: field = factor x to."""

    field: str
    to: str
    factor: float = 1.0

    def describe(self) -> str:
        return f"{self.field} = {self.to}" if self.factor == 1.0 else f"{self.field} = {self.factor:g} x {self.to}"


@dataclass(frozen=True)
class Priors:
    """A measurement's priors and ties, validated (:func:`read_priors`)."""

    priors: Mapping[str, Prior] = field(default_factory=dict)
    tie_list: tuple[Tie, ...] = ()

    @property
    def ties(self) -> dict[str, str]:
        """Tied field -> the field it follows."""
        return {t.field: t.to for t in self.tie_list}

    def prior(self, key: str) -> Prior | None:
        return self.priors.get(ALIASES.get(key, key))

    def fixed_fields(self) -> set[str]:
        """Fields and effect parameters whose prior fixes them (sd = 0)."""
        return {k for k, p in self.priors.items() if p.fixed}

    def penalty(self, values: Mapping[str, float]) -> float:
        """The sum of the prior terms of ``values`` (keys: study fields or ``effect:param``); keys
        without a prior add nothing."""
        total = 0.0
        for k, x in values.items():
            p = self.prior(k)
            if p is not None:
                total += p.penalty(float(x))
        return total


def _field_name(key: Any, where: str) -> str:
    if not isinstance(key, str) or not key:
        raise ConfigError(f"{where}: a key must be a study field name (dotted) or effect:param, got {key!r}")
    return ALIASES.get(key, key)


def _check_target(name: str, where: str) -> None:
    """A study field with a numeric default, or a known ``effect:param``."""
    if ":" in name:
        eff, par = name.split(":", 1)
        if eff not in CATALOGUE:
            raise ConfigError(f"{where}: unknown effect {eff!r} (the catalogue has: {', '.join(CATALOGUE)})")
        try:
            CATALOGUE[eff].param(par)
        except ConfigError as err:
            raise ConfigError(f"{where}: {err}") from None
        return
    if name.startswith(_VARIANT_PREFIXES):
        return  # a field of a variant (a clump shape, a size law, a layer): the study's validation judges it
    node: Any = study_default("")
    for part in name.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise ConfigError(f"{where}: {name!r} is not a numeric study field")
        node = node[part]
    if isinstance(node, bool) or not (node is None or isinstance(node, (int, float))):
        raise ConfigError(f"{where}: {name!r} is not a numeric study field")


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ConfigError(f"{where} must be a finite number, got {v!r}")
    return float(v)


def _read_prior(key: str, spec: Any, source: str) -> Prior:
    where = f'{source} [priors] "{key}"'
    if isinstance(spec, (int, float)) and not isinstance(spec, bool):
        raise ConfigError(f"{where}: give {{ value = {spec}, sd = ... }} (a bare number is a declaration: put it in [conditions])")
    if not isinstance(spec, Mapping):
        raise ConfigError(f"{where}: must be a table {{ value = ..., sd = ... }}, got {spec!r}")
    unknown = sorted(set(spec) - _PRIOR_KEYS)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed: value, sd, lo, hi, fixed")
    if "value" not in spec:
        raise ConfigError(f"{where}: needs value")
    value = _num(spec["value"], f"{where}.value")
    fixed = spec.get("fixed", False)
    if not isinstance(fixed, bool):
        raise ConfigError(f"{where}.fixed must be true or false, got {fixed!r}")
    if fixed:
        if "sd" in spec and _num(spec["sd"], f"{where}.sd") != 0.0:
            raise ConfigError(f"{where}: fixed = true with sd = {spec['sd']}: give one (sd = 0 is fixed)")
        sd = 0.0
    else:
        if "sd" not in spec:
            raise ConfigError(f"{where}: needs sd (>= 0; 0 fixes the value), or fixed = true")
        sd = _num(spec["sd"], f"{where}.sd")
        if sd < 0:
            raise ConfigError(f"{where}.sd = {sd:g} must be >= 0 (0 fixes the value)")
    lo = _num(spec["lo"], f"{where}.lo") if "lo" in spec else -math.inf
    hi = _num(spec["hi"], f"{where}.hi") if "hi" in spec else math.inf
    if not lo <= value <= hi:
        raise ConfigError(f"{where}: value {value:g} must lie within [lo, hi] = [{lo:g}, {hi:g}]")
    if lo == hi and sd > 0:
        raise ConfigError(f"{where}: lo = hi = {lo:g} leaves no room for sd = {sd:g}")
    name = _field_name(key, where)
    if sd == 0.0 and ":" in name:
        _check_fixed_effect_param(name, value, where)
    return Prior(name, value, sd, lo, hi)


def _check_fixed_effect_param(name: str, value: float, where: str) -> None:
    """A fixed ``effect:param`` removes its effect from the candidates, so the model holds the
    effect's off value; fixing it anywhere else would be silently ignored, and is refused."""
    eff, par = name.split(":", 1)
    if eff not in CATALOGUE:
        return  # _check_target names the unknown effect
    try:
        p = CATALOGUE[eff].param(par)
    except ConfigError:
        return
    if not callable(p.off) and value != float(p.off):
        raise ConfigError(f"{where}: fixing {name} at {value:g} is not supported: a fixed effect parameter takes "
                          f"the effect out of the loop, which then holds its off value {float(p.off):g}; "
                          f"fix it only at {float(p.off):g}, or give a tight sd (a prior keeps the effect a candidate)")


def _read_tie(key: str, spec: Any, source: str) -> Tie:
    where = f'{source} [ties] "{key}"'
    if isinstance(spec, str):
        to, factor = spec, 1.0
    elif isinstance(spec, Mapping):
        unknown = sorted(set(spec) - _TIE_KEYS)
        if unknown or "to" not in spec:
            raise ConfigError(f"{where}: must be a field name or {{ to = \"field\", factor = 1.0 }}; "
                              f"{'unknown key(s) ' + str(unknown) if unknown else 'needs to'}")
        to = spec["to"]
        factor = _num(spec.get("factor", 1.0), f"{where}.factor")
        if factor <= 0:
            raise ConfigError(f"{where}.factor = {factor:g} must be > 0")
    else:
        raise ConfigError(f"{where}: must be a field name or {{ to = \"field\", factor = 1.0 }}, got {spec!r}")
    field_name = _field_name(key, where)
    to = _field_name(to, f"{where}.to")
    if ":" in field_name or ":" in to:
        raise ConfigError(f"{where}: ties join study fields, not effect parameters")
    _check_target(to, f"{where}.to")
    if to == field_name:
        raise ConfigError(f"{where}: a field cannot be tied to itself")
    return Tie(field_name, to, factor)


def read_priors(priors: Mapping[str, Any] | None, ties: Mapping[str, Any] | None = None,
                source: str = "<sidecar>") -> Priors:
    """Validate a sidecar's ``[priors]`` and ``[ties]`` tables; ConfigError naming the key and what is allowed."""
    out: dict[str, Prior] = {}
    for key, spec in (priors or {}).items():
        p = _read_prior(key, spec, source)
        _check_target(p.field, f'{source} [priors] "{key}"')
        if p.field in out:
            raise ConfigError(f'{source} [priors] "{key}": {p.field} has a prior twice (an alias and its field)')
        out[p.field] = p
    tie_list: list[Tie] = []
    for key, spec in (ties or {}).items():
        t = _read_tie(key, spec, source)
        _check_target(t.field, f'{source} [ties] "{key}"')
        if t.field in out:
            raise ConfigError(f'{source} [ties] "{key}": {t.field} has a prior too; a tied field follows {t.to} and has none')
        if any(x.field == t.field for x in tie_list):
            raise ConfigError(f'{source} [ties] "{key}": {t.field} is tied twice')
        tie_list.append(t)
    follows = {t.field: t.to for t in tie_list}
    for start in follows:
        seen = [start]
        node = start
        while node in follows:
            node = follows[node]
            if node in seen:
                raise ConfigError(f"{source} [ties]: the ties form a cycle {' -> '.join(seen + [node])}")
            seen.append(node)
    return Priors(out, tuple(tie_list))


def _order(ties: tuple[Tie, ...]) -> list[Tie]:
    """Ties in an order where a target is set before what follows it."""
    by_field = {t.field: t for t in ties}
    done: list[Tie] = []
    visiting: set[str] = set()

    def visit(t: Tie) -> None:
        if t in done:
            return
        if t.field in visiting:
            raise ConfigError(f"[ties]: cycle through {t.field}")
        visiting.add(t.field)
        if t.to in by_field:
            visit(by_field[t.to])
        visiting.discard(t.field)
        done.append(t)

    for t in ties:
        visit(t)
    return done


def apply_ties(study_dict: Mapping[str, Any], ties: Priors | Mapping[str, Any] | tuple[Tie, ...]) -> dict[str, Any]:
    """A deep copy of ``study_dict`` with every tied field set to factor x its target (the target's
    declared value, or its default). ``ties``: :class:`Priors`, a raw ``[ties]`` table or Tie objects."""
    if isinstance(ties, Priors):
        tie_list = ties.tie_list
    elif isinstance(ties, tuple):
        tie_list = ties
    else:
        tie_list = read_priors(None, ties).tie_list
    d = copy.deepcopy(dict(study_dict))
    for t in _order(tie_list):
        v = get_dotted(d, t.to)
        if v is None:
            v = study_default(t.to)
        if v is None:
            raise ConfigError(f"[ties] {t.field} = {t.to}: the study has no value of {t.to}")
        set_dotted(d, t.field, t.factor * float(v))
    return d


def apply_priors(study_dict: Mapping[str, Any], priors: Priors, conditions: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The model study with the priors' values declared (study fields only; effect parameters start
    from theirs through :func:`effect_prior`), then the ties applied. A field ``conditions`` declares
    with another value than its prior is refused (say it once)."""
    d = copy.deepcopy(dict(study_dict))
    for name, p in priors.priors.items():
        if ":" in name:
            continue
        given = get_dotted(conditions or {}, name)
        if given is not None and float(given) != p.value:
            raise ConfigError(f"[conditions] declares {name} = {given} but [priors] gives {p.value:g}: declare it once")
        set_dotted(d, name, p.value)
    return apply_ties(d, priors)


def effect_prior(effect: Effect, param: str, priors: Priors) -> Prior | None:
    """The prior of an effect's parameter: its own (``effect:param``), else its study field's."""
    own = priors.prior(effect.key(param))
    if own is not None:
        return own
    f = effect.param(param).start_field
    return priors.prior(f) if f else None


def prior_of_key(key: str, priors: Priors) -> Prior | None:
    """The prior of a loop parameter key: a study field, or ``effect:param`` (its own prior, else its field's)."""
    if ":" in key:
        eff, par = key.split(":", 1)
        if eff in CATALOGUE:
            return effect_prior(CATALOGUE[eff], par, priors)
    return priors.prior(key)


def params_penalty(params: Mapping[str, float], priors: Priors) -> float:
    """The priors' chi-square term of a loop parameter vector (keys as :func:`prior_of_key`); keys
    without a prior add nothing. Add it to the likelihood's chi-square."""
    total = 0.0
    for k, x in params.items():
        p = prior_of_key(k, priors)
        if p is not None:
            total += p.penalty(float(x))
    return total


def prior_bounds(prior: Prior | None, lo: float, hi: float, n_sd: float = 4.0) -> tuple[float, float]:
    """Fit bounds within [lo, hi] narrowed to the prior's support: value +- n_sd sd and [prior.lo, prior.hi]."""
    if prior is None:
        return lo, hi
    a = max(lo, prior.lo, prior.value - n_sd * prior.sd)
    b = min(hi, prior.hi, prior.value + n_sd * prior.sd)
    if a > b:
        raise ConfigError(f"prior {prior.describe()} lies outside the fit bounds [{lo:g}, {hi:g}]")
    return a, b
