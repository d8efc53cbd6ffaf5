"""Parameter sweeps: the ``[sweep]`` section of a study expanded into validated cases.

A sweep varies fields of the study by their dotted names (``contact.friction``, ``gravity``,
``wheel.geometry.grouser_height_m``, ``bed.layers.0.thickness_m``)::

    [sweep]
    mode = "grid"                      # list | grid | zip | lhs
    [sweep.parameters]
    "contact.friction" = [0.3, 0.5, 0.7]
    gravity = ["earth", "mars", "moon"]

- ``list``: one parameter, its values in turn;
- ``grid``: the full Cartesian product of every parameter's values (first name slowest);
- ``zip``: equal-length lists varied together (case ``i`` takes value ``i`` of each);
- ``lhs``: a Latin hypercube of ``samples`` points; each parameter gives ``[low, high]``
  bounds, ``seed`` makes it reproducible, names in ``log`` are sampled uniformly in log
  space, and a parameter whose bounds are both integers gets integers.

Unquoted dotted keys (``contact.friction = [...]``, which TOML reads as nested tables) are
accepted as well. Every resolved case is re-validated as a whole study, so a value out of range
names the case and the field. A case's ID is a short hash of its fully resolved study (without
the sweep section): the same study always gets the same ID, whichever sweep produced it.
"""
from __future__ import annotations

import difflib
import itertools
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from regomech.study.models import Study
from regomech.study.load import load_study, study_from_dict
from regomech.util import set_dotted
from regomech.errors import ConfigError
from regomech.study.identity import CASE_ID_HEX, CASE_ID_PREFIX, case_id, fill_key  # noqa: F401  (re-exported)

SweepMode = Literal["list", "grid", "zip", "lhs"]


