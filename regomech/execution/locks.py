"""Locks on study, case and bed directories (``fcntl.flock``), and stopping stale engines.

A lock is released by the kernel when its holder dies, even by SIGKILL. Records are changed
only by the holder of their directory's lock (:func:`_mark` takes it for a one-off update).
"""
from __future__ import annotations

import fcntl
import os
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from regomech.engine.processes import _ancestors as _engine_ancestors
from regomech.engine.processes import process_alive, stop_engines_in
from regomech.errors import ExecutorError
from regomech.execution.layout import now_iso, read_record
from regomech.util import write_json_atomic

LOCK_NAME = ".lock"


# ---------------------------------------------------------------- locks
class FileLock:
    """An exclusive ``flock`` on a file; released on :meth:`release` or when the process dies."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._fd: int | None = None

    def acquire(self, blocking: bool = False, timeout_s: float | None = None) -> bool:
        """Take the lock; False when another process holds it (after ``timeout_s`` if given)."""
        if self._fd is not None:
            return True
        if timeout_s is not None and not blocking:
            t_end = time.monotonic() + timeout_s
            while not self.acquire():
                if time.monotonic() >= t_end:
                    return False
                time.sleep(0.05)
            return True
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            os.close(fd)
            return False
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        try:  # who holds it, for humans; the lock itself is the flock
            os.ftruncate(fd, 0)
            os.write(fd, f"{socket.gethostname()} {os.getpid()} {now_iso()}\n".encode())
        except OSError:
            pass
        return True

    def release(self) -> None:
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

    def holder(self) -> str:
        """Who holds the lock, as written by the holder: ``"HOST PID START"`` (or ``"?"``)."""
        try:
            return self.path.read_text().strip() or "?"
        except OSError:
            return "?"

    def holder_text(self) -> str:
        """The holder in words: ``pid 123 on host vm, started 2026-...``."""
        parts = self.holder().split()
        if len(parts) == 3:
            host, pid, start = parts
            return f"pid {pid} on host {host}, started {start}"
        return f"an unknown process ({self.holder()})"

    def __enter__(self) -> "FileLock":
        if not self.acquire():
            raise ExecutorError(
                f"{self.path.parent} is in use by another runner: {self.holder_text()} (lock {self.path})"
            )
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def lock_is_held(path: Path) -> bool:
    """Whether some process (this one included) holds the flock on ``path``."""
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # closing drops a lock taken here
    return False


@contextmanager
def _try_lock(path: Path) -> Iterator[bool]:
    lock = FileLock(path)
    got = lock.acquire()
    try:
        yield got
    finally:
        if got:
            lock.release()


def study_lock(out_dir: Path) -> FileLock:
    """The lock a sweep runner holds on its study directory (use as a context manager)."""
    return FileLock(Path(out_dir) / LOCK_NAME)


# ---------------------------------------------------------------- stale engines
_ancestors = _engine_ancestors
_alive = process_alive


def stop_stale_engines(directory: Path, extra_names: Sequence[str] = (), timeout_s: float = 10.0) -> list[int]:
    """Stop engine processes still working in ``directory``: :func:`regomech.engine.liggghts.stop_engines_in`."""
    return stop_engines_in(directory, extra_names, timeout_s)


def _mark(
    record_path: Path, lock_path: Path, when: Callable[[dict[str, Any]], bool] | None = None, **updates: Any
) -> bool:
    """Update a record under its lock; skipped (False) while someone runs it or unless ``when(record)``."""
    with _try_lock(lock_path) as got:
        if not got:
            return False
        rec = read_record(record_path) or {}
        if when is not None and not when(rec):
            return False
        rec.update(updates)
        write_json_atomic(record_path, rec)
        return True
