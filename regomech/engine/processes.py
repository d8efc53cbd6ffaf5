"""Engine processes left behind by a killed runner: finding them by their run directory, and stopping them."""
from __future__ import annotations

import os
import signal
import time
from collections.abc import Sequence
from pathlib import Path

from regomech.engine.settings import ENV_ENGINE_DIR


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