class SweepSpec(BaseModel):
    """The ``[sweep]`` table of a study file."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: SweepMode = Field(..., description="list | grid | zip | lhs")
    parameters: dict[str, Any] = Field(
        ..., description="dotted field name -> list of values (lhs: [low, high])"
    )
    samples: int | None = Field(None, ge=1, le=100000, description="lhs: number of cases")
    seed: int | None = Field(None, ge=0, lt=2**63, description="lhs: random seed (default 0)")
    log: tuple[str, ...] = Field((), description="lhs: parameters sampled uniformly in log space")

    @model_validator(mode="after")
    def _shape(self) -> "SweepSpec":
        if not self.parameters:
            raise ValueError("no parameters: give at least one under [sweep.parameters]")
        for name, values in self.parameters.items():
            if not isinstance(values, list):
                raise ValueError(f"parameter {name!r}: expected a list of values, got {values!r}")
            if not values:
                raise ValueError(f"parameter {name!r}: the list of values is empty")
        n = len(self.parameters)
        if self.mode == "list" and n != 1:
            raise ValueError(f"mode 'list' varies one parameter, got {n}: use 'grid' or 'zip' for several")
        if self.mode == "zip":
            lengths = {name: len(v) for name, v in self.parameters.items()}
            if len(set(lengths.values())) > 1:
                raise ValueError(f"mode 'zip' needs lists of equal length, got {lengths}")
        if self.mode != "lhs":
            extra = [k for k in ("samples", "seed") if getattr(self, k) is not None]
            if self.log:
                extra.append("log")
            if extra:
                raise ValueError(f"{', '.join(extra)} only apply to mode 'lhs'")
        else:
            if self.samples is None:
                raise ValueError("mode 'lhs' needs samples (the number of cases)")
            for name, bounds in self.parameters.items():
                ok = (
                    len(bounds) == 2
                    and all(isinstance(b, (int, float)) and not isinstance(b, bool) for b in bounds)
                    and all(math.isfinite(b) for b in bounds)
                )
                if not ok:
                    raise ValueError(f"parameter {name!r}: mode 'lhs' needs [low, high] numbers, got {bounds!r}")
                if not bounds[0] < bounds[1]:
                    raise ValueError(f"parameter {name!r}: low {bounds[0]} must be below high {bounds[1]}")
                if name in self.log and bounds[0] <= 0:
                    raise ValueError(f"parameter {name!r}: log sampling needs positive bounds, got {bounds!r}")
            unknown = [n for n in self.log if n not in self.parameters]
            if unknown:
                raise ValueError(f"log names {unknown} that are not sweep parameters")
        return self


@dataclass(frozen=True)
class Case:
    """One resolved study of a sweep."""

    index: int
    case_id: str
    params: dict[str, Any]
    study: Study
    fill_key: str

    @property
    def ranks(self) -> int:
        return self.study.engine.ranks


@dataclass(frozen=True)
class SweepPlan:
    """A study and its cases (one case, without parameters, when it has no sweep)."""

    base: Study
    spec: SweepSpec | None
    cases: tuple[Case, ...]
    source: str = "<study>"
    parameter_names: tuple[str, ...] = field(default=())

    def beds(self) -> dict[str, list[Case]]:
        """Cases grouped by the bed they share (fill key), in case order."""
        out: dict[str, list[Case]] = {}
        for case in self.cases:
            out.setdefault(case.fill_key, []).append(case)
        return out

    def case(self, case_id: str) -> Case:
        for c in self.cases:
            if c.case_id == case_id:
                return c
        raise KeyError(case_id)

    def to_json(self) -> dict[str, Any]:
        """The plan as written to ``STUDYDIR/sweep.json``."""
        return {
            "study": self.base.name,
            "source": self.source,
            "mode": self.spec.mode if self.spec else None,
            "parameters": list(self.parameter_names),
            "sweep": self.spec.model_dump(mode="json") if self.spec else None,
            "cases": [
                {"index": c.index, "case_id": c.case_id, "params": c.params, "fill_key": c.fill_key, "ranks": c.ranks}
                for c in self.cases
            ],
            "beds": {k: [c.case_id for c in v] for k, v in self.beds().items()},
        }


# ---------------------------------------------------------------- field names
def _model_types(tp: Any) -> list[type[BaseModel]]:
    """BaseModel classes inside an annotation (unions, Optional, Annotated)."""
    out: list[type[BaseModel]] = []
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return [tp]
    for arg in typing.get_args(tp):
        out.extend(_model_types(arg))
    return out


def _sequence_items(tp: Any) -> list[Any]:
    """Element annotations of tuple/list annotations inside ``tp``."""
    out: list[Any] = []
    origin = typing.get_origin(tp)
    if origin in (tuple, list):
        out.extend(a for a in typing.get_args(tp) if a is not Ellipsis)
    else:
        for arg in typing.get_args(tp):
            out.extend(_sequence_items(arg))
    return out


def check_field_name(name: str) -> None:
    """Raise ConfigError unless ``name`` is a dotted path of a Study field."""
    parts = name.split(".")
    if not name or any(not p for p in parts):
        raise ConfigError(f"sweep.parameters: {name!r} is not a dotted field name like 'contact.friction'")
    if parts[0] == "sweep":
        raise ConfigError("sweep.parameters: the sweep section itself cannot be swept")
    current: list[Any] = [Study]
    walked: list[str] = []
    for part in parts:
        if part.isdigit():
            items = [t for c in current for t in _sequence_items(c)]
            if not items:
                raise ConfigError(
                    f"sweep.parameters: {name!r}: {'.'.join(walked)} is not a list, so it has no element {part}"
                )
            current = items
            walked.append(part)
            continue
        models = [m for c in current for m in _model_types(c)]
        found = [m for m in models if part in m.model_fields]
        if not found:
            where = ".".join(walked) or "the study"
            if not models:
                raise ConfigError(f"sweep.parameters: {name!r} is not a field of the study: {where} has no sub-fields")
            known = sorted({f for m in models for f in m.model_fields if f != "sweep"})
            hint = difflib.get_close_matches(part, known, n=1)
            tip = f"; did you mean {'.'.join([*walked, hint[0]])!r}?" if hint else ""
            raise ConfigError(
                f"sweep.parameters: {name!r} is not a field of the study: {where} has no field {part!r} "
                f"(its fields: {', '.join(known)}){tip}"
            )
        current = [m.model_fields[part].annotation for m in found]
        walked.append(part)


def _flatten_parameters(params: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"contact": {"friction": [..]}}`` (unquoted dotted TOML keys) -> ``{"contact.friction": [..]}``."""
    out: dict[str, Any] = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten_parameters(value, name + "."))
        else:
            out[name] = value
    return out


