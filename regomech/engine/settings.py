"""Which LIGGGHTS and mpirun to run, and with what: trusted settings from the environment or the user's config, never from a study."""
from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from regomech.errors import ConfigError


ENV_EXECUTABLE = "REGOMECH_LIGGGHTS"
#: Set in every engine's environment to its run directory: how leftover engines are found.
ENV_ENGINE_DIR = "REGOMECH_ENGINE_DIR"
ENV_MPIRUN = "REGOMECH_MPIRUN"
ENV_MPIRUN_ARGS = "REGOMECH_MPIRUN_ARGS"
#: Names of the trusted engine settings: never taken from a study.
TRUSTED_KEYS = ("executable", "mpirun", "mpirun_args")
MAX_RANKS = 4096
#: Free space below which a run directory's disk counts as full after a run.
DISK_FULL_BYTES = 64 << 10
#: mpirun options that may be given (``REGOMECH_MPIRUN_ARGS`` / user config): placement and
#: reporting only. Options that run programs, set the environment or read files are refused.
MPIRUN_FLAGS = frozenset(
    {"--report-bindings", "--display-map", "--display-allocation", "--use-hwthread-cpus", "--tag-output",
     "--timestamp-output", "-q", "--quiet", "-v", "--verbose"}
)
MPIRUN_VALUED = frozenset(
    {"--bind-to", "--map-by", "--rank-by", "--cpus-per-proc", "--cpus-per-rank", "--npernode", "--npersocket",
     "--mca", "-mca"}
)
#: MCA parameters ``--mca NAME VALUE`` may set (names or name prefixes ending in ``_``).
MCA_ALLOWED = ("btl", "btl_", "pml", "pml_", "mtl", "mtl_", "osc", "osc_", "coll", "coll_", "hwloc_base_",
               "rmaps_base_", "mpi_yield_when_idle", "orte_base_help_aggregate", "opal_warn_on_missing_libcuda",
               "oob_tcp_if_include", "oob_tcp_if_exclude", "shmem_", "pmix_base_")
_MPI_VALUE_RE = re.compile(r"[A-Za-z0-9_.,:^/-]+")


def check_mpirun_args(args: Sequence[str], where: str) -> tuple[str, ...]:
    """``args`` if every option is on the allow-list, else ConfigError naming ``where``."""
    out = tuple(args)
    i = 0
    while i < len(out):
        opt = out[i]
        name, eq, inline = opt.partition("=")
        if name in MPIRUN_FLAGS and not eq:
            i += 1
            continue
        if name not in MPIRUN_VALUED:
            raise ConfigError(
                f"{where}: mpirun option {opt!r} is not allowed (allowed: {', '.join(sorted(MPIRUN_FLAGS | MPIRUN_VALUED))}"
                f"; --mca only for {', '.join(MCA_ALLOWED)})"
            )
        n_values = 2 if name in ("--mca", "-mca") else 1
        values = [inline] if eq else list(out[i + 1:i + 1 + n_values])
        if eq and n_values == 2:
            raise ConfigError(f"{where}: give --mca as separate words: --mca NAME VALUE (got {opt!r})")
        if len(values) != n_values or any(not _MPI_VALUE_RE.fullmatch(v) for v in values):
            raise ConfigError(f"{where}: mpirun option {name} needs {n_values} plain value(s) (got {values!r})")
        if n_values == 2 and not any(
            values[0] == a or (a.endswith("_") and values[0].startswith(a)) for a in MCA_ALLOWED
        ):
            raise ConfigError(
                f"{where}: MCA parameter {values[0]!r} is not allowed (allowed: {', '.join(MCA_ALLOWED)})"
            )
        i += 1 + (0 if eq else n_values)
    return out


def check_ranks(ranks: int, where: str = "ranks") -> int:
    """``ranks`` if it is an int in 1-4096, else ConfigError naming ``where``."""
    if isinstance(ranks, bool) or not isinstance(ranks, int) or not 1 <= ranks <= MAX_RANKS:
        raise ConfigError(f"{where} = {ranks!r} is out of range: 1-{MAX_RANKS} MPI ranks")
    return ranks


def user_config_path(environ: Mapping[str, str] | None = None) -> Path:
    """The user's engine configuration: ``$XDG_CONFIG_HOME/regomech/engine.toml`` (``~/.config``)."""
    env = os.environ if environ is None else environ
    base = env.get("XDG_CONFIG_HOME") or os.path.join(env.get("HOME") or os.path.expanduser("~"), ".config")
    return Path(base) / "regomech" / "engine.toml"


@dataclass(frozen=True)
class EngineSettings:
    """The trusted part of the engine: which programs run. From the environment or the user's
    configuration file, never from a study. ``sources`` says where each value came from."""

    executable: str = "liggghts"
    mpirun: str = "mpirun"
    mpirun_args: tuple[str, ...] = ()
    sources: Mapping[str, str] = field(default_factory=dict)


def _plain_program(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value or any(c in value for c in "\0\n\r") or value != value.strip():
        raise ConfigError(f"{where}: expected one program (a name on PATH or an absolute path), got {value!r}")
    return value


def engine_settings(environ: Mapping[str, str] | None = None) -> EngineSettings:
    """The engine programs: ``REGOMECH_LIGGGHTS`` / ``REGOMECH_MPIRUN`` / ``REGOMECH_MPIRUN_ARGS``,
    else the user's ``engine.toml`` (keys ``executable``, ``mpirun``, ``mpirun_args``), else the
    defaults (``liggghts``, ``mpirun``, no arguments). ConfigError names the bad source."""
    import shlex
    import tomllib

    env = os.environ if environ is None else environ
    values: dict[str, Any] = {}
    sources: dict[str, str] = {k: "default" for k in TRUSTED_KEYS}
    path = user_config_path(env)
    if path.is_file():
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            raise ConfigError(f"{path}: cannot read the engine configuration ({err})") from None
        unknown = sorted(set(data) - set(TRUSTED_KEYS) - {"limits"})
        if unknown:
            raise ConfigError(f"{path}: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(TRUSTED_KEYS)}, [limits])")
        for key in TRUSTED_KEYS:
            if key in data:
                values[key] = data[key]
                sources[key] = str(path)
    for key, var in (("executable", ENV_EXECUTABLE), ("mpirun", ENV_MPIRUN), ("mpirun_args", ENV_MPIRUN_ARGS)):
        if env.get(var):
            try:
                values[key] = shlex.split(env[var]) if key == "mpirun_args" else env[var]
            except ValueError as err:
                raise ConfigError(f"{var}: cannot split {env[var]!r} into words ({err})") from None
            sources[key] = var
    exe = _plain_program(values.get("executable", "liggghts"), sources["executable"])
    mpirun = _plain_program(values.get("mpirun", "mpirun"), sources["mpirun"])
    args = values.get("mpirun_args", ())
    if not isinstance(args, (list, tuple)) or not all(isinstance(a, str) for a in args):
        raise ConfigError(f"{sources['mpirun_args']}: mpirun_args must be a list of strings, got {args!r}")
    return EngineSettings(exe, mpirun, check_mpirun_args(args, sources["mpirun_args"]), sources)
