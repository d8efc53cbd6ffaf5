"""Loading study files: TOML, ``extends``, and validation errors that name the field and its allowed range."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from pydantic import (
    BaseModel,
    ValidationError,
)

from regomech.errors import ConfigError
from regomech.util import deep_merge

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib
from regomech.study.models import Study


# ---------------------------------------------------------------- loading
_TAGS = ("discrete", "lognormal", "sphere", "multisphere", "float", "str", "int")


def _field_info(loc: tuple[Any, ...]) -> Any:
    """The pydantic FieldInfo at a validation-error location, if it can be found."""
    import typing

    from pydantic.fields import FieldInfo

    current: Any = Study
    info: FieldInfo | None = None
    for key in loc:
        if isinstance(key, int):
            continue
        if isinstance(key, str) and key in _TAGS:
            for cand in typing.get_args(current) or (current,):
                if isinstance(cand, type) and issubclass(cand, BaseModel):
                    kf = cand.model_fields.get("kind")
                    if kf is not None and typing.get_args(kf.annotation) == (key,):
                        current = cand
            continue
        models = [c for c in _flatten_types(current) if isinstance(c, type) and issubclass(c, BaseModel)]
        found = [m for m in models if key in m.model_fields]
        if not found:
            return None
        info = found[0].model_fields[key]
        current = info.annotation
    return info


def _flatten_types(tp: Any) -> list[Any]:
    import typing

    out: list[Any] = []
    args = typing.get_args(tp)
    if not args:
        return [tp]
    for a in args:
        out.extend(_flatten_types(a))
    return out


def _allowed_range(loc: tuple[Any, ...]) -> str | None:
    info = _field_info(loc)
    if info is None:
        return None
    sym = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}
    parts = []
    for m in info.metadata:
        for k, op in sym.items():
            if hasattr(m, k):
                parts.append(f"{op} {getattr(m, k)}")
    return " and ".join(parts) or None


def format_validation_error(err: ValidationError, source: str) -> str:
    """One message that names every offending field by its dotted path."""
    lines = [f"{source}: invalid study ({err.error_count()} problem{'s' if err.error_count() > 1 else ''})"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"] if not (isinstance(p, str) and p in _TAGS))
        msg = e["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        typ = e["type"]
        if typ == "extra_forbidden":
            msg = "unknown key (check spelling; see the study reference in README)"
        ctx = e.get("ctx") or {}
        if any(k in ctx for k in ("gt", "ge", "lt", "le")):
            rng = _allowed_range(tuple(e["loc"])) or " and ".join(f"{k} {ctx[k]}" for k in ctx)
            msg = f"{msg} (allowed: {rng}; got {e.get('input')!r})"
        elif typ not in ("extra_forbidden", "value_error", "missing"):
            msg = f"{msg} (got {e.get('input')!r})"
        lines.append(f"  {loc or '<study>'}: {msg}")
    return "\n".join(lines)


def study_from_dict(data: dict[str, Any], source: str = "<study>") -> Study:
    try:
        return Study.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source)) from None


#: Tables whose ``stl_file`` names a user mesh: resolved against the study file's folder.
_STL_TABLES = ("wheel", "testbed")


def _resolve_stl_paths(data: dict[str, Any], study_path: Path) -> None:
    """Make a relative ``stl_file`` absolute against the folder of the file that names it (as
    ``extends`` is), so a study runs the same from any working directory. Other types are
    left for validation to refuse."""
    for table in _STL_TABLES:
        section = data.get(table)
        if isinstance(section, dict) and isinstance(section.get("stl_file"), str):
            value = section["stl_file"]
            if value and not Path(value).is_absolute():
                section["stl_file"] = str((study_path.parent / value).resolve())


def read_study_dict(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The raw TOML of a study, with ``extends = "other.toml"`` (relative to this file)
    resolved: this file's tables are deep-merged over the other's."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise ConfigError(f"{p}: cannot read study file ({err.strerror})") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from None
    _resolve_stl_paths(data, p)
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{p}: extends must be a file name (string)")
    base_path = (p.parent / base).resolve()
    if base_path in _seen or base_path == p.resolve():
        raise ConfigError(f"{p}: extends forms a cycle through {base_path}")
    return deep_merge(read_study_dict(base_path, (*_seen, p.resolve())), data)


def load_study(path: str | Path) -> Study:
    """Read and validate a study TOML file; raises ConfigError on any problem."""
    return study_from_dict(read_study_dict(path), source=str(path))