def parse_sweep(raw: dict[str, Any] | None, source: str = "<study>") -> SweepSpec | None:
    """Validate a raw ``[sweep]`` table; None when the study has no sweep."""
    if raw is None:
        return None
    if not isinstance(raw, dict) or not raw:
        raise ConfigError(f"{source}: [sweep] is empty: give mode and [sweep.parameters]")
    data = dict(raw)
    if isinstance(data.get("parameters"), dict):
        data["parameters"] = _flatten_parameters(data["parameters"])
    try:
        spec = SweepSpec.model_validate(data)
    except ValidationError as err:
        lines = [f"{source}: invalid [sweep] ({err.error_count()} problem{'s' if err.error_count() > 1 else ''})"]
        for e in err.errors():
            loc = ".".join(str(p) for p in ("sweep", *e["loc"]))
            msg = e["msg"].removeprefix("Value error, ")
            if e["type"] == "extra_forbidden":
                msg = "unknown key (allowed: mode, parameters, samples, seed, log)"
            elif e["type"] == "missing":
                msg = "missing" + (" (list, grid, zip or lhs)" if e["loc"] == ("mode",) else "")
            lines.append(f"  {loc}: {msg}")
        raise ConfigError("\n".join(lines)) from None
    errors = []
    for name in spec.parameters:
        try:
            check_field_name(name)
        except ConfigError as err:
            errors.append(str(err))
    if errors:
        raise ConfigError(f"{source}: invalid [sweep]\n  " + "\n  ".join(errors))
    return spec


# ---------------------------------------------------------------- expansion
def latin_hypercube(spec: SweepSpec) -> list[dict[str, Any]]:
    """``samples`` points, one per stratum in every dimension (scipy.stats.qmc.LatinHypercube)."""
    from scipy.stats import qmc

    names = list(spec.parameters)
    seed = spec.seed if spec.seed is not None else 0
    try:
        sampler = qmc.LatinHypercube(d=len(names), rng=seed)
    except TypeError:  # scipy < 1.15 names it seed
        sampler = qmc.LatinHypercube(d=len(names), seed=seed)
    assert spec.samples is not None
    unit = sampler.random(spec.samples)
    points: list[dict[str, Any]] = []
    for row in unit:
        point: dict[str, Any] = {}
        for u, name in zip(row, names):
            lo, hi = spec.parameters[name]
            if isinstance(lo, int) and isinstance(hi, int):
                point[name] = int(min(hi, lo + math.floor(float(u) * (hi - lo + 1))))
            elif name in spec.log:
                point[name] = float(math.exp(math.log(lo) + float(u) * (math.log(hi) - math.log(lo))))
            else:
                point[name] = float(lo + float(u) * (hi - lo))
        points.append(point)
    return points


def expand(spec: SweepSpec) -> list[dict[str, Any]]:
    """The parameter values of each case, in case order."""
    names = list(spec.parameters)
    if spec.mode in ("list", "zip"):
        return [dict(zip(names, values)) for values in zip(*(spec.parameters[n] for n in names))]
    if spec.mode == "grid":
        return [dict(zip(names, values)) for values in itertools.product(*(spec.parameters[n] for n in names))]
    return latin_hypercube(spec)


def _fmt_params(params: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in params.items())


def count_cases(spec: SweepSpec) -> int:
    """How many cases ``spec`` expands to, without expanding it."""
    lengths = [len(v) for v in spec.parameters.values()]
    if spec.mode == "lhs":
        return int(spec.samples or 0)
    if spec.mode == "grid":
        return math.prod(lengths)
    return min(lengths, default=0)


