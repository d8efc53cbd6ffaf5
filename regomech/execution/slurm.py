"""A small typed wrapper over the Slurm command-line tools (sbatch, squeue, sacct, scancel, sinfo).

Every command is run through :mod:`subprocess` with an explicit argument list (never a shell).
Failures raise :class:`~regomech.errors.ExecutorError` carrying the command's stderr; nothing
here prints or exits.

Job arrays: :func:`render_array_script` writes an sbatch script whose array task ``i`` runs line
``i + 1`` of a task-list file (``tasks.txt``) with ``bash -c``; each task's stdout/stderr go to
``<log_dir>/<array job id>_<task id>.out`` / ``.err``.

Job states: live jobs *and* jobs that finished less than ``MinJobAge`` seconds ago are read with
``squeue --states=all`` (which shows COMPLETED, FAILED, ... while slurmctld still holds the
record). Jobs slurmctld has already forgotten are looked up with ``sacct`` when accounting
storage is configured; without it (``AccountingStorageType=accounting_storage/none``) sacct
only answers "Slurm accounting storage is disabled" and such jobs are reported ``UNKNOWN``.
"""
from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from regomech.errors import ExecutorError
from regomech.execution.slurm_options import SlurmOptions, SlurmOptionsError
from regomech.execution.slurm_script import array_spec, render_array_script, write_task_list

_JOB_ID_RE = re.compile(r"^\d+(?:_\d+)?$")
_ARRAY_RE = re.compile(r"^\d+(?:-\d+(?::\d+)?)?(?:,\d+(?:-\d+(?::\d+)?)?)*(?:%\d+)?$")
_DEPENDENCY_TYPES = frozenset({"after", "afterok", "afternotok", "afterany", "aftercorr"})
_UP_NODE_STATES = frozenset({"idle", "mixed", "allocated", "completing"})


__all__ = [
    "ACTIVE_STATES",
    "TERMINAL_STATES",
    "JobInfo",
    "SlurmOptions",
    "SlurmOptionsError",
    "array_spec",
    "cancel",
    "job_info",
    "job_states",
    "render_array_script",
    "slurm_available",
    "submit",
    "wait",
    "write_task_list",
]


#: States after which a job (or array task) will not run again by itself.
TERMINAL_STATES: frozenset[str] = frozenset(
    {
        "COMPLETED",
        "FAILED",
        "CANCELLED",
        "TIMEOUT",
        "NODE_FAIL",
        "PREEMPTED",
        "BOOT_FAIL",
        "DEADLINE",
        "OUT_OF_MEMORY",
        "REVOKED",
        "SPECIAL_EXIT",
    }
)
#: States of a job that is queued or running.
ACTIVE_STATES: frozenset[str] = frozenset(
    {
        "PENDING",
        "CONFIGURING",
        "RUNNING",
        "COMPLETING",
        "SUSPENDED",
        "REQUEUED",
        "REQUEUE_FED",
        "REQUEUE_HOLD",
        "RESIZING",
        "SIGNALING",
        "STAGE_OUT",
        "STOPPED",
        "RESV_DEL_HOLD",
    }
)
#: Reported for a job id that neither squeue nor sacct knows (purged after MinJobAge or bogus).
UNKNOWN = "UNKNOWN"

_CMD_TIMEOUT_S = 60.0
# --------------------------------------------------------------------------------------------
# commands
# --------------------------------------------------------------------------------------------


