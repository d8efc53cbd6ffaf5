"""Engine supervisor: ``python -I -S supervise.py PARENT_PID -- COMMAND...`` (Linux; stdlib only).

:meth:`regomech.engine.liggghts.Engine.run` starts every engine through this wrapper so that no engine
process outlives its runner:

- the supervisor asks for a parent-death signal (SIGTERM) first thing, and exits at once if its
  parent (``PARENT_PID``, the runner) is already gone, so even a runner killed by SIGKILL makes
  the supervisor stop the engine;
- the supervisor is a child subreaper (``PR_SET_CHILD_SUBREAPER``): descendants that detach
  themselves (double fork, ``setsid``) are re-parented to it and stay findable;
- the engine itself gets a parent-death SIGKILL, in case the supervisor is killed outright;
- when the engine exits, or the supervisor is told to stop (SIGTERM, SIGINT, SIGHUP), every
  remaining descendant is sent SIGTERM, then SIGKILL after a grace period.

The exit status is the engine's; an engine killed by a signal makes the supervisor die of the
same signal, so the runner sees the same return code as without the wrapper. Kept free of
regomech imports: it starts in a few tens of milliseconds.
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys
import time

PR_SET_PDEATHSIG = 1
PR_SET_CHILD_SUBREAPER = 36
GRACE_S = 3.0


class _Stop(Exception):
    """Raised by the signal handler: stop the engine and everything it started."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _prctl(option: int, value: int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(option, value, 0, 0, 0)


def _descendants(root: int) -> list[int]:
    """Every living process below ``root`` (by parent links in /proc)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as fh:
                stat = fh.read().decode(errors="replace")
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(int(entry))
    out: list[int] = []
    todo = [root]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def _reap() -> None:
    """Collect every exited child without blocking."""
    while True:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return


def _stop_all(grace_s: float = GRACE_S) -> None:
    """SIGTERM every descendant, then SIGKILL what is left after ``grace_s``."""
    me = os.getpid()
    for sig in (signal.SIGTERM, signal.SIGKILL):
        pids = _descendants(me)
        if not pids:
            return
        for pid in pids:
            try:
                os.kill(pid, sig)
            except (ProcessLookupError, PermissionError):
                pass
        t_end = time.monotonic() + (grace_s if sig == signal.SIGTERM else 5.0)
        while time.monotonic() < t_end:
            _reap()
            if not _descendants(me):
                return
            time.sleep(0.05)


def _exit_like(status: int) -> None:
    """Exit with the engine's wait status: its exit code, or death by its signal."""
    if os.WIFSIGNALED(status):
        sig = os.WTERMSIG(status)
        signal.signal(sig, signal.SIG_DFL)
        os.kill(os.getpid(), sig)
        time.sleep(1.0)
        os._exit(128 + sig)
    os._exit(os.WEXITSTATUS(status) if os.WIFEXITED(status) else 1)


def main(argv: list[str]) -> None:
    """Run the command after ``--`` under supervision; never returns."""
    if len(argv) < 3 or argv[1] != "--" or not argv[0].isdigit():
        sys.stderr.write("usage: supervise.py PARENT_PID -- COMMAND [ARGS...]\n")
        os._exit(2)
    cmd = argv[2:]
    _prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != int(argv[0]):  # the runner died before the death signal was armed
        os._exit(128 + signal.SIGTERM)
    _prctl(PR_SET_CHILD_SUBREAPER, 1)

    def on_signal(signum: int, frame: object) -> None:  # noqa: ARG001 - handler signature
        raise _Stop(signum)

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, on_signal)
    me = os.getpid()
    engine = os.fork()
    if engine == 0:  # the engine
        try:
            for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
                signal.signal(sig, signal.SIG_DFL)
            _prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
            if os.getppid() != me:
                os._exit(137)
            os.execvp(cmd[0], cmd)
        except OSError as err:
            sys.stderr.write(f"regomech supervisor: cannot start {cmd[0]}: {err.strerror}\n")
        finally:
            os._exit(127)
    status = 1
    try:
        while True:
            try:
                pid, wstatus = os.waitpid(-1, 0)
            except ChildProcessError:
                break
            if pid == engine:
                status = wstatus
                break
        _stop_all()
    except _Stop as stop:
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            signal.signal(sig, signal.SIG_IGN)
        _stop_all()
        signal.signal(stop.signum, signal.SIG_DFL)
        os.kill(me, stop.signum)
        time.sleep(1.0)
        os._exit(128 + stop.signum)
    _exit_like(status)


if __name__ == "__main__":
    main(sys.argv[1:])