def _check_tables_read(spec: SweepSpec, base: Study, source: str) -> None:
    """Refuse a swept field in a rig table none of the steps reads: its cases would be one study."""
    from regomech.study.identity import RIG_TABLES, rig_tables_used

    if "steps" in spec.parameters:
        return
    used = rig_tables_used(base)
    for name in spec.parameters:
        table = name.split(".", 1)[0]
        if table in RIG_TABLES and table not in used:
            raise ConfigError(
                f"{source}: [sweep] parameter {name!r} is in [{table}], which none of the study's steps "
                f"({', '.join(base.steps)}) runs: add the experiment to steps, or drop the parameter"
            )


def plan_sweep(study: Study, source: str = "<study>", max_cases: int | None = None) -> SweepPlan:
    """Expand and validate the sweep of ``study``; raises ConfigError naming each bad case.

    A sweep of more than ``max_cases`` cases (default: the ``max_cases`` cap of
    :func:`regomech.experiments.cost.cost_caps`, 5000) is refused with its count before any case is built.
    """
    spec = parse_sweep(study.sweep, source)
    base = study.model_copy(update={"sweep": None})
    if spec is None:
        return SweepPlan(base, None, (Case(0, case_id(base), {}, base, fill_key(base)),), source, ())
    if max_cases is None:
        from regomech.experiments.cost import cost_caps

        max_cases = int(cost_caps()["max_cases"])
    _check_tables_read(spec, base, source)
    n_cases = count_cases(spec)
    if n_cases > max_cases:
        raise ConfigError(
            f"{source}: the sweep has {n_cases} cases, above max_cases = {max_cases} (raise it with "
            f"REGOMECH_MAX_CASES or [limits] max_cases in ~/.config/regomech/engine.toml)"
        )
    base_dict = base.model_dump(mode="json", exclude={"sweep"})
    cases: list[Case] = []
    problems: list[str] = []
    seen: dict[str, int] = {}
    for i, params in enumerate(expand(spec)):
        data = json.loads(json.dumps(base_dict))
        label = f"sweep case {i} ({_fmt_params(params)})"
        try:
            for name, value in params.items():
                set_dotted(data, name, value)
        except ConfigError as err:
            problems.append(f"{source}: {label}: {err}")
            continue
        try:
            resolved = study_from_dict(data, source=f"{source}: {label}")
        except ConfigError as err:
            problems.append(str(err))
            continue
        cid = case_id(resolved)
        if cid in seen:
            problems.append(f"{source}: {label} is the same study as case {seen[cid]} (repeated values?)")
            continue
        seen[cid] = i
        cases.append(Case(i, cid, dict(params), resolved, fill_key(resolved)))
    if problems:
        head = f"{source}: {len(problems)} sweep case{'s are' if len(problems) > 1 else ' is'} invalid"
        raise ConfigError(head + "\n" + "\n".join(problems))
    return SweepPlan(base, spec, tuple(cases), source, tuple(spec.parameters))


def load_sweep(path: str | Path) -> SweepPlan:
    """Read a study file and expand its sweep."""
    return plan_sweep(load_study(path), source=str(path))


def check_out_dir_reuse(plan: SweepPlan, out_dir: Path | str) -> None:
    """Refuse to sweep ``plan`` into a study directory that holds another sweep.

    Another sweep is one whose ``sweep.json`` lists cases this plan does not have (another
    study, or other parameter values): sweeping into it would replace ``sweep.json`` and hide
    those cases from ``status`` and ``collect``. A plan that only adds cases (an extended
    sweep) is accepted. Raises ExecutorError naming both studies.
    """
    from regomech.errors import ExecutorError

    path = Path(out_dir) / "sweep.json"
    try:
        old = json.loads(path.read_text())
    except FileNotFoundError:
        return
    except (OSError, ValueError) as err:
        raise ExecutorError(f"{path}: cannot read the sweep already in this directory ({err})") from None
    old_ids = {c.get("case_id") for c in old.get("cases", []) if isinstance(c, dict)}
    new_ids = {c.case_id for c in plan.cases}
    dropped = old_ids - new_ids
    if dropped:
        raise ExecutorError(
            f"{Path(out_dir)} holds another sweep (study {old.get('study')!r} from {old.get('source')}, "
            f"{len(old_ids)} case(s), {len(old_ids & new_ids)} in common with this {plan.base.name!r} sweep): "
            f"use another --out, or pass --replace-sweep to make this the directory's sweep"
        )