def _run(args: list[str], timeout_s: float = _CMD_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
    """Run a Slurm command; raise ExecutorError if it cannot start or times out."""
    try:
        return subprocess.run(
            args,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
            stdin=subprocess.DEVNULL,
        )
    except FileNotFoundError as exc:
        raise ExecutorError(f"{args[0]} not found: is Slurm installed and on PATH?") from exc
    except subprocess.TimeoutExpired as exc:
        raise ExecutorError(f"{shlex.join(args)} did not finish within {timeout_s:g} s") from exc
    except OSError as exc:
        raise ExecutorError(f"cannot run {shlex.join(args)}: {exc}") from exc


def _fail(args: list[str], proc: subprocess.CompletedProcess[str]) -> ExecutorError:
    detail = (proc.stderr or "").strip() or (proc.stdout or "").strip() or "(no output)"
    return ExecutorError(f"{shlex.join(args)} failed with exit status {proc.returncode}: {detail}")


def _ids(job_ids: str | Iterable[str | int], what: str = "job id") -> list[str]:
    """Normalise one id or many to a list of validated strings (``'123'`` or ``'123_4'``)."""
    items: Iterable[str | int] = [job_ids] if isinstance(job_ids, (str, int)) else job_ids
    out: list[str] = []
    for item in items:
        if isinstance(item, bool):
            raise SlurmOptionsError(f"{what} {item!r} is not a Slurm job id")
        text = str(item).strip()
        if not _JOB_ID_RE.match(text):
            raise SlurmOptionsError(
                f"{what} {item!r} is not a Slurm job id (expected '123' or '123_4')"
            )
        if text not in out:
            out.append(text)
    return out


def submit(
    script_path: Path,
    array: str | None = None,
    dependency: Sequence[str] = (),
    dependency_type: str = "afterok",
) -> str:
    """Submit ``script_path`` with ``sbatch --parsable``; return the job id.

    ``array`` (e.g. ``'0-9%4'``) overrides the script's ``#SBATCH --array``. ``dependency``
    ids (jobs or array tasks) become ``--dependency=<dependency_type>:ID:ID``.
    """
    script_path = Path(script_path)
    if not script_path.is_file():
        raise ExecutorError(f"sbatch script {script_path} does not exist")
    args = ["sbatch", "--parsable"]
    if array is not None:
        if not isinstance(array, str) or not _ARRAY_RE.match(array):
            raise SlurmOptionsError(f"array {array!r} is not a Slurm array spec like '0-9%4'")
        args.append(f"--array={array}")
    deps = _ids(dependency, "dependency") if dependency else []
    if deps:
        if dependency_type not in _DEPENDENCY_TYPES:
            raise SlurmOptionsError(
                f"dependency_type {dependency_type!r} is not one of "
                f"{', '.join(sorted(_DEPENDENCY_TYPES))}"
            )
        args.append(f"--dependency={dependency_type}:{':'.join(deps)}")
    args.append(str(script_path))
    proc = _run(args)
    if proc.returncode != 0:
        raise _fail(args, proc)
    # --parsable prints "<id>" or "<id>;<cluster>"; warnings may precede it on other lines.
    lines = [ln.strip() for ln in proc.stdout.splitlines() if ln.strip()]
    job_id = lines[-1].split(";", 1)[0] if lines else ""
    if not job_id.isdigit():
        raise ExecutorError(
            f"{shlex.join(args)}: cannot read a job id from {proc.stdout!r} "
            f"(stderr: {proc.stderr.strip()!r})"
        )
    return job_id


@dataclass(frozen=True)
class JobInfo:
    """State of one job or array task; ``reason`` is squeue's (e.g. 'Dependency', 'None')."""

    state: str
    reason: str = ""


def _matches(requested: str, key: str, raw_id: str) -> bool:
    """Whether the squeue row ``key`` (``%i``, e.g. '12_3') with job id ``raw_id`` is wanted."""
    if "_" in requested:
        return key == requested
    return key == requested or key.startswith(requested + "_") or raw_id == requested


def _squeue(ids: list[str]) -> list[tuple[str, str, str, str]]:
    args = ["squeue", "--noheader", "--array", "--all", "--states=all",
            f"--jobs={','.join(ids)}", "--format=%i|%A|%T|%r"]
    proc = _run(args)
    if proc.returncode != 0:
        # squeue fails when *none* of the ids is known (a mix of known and unknown succeeds).
        if "Invalid job id" in proc.stderr:
            return []
        raise _fail(args, proc)
    rows = []
    for line in proc.stdout.splitlines():
        parts = line.strip().split("|")
        if len(parts) == 4 and parts[0]:
            rows.append((parts[0], parts[1], parts[2].strip(), parts[3].strip()))
    return rows


def _sacct(ids: list[str]) -> list[tuple[str, str, str, str]] | None:
    """Rows from sacct, or None when sacct is missing or accounting storage is disabled."""
    if shutil.which("sacct") is None:
        return None
    args = ["sacct", "--noheader", "--parsable2", "--allocations",
            f"--jobs={','.join(ids)}", "--format=JobID,JobIDRaw,State,Reason"]
    proc = _run(args)
    if proc.returncode != 0:
        if "accounting storage is disabled" in (proc.stderr + proc.stdout).lower():
            return None
        raise _fail(args, proc)
    rows = []
    for line in proc.stdout.splitlines():
        parts = line.strip().split("|")
        if len(parts) >= 3 and parts[0]:
            # State may read "CANCELLED by 0"; a pending array reads "12_[0-3]" (skip it).
            if "[" in parts[0]:
                continue
            state = parts[2].split()[0] if parts[2].split() else UNKNOWN
            rows.append((parts[0], parts[1], state, parts[3] if len(parts) > 3 else ""))
    return rows


def job_info(job_ids: str | Iterable[str]) -> dict[str, JobInfo]:
    """State and reason of each job or array task named by ``job_ids``.

    An array job id (``'123'``) expands to one entry per task (``'123_0'``, ``'123_1'``, ...);
    a task id (``'123_4'``) gives that task; a plain job gives itself. An id that Slurm does not
    know (purged after ``MinJobAge`` without accounting storage, or never submitted) maps to
    ``'UNKNOWN'`` under the id as given.
    """
    ids = _ids(job_ids)
    if not ids:
        return {}
    result: dict[str, JobInfo] = {}
    missing: list[str] = []

    def take(rows: list[tuple[str, str, str, str]], wanted: list[str]) -> list[str]:
        unmatched = []
        for req in wanted:
            hit = False
            for key, raw, state, reason in rows:
                if _matches(req, key, raw):
                    result[key] = JobInfo(state=state, reason=reason)
                    hit = True
            if not hit:
                unmatched.append(req)
        return unmatched

    missing = take(_squeue(ids), ids)
    if missing:
        rows = _sacct(missing)
        if rows is not None:
            missing = take(rows, missing)
    for req in missing:
        result[req] = JobInfo(state=UNKNOWN)
    return result


def job_states(job_ids: str | Iterable[str]) -> dict[str, str]:
    """Map each job or array-task id (e.g. ``'123_4'``) to its Slurm state; see :func:`job_info`."""
    return {key: info.state for key, info in job_info(job_ids).items()}


def cancel(job_ids: str | Iterable[str]) -> None:
    """``scancel`` the given jobs or array tasks (finished or unknown ones are ignored)."""
    ids = _ids(job_ids)
    if not ids:
        return
    args = ["scancel", *ids]
    proc = _run(args)
    if proc.returncode != 0:
        benign = ("already completing or completed", "Invalid job id")
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        if not lines or not all(any(b in ln for b in benign) for ln in lines):
            raise _fail(args, proc)


def _cancel_targets(stuck: list[str]) -> list[str]:
    """Ids to scancel for the ``stuck`` keys: a whole array id when all its tasks are stuck.

    Cancelling the task id of a still-unsplit pending array (``scancel 21_0`` for a one-task
    array) makes slurmctld turn the array record into a plain job ``21`` (ArrayTaskId=NO_VAL),
    so the task would vanish from later queries; cancelling the array id keeps ``21_0``.
    """
    targets: list[str] = []
    whole: dict[str, bool] = {}
    for key in stuck:
        array_id = key.split("_", 1)[0]
        if "_" in key and array_id not in whole:
            # Ask about the whole array: tasks not waited for may be running (aftercorr).
            tasks = job_info([array_id])
            whole[array_id] = all(
                v.state == "PENDING" and v.reason == "DependencyNeverSatisfied"
                for v in tasks.values()
            )
        if "_" in key and whole[array_id]:
            if array_id not in targets:
                targets.append(array_id)
        elif key not in targets:
            targets.append(key)
    return targets


def wait(
    job_ids: str | Iterable[str],
    poll_s: float = 2.0,
    timeout_s: float | None = None,
    cancel_unsatisfiable: bool = True,
) -> dict[str, str]:
    """Poll until every job / array task is in a terminal state; return :func:`job_states`.

    A job left PENDING with reason ``DependencyNeverSatisfied`` (e.g. ``afterok`` on a job that
    failed) would wait forever: with ``cancel_unsatisfiable`` it is cancelled (and reported
    CANCELLED), otherwise ExecutorError is raised. Raises ExecutorError when ``timeout_s``
    passes first, when a job is UNKNOWN to Slurm, or when squeue keeps failing.
    """
    ids = _ids(job_ids)
    if poll_s <= 0:
        raise SlurmOptionsError(f"poll_s must be positive, got {poll_s!r}")
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    failures = 0
    cancelled: set[str] = set()
    while True:
        try:
            info = job_info(ids)
            failures = 0
        except SlurmOptionsError:
            raise
        except ExecutorError:
            # slurmctld may be briefly busy ("Socket timed out"); give up after a few polls.
            failures += 1
            if failures >= 5:
                raise
            info = None
        if info is not None:
            unknown = sorted(k for k, v in info.items() if v.state == UNKNOWN)
            if unknown:
                raise ExecutorError(
                    f"Slurm does not know job(s) {', '.join(unknown)}: never submitted, or "
                    "purged after MinJobAge (no accounting storage to ask instead)"
                )
            stuck = sorted(
                k for k, v in info.items()
                if v.state == "PENDING" and v.reason == "DependencyNeverSatisfied"
            )
            if stuck:
                if not cancel_unsatisfiable:
                    raise ExecutorError(
                        f"job(s) {', '.join(stuck)} can never start: DependencyNeverSatisfied"
                    )
                todo = _cancel_targets([k for k in stuck if k not in cancelled])
                if todo:
                    cancel(todo)
                    cancelled.update(k for k in stuck)
            if all(v.state in TERMINAL_STATES for v in info.values()):
                return {k: v.state for k, v in info.items()}
        if deadline is not None and time.monotonic() >= deadline:
            pending = (
                {k: v.state for k, v in info.items() if v.state not in TERMINAL_STATES}
                if info is not None
                else {}
            )
            raise ExecutorError(
                f"jobs {', '.join(ids)} not finished after {timeout_s:g} s; still: {pending}"
            )
        time.sleep(poll_s)


def slurm_available() -> bool:
    """True when ``sinfo`` runs and shows at least one node that can take jobs."""
    if shutil.which("sinfo") is None:
        return False
    try:
        proc = subprocess.run(
            ["sinfo", "--noheader", "--format=%T"],
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
            stdin=subprocess.DEVNULL,
        )
    except (OSError, subprocess.SubprocessError):
        return False
    if proc.returncode != 0:
        return False
    return any(line.strip().lower() in _UP_NODE_STATES for line in proc.stdout.splitlines())
