"""Running LIGGGHTS: one run = one directory, one deck, captured log and screen.

ASE-calculator style: the caller writes the deck, :meth:`Engine.run` runs it and
checks the outcome, parsers read the files. The executable is named explicitly
(study ``[engine]``, overridden by ``REGOMECH_LIGGGHTS``); nothing searches the
disk for it. Output is line-buffered (``stdbuf -oL``) because LIGGGHTS error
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
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from regomech import __version__
from regomech.config import EngineConfig
from regomech.errors import EngineError

ENV_EXECUTABLE = "REGOMECH_LIGGGHTS"
ProgressCallback = Callable[[int, int], None]

_VERSION_RE = re.compile(r"LIGGGHTS \(Version ([^,)]+)")
_THERMO_STEP_RE = re.compile(rb"^\s*(\d+)\s+[-+0-9.eE]")
_BAD_LINE_RE = re.compile(
    r"(ERROR|Lost atoms|lost atoms|Dangerous builds = [1-9]|\bnan\b|\binf\b|Segmentation fault|"
    r"Signal: |exited on signal|MPI_ABORT|Out of range atoms)",
    re.IGNORECASE,
)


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

    @classmethod
    def from_config(
        cls, cfg: EngineConfig, ranks: int | None = None, environ: Mapping[str, str] | None = None
    ) -> "Engine":
        env = os.environ if environ is None else environ
        exe = env.get(ENV_EXECUTABLE) or cfg.executable
        return cls(
            executable=exe,
            ranks=ranks if ranks is not None else cfg.ranks,
            mpirun=cfg.mpirun,
            mpirun_args=tuple(cfg.mpirun_args),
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
        """The engine's version string, e.g. 'LIGGGHTS-PUBLIC 3.8.0'."""
        if self._version is None:
            exe = self.resolved_executable()
            try:
                with tempfile.TemporaryDirectory(prefix="regomech-version-") as scratch:
                    proc = subprocess.run(
                        [exe, "-log", "none", "-h"], capture_output=True, timeout=60,
                        stdin=subprocess.DEVNULL, cwd=scratch,
                    )
            except subprocess.TimeoutExpired:
                raise EngineError(f"{exe} -h did not answer within 60 s") from None
            text = proc.stdout.decode(errors="replace") + proc.stderr.decode(errors="replace")
            m = _VERSION_RE.search(text)
            if m is None:
                raise EngineError(f"{exe} -h printed no LIGGGHTS version line", excerpt=text[:2000])
            self._version = m.group(1).strip()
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
        deck_sha = hashlib.sha256(deck.read_bytes()).hexdigest()
        limit = walltime_s if walltime_s is not None else self.walltime_s
        env = dict(os.environ)
        env.setdefault("OMPI_MCA_rmaps_base_oversubscribe", "1")
        env["OMPI_ALLOW_RUN_AS_ROOT"] = "1"
        env["OMPI_ALLOW_RUN_AS_ROOT_CONFIRM"] = "1"
        for stale in (log, screen):
            stale.unlink(missing_ok=True)
        t0 = time.monotonic()
        with open(screen, "wb") as out:
            proc = subprocess.Popen(
                cmd, cwd=run_dir, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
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
            seen: set[int] = set()
            sel = [i for i in keep if not (i in seen or seen.add(i))][:max_lines]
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


def _write_provenance(path: Path, record: dict[str, Any]) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=2, sort_keys=True, default=str))
    tmp.replace(path)
