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
from regomech.errors import EngineError
from regomech.engine.settings import (
    DISK_FULL_BYTES,
    ENV_ENGINE_DIR,
    ENV_EXECUTABLE,
    check_mpirun_args,
    check_ranks,
    engine_settings,
    user_config_path,
)
from regomech.util import write_json_atomic


_SUPERVISOR = Path(__file__).with_name("supervise.py")
_VERSION_CACHE: dict[str, str] = {}  # executable key -> version, for this process
ProgressCallback = Callable[[int, int], None]

_VERSION_RE = re.compile(r"LIGGGHTS \(Version ([^,)]+)")
_THERMO_STEP_RE = re.compile(rb"^\s*(\d+)\s+[-+0-9.eE]")
_BAD_LINE_RE = re.compile(
    r"(ERROR|Lost atoms|lost atoms|Dangerous builds = [1-9]|\bnan\b|\binf\b|Segmentation fault|"
    r"Signal: |exited on signal|MPI_ABORT|Out of range atoms)",
    re.IGNORECASE,
)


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
        write_json_atomic(path, known)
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
    #: reruns of a run that died of SIGSEGV (each logged in provenance.json and the warnings)
    segfault_retries: int = 1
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
        crashes: list[dict[str, Any]] = []
        while True:
            rc, wall, timed_out = self._run_once(cmd, run_dir, screen, env, limit, total_steps, progress)
            if timed_out or not _died_of_segfault(rc, screen) or len(crashes) >= self.segfault_retries:
                break
            # LIGGGHTS 3.8 (Debian's OpenMPI build) very rarely dies of SIGSEGV in a deck that
            # runs cleanly again (about 1 run in 150 in session 4's CI, never reproduced): rerun
            # it once, keeping the crashed run's screen and log and saying so in provenance
            excerpt = failure_excerpt(log, screen)
            kept = _keep_crash_output(log, screen, len(crashes) + 1)
            crashes.append({"returncode": rc, "wall_s": round(wall, 3), "kept": kept, "excerpt": excerpt})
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
                "segfault_reruns": crashes,
            },
        )
        if timed_out:
            raise EngineError(
                f"LIGGGHTS run in {run_dir} exceeded the wall-time limit of {limit:.0f} s and was stopped",
                excerpt=failure_excerpt(log, screen),
                run_dir=str(run_dir),
            )
        bad = scan_for_problems(log, screen, allow_patterns)
        teardown = _teardown_crash_report(rc, bad)
        if teardown:
            # LIGGGHTS exited 0, so its deck ran to the end; the report is OpenMPI's, of a helper
            # process (the singleton's orted) dying at teardown, after every output was written
            _note_teardown_crash(run_dir / "provenance.json", teardown)
            bad = []
        if rc != 0 or bad:
            what = f"exit code {rc}" if rc != 0 else "problems in its output"
            raise EngineError(
                f"LIGGGHTS run in {run_dir} failed ({what})",
                excerpt=failure_excerpt(log, screen),
                run_dir=str(run_dir),
            )
        warn = ((f"WARNING: an OpenMPI helper process reported a crash after LIGGGHTS finished its deck "
                 f"(exit 0; {len(teardown)} report line(s) kept in provenance.json, teardown_crash)",) if teardown else ()) + tuple(
            f"WARNING: LIGGGHTS died of a segmentation fault (exit {c['returncode']}) after {c['wall_s']:.1f} s "
            f"and was run again; its output is kept as {', '.join(c['kept'])}"
            for c in crashes
        ) + tuple(line for line in _read_lines(screen) if line.startswith("WARNING"))
        return RunResult(run_dir, deck, log, screen, rc, wall, version, deck_sha, warn[:50])

    def _run_once(
        self,
        cmd: list[str],
        run_dir: Path,
        screen: Path,
        env: dict[str, str],
        limit: float,
        total_steps: int | None,
        progress: ProgressCallback | None,
    ) -> tuple[int, float, bool]:
        """One supervised engine process: (return code, wall seconds, stopped at the wall-time limit)."""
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
        rc = proc.returncode if proc.returncode is not None else -9
        return rc, time.monotonic() - t0, timed_out


#: OpenMPI's signal report: every line prefixed "[host:pid]" (its handler's format)
_OMPI_REPORT_RE = re.compile(r"^\[[^\]\s]+:\d+\] ")


def _teardown_crash_report(returncode: int, bad: Sequence[str]) -> list[str]:
    """The problem lines, if they are only OpenMPI's signal report and LIGGGHTS itself exited 0.

    Seen about once in 150 runs on Debian's build (sessions 4 and 5): the deck finishes, prints
    its last ``run 0`` statistics, and a "[host:pid] Signal: Segmentation fault" report follows
    while the exit status is 0. LIGGGHTS exits 0 only at the end of its input, so the run is
    complete; any other problem line, or a non-zero exit, is still a failure."""
    if returncode != 0 or not bad or not all(_OMPI_REPORT_RE.match(line) for line in bad):
        return []
    return list(bad)


def _note_teardown_crash(provenance: Path, lines: list[str]) -> None:
    try:
        record = json.loads(provenance.read_text())
    except (OSError, ValueError):
        return
    record["teardown_crash"] = lines[:20]
    _write_provenance(provenance, record)


def _died_of_segfault(returncode: int, screen: Path) -> bool:
    """The engine died of SIGSEGV: its signal, the shell-style 139, or OpenMPI's signal report."""
    if returncode in (-signal.SIGSEGV, 128 + signal.SIGSEGV):
        return True
    return returncode != 0 and any("Segmentation fault" in line for line in _read_lines(screen))


def _keep_crash_output(log: Path, screen: Path, attempt: int) -> list[str]:
    """Move a crashed attempt's log and screen aside (``*.segfault-N``); the names kept."""
    kept = []
    for path in (screen, log):
        if path.exists():
            target = path.with_name(f"{path.name}.segfault-{attempt}")
            os.replace(path, target)
            kept.append(target.name)
    return kept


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
    try:
        write_json_atomic(path, json.loads(json.dumps(record, sort_keys=True, default=str)))
    except OSError as err:
        raise EngineError(f"cannot write {path}: {err.strerror}", run_dir=str(path.parent)) from None


