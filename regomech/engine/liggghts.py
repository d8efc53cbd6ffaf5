"""Running LIGGGHTS: one run = one directory, one deck, captured log and screen.

ASE-calculator style: the caller writes the deck, :meth:`Engine.run` runs it and
checks the outcome, parsers read the files. Which programs run (LIGGGHTS, mpirun and
its options) is trusted configuration: the environment (``REGOMECH_LIGGGHTS``,
``REGOMECH_MPIRUN``, ``REGOMECH_MPIRUN_ARGS``) or the user's
``~/.config/regomech/engine.toml``, never a study (see :func:`engine_settings`);
nothing searches the disk for it. Output is line-buffered (``stdbuf -oL``) because LIGGGHTS error
messages from one rank can vanish from a block-buffered pipe.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from regomech import __version__
from regomech.study.models import EngineConfig
from regomech.errors import ConfigError, EngineError

ENV_EXECUTABLE = "REGOMECH_LIGGGHTS"
#: Set in every engine's environment to its run directory: how leftover engines are found.
ENV_ENGINE_DIR = "REGOMECH_ENGINE_DIR"
_SUPERVISOR = Path(__file__).with_name("supervise.py")
ProgressCallback = Callable[[int, int], None]

_VERSION_RE = re.compile(r"LIGGGHTS \(Version ([^,)]+)")
_THERMO_STEP_RE = re.compile(rb"^\s*(\d+)\s+[-+0-9.eE]")
_BAD_LINE_RE = re.compile(
    r"(ERROR|Lost atoms|lost atoms|Dangerous builds = [1-9]|\bnan\b|\binf\b|Segmentation fault|"
    r"Signal: |exited on signal|MPI_ABORT|Out of range atoms)",
    re.IGNORECASE,
)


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


_VERSION_CACHE: dict[str, str] = {}


def _version_cache_file() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "regomech" / "engine-versions.json"


def _exe_key(exe: str) -> str:
    st = os.stat(exe)
    return f"{os.path.realpath(exe)}|{st.st_size}|{st.st_mtime_ns}|{st.st_ino}"


def _cached_version(key: str) -> str | None:
    if key in _VERSION_CACHE:
        return _VERSION_CACHE[key]
    try:
        found = json.loads(_version_cache_file().read_text()).get(key)
    except (OSError, ValueError, AttributeError):
        return None
    if isinstance(found, str):
        _VERSION_CACHE[key] = found
        return found
    return None


def _remember_version(key: str, version: str) -> None:
    _VERSION_CACHE[key] = version
    path = _version_cache_file()
    try:
        try:
            known = json.loads(path.read_text())
            if not isinstance(known, dict):
                known = {}
        except (OSError, ValueError):
            known = {}
        known[key] = version
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(known, indent=1, sort_keys=True))
        tmp.replace(path)
    except OSError:
        pass


@dataclass(frozen=True)
class RunResult:
    """What one engine run left behind."""

    run_dir: Path
    deck: Path
    log: Path
    screen: Path
    returncode: int
    wall_s: float
    version: str
    deck_sha256: str
    warnings: tuple[str, ...] = ()


@dataclass
class Engine:
    """A configured LIGGGHTS: executable, MPI ranks and launcher."""

    executable: str = "liggghts"
    ranks: int = 1
    mpirun: str = "mpirun"
    mpirun_args: tuple[str, ...] = ()
    walltime_s: float = 4 * 3600.0
    _version: str | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        check_ranks(self.ranks)
        self.mpirun_args = check_mpirun_args(self.mpirun_args, "mpirun_args")

    @classmethod
    def from_config(
        cls, cfg: EngineConfig, ranks: int | None = None, environ: Mapping[str, str] | None = None
    ) -> "Engine":
        """The engine of a study: ranks and wall time from ``cfg`` (the study, or ``ranks``,
        e.g. ``--ranks``), the programs from :func:`engine_settings` only."""
        trusted = engine_settings(environ)
        return cls(
            executable=trusted.executable,
            ranks=check_ranks(ranks, "--ranks") if ranks is not None else cfg.ranks,
            mpirun=trusted.mpirun,
            mpirun_args=trusted.mpirun_args,
            walltime_s=cfg.walltime_s,
        )

    # ------------------------------------------------------------ discovery
    def resolved_executable(self) -> str:
        """The executable as given (absolute path) or looked up on PATH only."""
        if os.sep in self.executable:
            if not (os.path.isfile(self.executable) and os.access(self.executable, os.X_OK)):
                raise EngineError(f"LIGGGHTS executable {self.executable!r} does not exist or is not executable")
            return self.executable
        found = shutil.which(self.executable)
        if found is None:
            raise EngineError(
                f"LIGGGHTS executable {self.executable!r} is not on PATH; install Debian's 'liggghts' "
                f"package or set [engine] executable / {ENV_EXECUTABLE}"
            )
        return found

    def version(self) -> str:
        """The engine's version string, e.g. 'LIGGGHTS-PUBLIC 3.8.0'.

        Asks ``EXE -h`` for its banner once per executable file (cached by path, size and
        mtime, also across processes in ``~/.cache/regomech``); an executable that prints no
        LIGGGHTS banner is refused with a one-line EngineError.
        """
        if self._version is None:
            exe = self.resolved_executable()
            try:
                key: str | None = _exe_key(exe)
            except OSError:
                key = None
            cached = _cached_version(key) if key else None
            if cached is not None:
                self._version = cached
                return cached
            try:
                with tempfile.TemporaryDirectory(prefix="regomech-version-") as scratch:
                    proc = subprocess.run(
                        supervised([exe, "-log", "none", "-h"]), capture_output=True, timeout=60,
                        stdin=subprocess.DEVNULL, cwd=scratch, start_new_session=True,
                    )
            except subprocess.TimeoutExpired:
                raise EngineError(f"{exe} is not a working LIGGGHTS: `{exe} -h` did not answer within 60 s") from None
            except OSError as err:
                raise EngineError(f"{exe} cannot be started: {err.strerror}") from None
            text = proc.stdout.decode(errors="replace") + proc.stderr.decode(errors="replace")
            m = _VERSION_RE.search(text)
            if m is None:
                first = next((ln.strip() for ln in text.splitlines() if ln.strip()), "no output")
                raise EngineError(
                    f"{exe} is not LIGGGHTS: `{exe} -h` printed no LIGGGHTS version banner "
                    f"(exit code {proc.returncode}; {first[:120]}); set {ENV_EXECUTABLE} or 'executable' in "
                    f"{user_config_path()}"
                )
            self._version = m.group(1).strip()
            if key:
                _remember_version(key, self._version)
        return self._version

    def mpi_launcher(self) -> str | None:
        if self.ranks == 1:
            return None
        found = shutil.which(self.mpirun) if os.sep not in self.mpirun else self.mpirun
        if found is None:
            raise EngineError(f"{self.ranks} ranks requested but MPI launcher {self.mpirun!r} is not on PATH")
        return found

    def command(self, deck: Path, log: Path) -> list[str]:
        """The argument list of one run (no shell)."""
        cmd: list[str] = []
        if shutil.which("stdbuf"):
            cmd += ["stdbuf", "-oL", "-eL"]
        launcher = self.mpi_launcher()
        if launcher is not None:
            cmd += [launcher, "-np", str(self.ranks)]
            if hasattr(os, "geteuid") and os.geteuid() == 0:
                cmd += ["--allow-run-as-root"]
            cmd += ["--oversubscribe", *self.mpirun_args]
        cmd += [self.resolved_executable(), "-in", deck.name, "-log", log.name]
        return cmd

    # ------------------------------------------------------------ running
    def run(
        self,
        deck: Path,
        *,
        total_steps: int | None = None,
        progress: ProgressCallback | None = None,
        inputs: Mapping[str, Any] | None = None,
        walltime_s: float | None = None,
        allow_patterns: Sequence[str] = (),
    ) -> RunResult:
        """Run ``deck`` in its own directory; raise EngineError with log excerpts on failure.

        The run directory is the deck's parent. ``provenance.json`` records the
        command, LIGGGHTS version, deck hash and ``inputs``.
        """
        deck = Path(deck).resolve()
        run_dir = deck.parent
        log = run_dir / "log.liggghts"
        screen = run_dir / "screen.txt"
        cmd = self.command(deck, log)
        self.version()  # the executable is LIGGGHTS (its banner), checked before the first run
        deck_sha = hashlib.sha256(deck.read_bytes()).hexdigest()
        limit = walltime_s if walltime_s is not None else self.walltime_s
        env = dict(os.environ)
        env.setdefault("OMPI_MCA_rmaps_base_oversubscribe", "1")
        env["OMPI_ALLOW_RUN_AS_ROOT"] = "1"
        env["OMPI_ALLOW_RUN_AS_ROOT_CONFIRM"] = "1"
        for stale in (log, screen):
            stale.unlink(missing_ok=True)
        env[ENV_ENGINE_DIR] = str(run_dir)
        t0 = time.monotonic()
        with open(screen, "wb") as out:
            proc = subprocess.Popen(
                supervised(cmd), cwd=run_dir, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                env=env, start_new_session=True,
            )
            timed_out = False
            try:
                _watch(proc, screen, limit, total_steps, progress)
            except subprocess.TimeoutExpired:
                timed_out = True
                _kill_group(proc)
            except BaseException:
                _kill_group(proc)
                raise
        wall = time.monotonic() - t0
        rc = proc.returncode if proc.returncode is not None else -9
        free = _free_bytes(run_dir)
        if free is not None and free < DISK_FULL_BYTES:
            # LIGGGHTS does not report failed writes: a full disk shows only as truncated files
            raise EngineError(
                f"the disk holding {run_dir} is full ({free} bytes free) after the LIGGGHTS run: its restart "
                f"and dump files may be truncated; free some space and run again",
                run_dir=str(run_dir),
            )
        # the version the run itself printed (no separate `-h` probe per run: it cost about
        # half a second of every sweep case); asked of the executable only if the run died first
        version = _printed_version(screen) or _printed_version(log) or self.version()
        _write_provenance(
            run_dir / "provenance.json",
            {
                "regomech_version": __version__,
                "liggghts_version": version,
                "executable": self.resolved_executable(),
                "ranks": self.ranks,
                "command": cmd,
                "deck": deck.name,
                "deck_sha256": deck_sha,
                "returncode": rc,
                "wall_s": wall,
                "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "inputs": dict(inputs or {}),
            },
        )
        if timed_out:
            raise EngineError(
                f"LIGGGHTS run in {run_dir} exceeded the wall-time limit of {limit:.0f} s and was stopped",
                excerpt=failure_excerpt(log, screen),
                run_dir=str(run_dir),
            )
        bad = scan_for_problems(log, screen, allow_patterns)
        if rc != 0 or bad:
            what = f"exit code {rc}" if rc != 0 else "problems in its output"
            raise EngineError(
                f"LIGGGHTS run in {run_dir} failed ({what})",
                excerpt=failure_excerpt(log, screen),
                run_dir=str(run_dir),
            )
        warn = tuple(line for line in _read_lines(screen) if line.startswith("WARNING"))
        return RunResult(run_dir, deck, log, screen, rc, wall, version, deck_sha, warn[:50])


def supervised(cmd: Sequence[str]) -> list[str]:
    """``cmd`` wrapped in the engine supervisor (Linux), so it cannot outlive this process.

    See :mod:`regomech.engine.supervise`: parent-death signal, child subreaper, and every descendant
    (``setsid`` ones included) stopped when the engine ends or the runner dies. Elsewhere the
    command is returned as it is.
    """
    if not (sys.platform.startswith("linux") and os.path.isdir("/proc")):  # pragma: no cover
        return list(cmd)
    return [sys.executable, "-I", "-S", str(_SUPERVISOR), str(os.getpid()), "--", *cmd]


def _watch(
    proc: subprocess.Popen[bytes],
    screen: Path,
    limit_s: float,
    total_steps: int | None,
    progress: ProgressCallback | None,
) -> None:
    """Wait for the process, reporting thermo steps read from the screen file."""
    t_end = time.monotonic() + limit_s
    pos = 0
    first_step: int | None = None
    while True:
        try:
            proc.wait(timeout=0.5)
            finished = True
        except subprocess.TimeoutExpired:
            finished = False
        if progress is not None and total_steps:
            try:
                with open(screen, "rb") as fh:
                    fh.seek(pos)
                    chunk = fh.read()
            except OSError:
                chunk = b""
            nl = chunk.rfind(b"\n")
            if nl >= 0:
                pos += nl + 1
                last = None
                for line in chunk[: nl + 1].splitlines():
                    m = _THERMO_STEP_RE.match(line)
                    if m:
                        last = int(m.group(1))
                        if first_step is None:
                            first_step = last
                if last is not None and first_step is not None:
                    progress(min(last - first_step, total_steps), total_steps)
        if finished:
            return
        if time.monotonic() > t_end:
            raise subprocess.TimeoutExpired(proc.args, limit_s)


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=5)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


def _read_lines(path: Path) -> list[str]:
    try:
        return path.read_text(errors="replace").splitlines()
    except OSError:
        return []


def scan_for_problems(log: Path, screen: Path, allow_patterns: Sequence[str] = ()) -> list[str]:
    """Lines that mean a run went wrong: ERROR, lost atoms, dangerous builds, NaN."""
    allow = [re.compile(p) for p in allow_patterns]
    bad = []
    for line in _read_lines(log) + _read_lines(screen):
        if line.lstrip().startswith("#") or line.startswith(("variable", "print")):
            continue
        if _BAD_LINE_RE.search(line) and not any(a.search(line) for a in allow):
            bad.append(line)
    return bad


def failure_excerpt(log: Path, screen: Path, context: int = 3, max_lines: int = 60) -> str:
    """The offending lines of log and screen, each with a little context, else the tail."""
    parts: list[str] = []
    for path in (screen, log):
        lines = _read_lines(path)
        hits = [i for i, line in enumerate(lines) if _BAD_LINE_RE.search(line) and not line.lstrip().startswith("#")]
        if hits:
            keep: list[int] = []
            for i in hits:
                keep.extend(range(max(0, i - context), min(len(lines), i + 2)))
            sel = list(dict.fromkeys(keep))[:max_lines]  # in order, each line once
            parts.append(f"[{path.name}]\n" + "\n".join(lines[i] for i in sel))
            break
    if not parts:
        for path in (screen, log):
            lines = _read_lines(path)
            if lines:
                parts.append(f"[{path.name}, last lines]\n" + "\n".join(lines[-20:]))
                break
    return "\n".join(parts) if parts else "(no output was written)"


def _printed_version(path: Path) -> str | None:
    """The version on the banner line LIGGGHTS prints first, if the file has it."""
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            head = fh.read(4096)
    except OSError:
        return None
    m = _VERSION_RE.search(head)
    return m.group(1).strip() if m else None


def _free_bytes(path: Path) -> int | None:
    try:
        st = os.statvfs(path)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def _write_provenance(path: Path, record: dict[str, Any]) -> None:
    tmp = path.with_suffix(".json.tmp")
    try:
        tmp.write_text(json.dumps(record, indent=2, sort_keys=True, default=str))
        tmp.replace(path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise EngineError(f"cannot write {path}: {err.strerror}", run_dir=str(path.parent)) from None


# ---------------------------------------------------------------- leftover engines
#: Process names (``/proc/PID/comm``) of engine processes a killed runner may leave behind.
ENGINE_PROCESS_NAMES = frozenset(
    {"liggghts", "lmp", "lmp_auto", "lmp_serial", "lmp_mpi", "mpirun", "mpiexec", "orterun",
     "orted", "prterun", "prted", "hydra_pmi_proxy", "stdbuf"}
)


def _ancestors() -> set[int]:
    """This process and its ancestors (never stopped as leftovers)."""
    pids = {os.getpid()}
    pid = os.getpid()
    while pid > 1:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            pid = int(stat.rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            break
        pids.add(pid)
    return pids


def process_alive(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie (Linux ``/proc``)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


def _engine_dir_of(entry: Path) -> Path | None:
    """The run directory an engine process was started for (its ``REGOMECH_ENGINE_DIR``)."""
    try:
        environ = (entry / "environ").read_bytes()
    except OSError:
        return None
    key = ENV_ENGINE_DIR.encode() + b"="
    for item in environ.split(b"\0"):
        if item.startswith(key):
            return Path(os.fsdecode(item[len(key):]))
    return None


def engine_processes_in(directory: Path, extra_names: Sequence[str] = ()) -> list[int]:
    """This user's engine processes working in ``directory`` (Linux ``/proc``; else none).

    A process counts when its environment marks it as started for a run directory inside
    ``directory`` (every process :meth:`Engine.run` starts, and all they start, ``setsid``
    or not, carry ``REGOMECH_ENGINE_DIR``), or when it is named like LIGGGHTS or an MPI
    launcher and its working directory is inside ``directory``. This process and its
    ancestors are never included.
    """
    proc = Path("/proc")
    if not proc.is_dir():  # pragma: no cover
        return []
    directory = Path(directory).resolve()
    names = set(ENGINE_PROCESS_NAMES) | {Path(n).name[:15] for n in extra_names}
    skip = _ancestors()
    uid = os.getuid()
    found: list[int] = []

    def inside(path: Path | None) -> bool:
        return path is not None and (path == directory or directory in path.parents)

    for entry in proc.iterdir():
        if not entry.name.isdigit() or int(entry.name) in skip:
            continue
        try:
            if entry.stat().st_uid != uid or not process_alive(int(entry.name)):
                continue
            if inside(_engine_dir_of(entry)):
                found.append(int(entry.name))
                continue
            comm = (entry / "comm").read_text().strip()
            cwd = Path(os.readlink(entry / "cwd"))
        except OSError:
            continue
        if comm in names and inside(cwd):
            found.append(int(entry.name))
    return found


def stop_engines_in(directory: Path, extra_names: Sequence[str] = (), timeout_s: float = 10.0) -> list[int]:
    """Stop engine processes still working in ``directory``; return their pids.

    Engines run under a supervisor that stops them when their runner dies, but engines of an
    older runner, or of one whose supervisor was killed too, may be left behind, still writing
    into the run directory. Before such a directory is run again the processes
    :func:`engine_processes_in` finds are sent SIGTERM, then SIGKILL. Linux only.
    """
    found = engine_processes_in(directory, extra_names)
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in found:
            try:
                os.kill(pid, sig)
            except (ProcessLookupError, PermissionError):
                pass
        t_end = time.monotonic() + (timeout_s if sig == signal.SIGTERM else 5.0)
        while time.monotonic() < t_end and any(process_alive(p) for p in found):
            time.sleep(0.05)
        if not any(process_alive(p) for p in found):
            break
    return found
