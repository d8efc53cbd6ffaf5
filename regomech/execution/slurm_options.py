"""sbatch options, checked before anything is submitted: time limit, memory, names, partitions."""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

from regomech.errors import ExecutorError


class SlurmOptionsError(ExecutorError, ValueError):
    """An sbatch option, a command list or a job id is malformed; nothing was submitted."""


# Slurm --time formats: M, M:S, H:M:S, D-H, D-H:M, D-H:M:S.
_TIME_RE = re.compile(
    r"^(?:(?P<m>\d+)"
    r"|(?P<m2>\d+):(?P<s2>\d{1,2})"
    r"|(?P<h3>\d+):(?P<m3>\d{1,2}):(?P<s3>\d{1,2})"
    r"|(?P<d4>\d+)-(?P<h4>\d{1,2})"
    r"|(?P<d5>\d+)-(?P<h5>\d{1,2}):(?P<m5>\d{1,2})"
    r"|(?P<d6>\d+)-(?P<h6>\d{1,2}):(?P<m6>\d{1,2}):(?P<s6>\d{1,2}))$"
)
_MEM_RE = re.compile(r"^(?P<n>\d+)(?P<unit>[KMGT]?)$")
_MEM_FACTOR_MIB = {"K": 1.0 / 1024.0, "": 1.0, "M": 1.0, "G": 1024.0, "T": 1024.0 * 1024.0}
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,127}$")


# --------------------------------------------------------------------------------------------
# options
# --------------------------------------------------------------------------------------------


def _check_time_limit(value: str) -> None:
    m = _TIME_RE.match(value) if isinstance(value, str) else None
    if m is None:
        raise SlurmOptionsError(
            f"time_limit {value!r} is not a Slurm time: use HH:MM:SS (e.g. '01:00:00'), "
            "D-HH:MM:SS, D-HH, MM:SS or minutes"
        )
    g = {k: int(v) for k, v in m.groupdict().items() if v is not None}
    for key, top in (("s2", 60), ("m3", 60), ("s3", 60), ("h4", 24), ("h5", 24), ("m5", 60),
                     ("h6", 24), ("m6", 60), ("s6", 60)):
        if key in g and g[key] >= top:
            raise SlurmOptionsError(f"time_limit {value!r}: field {g[key]} out of range")
    if sum(g.values()) == 0:
        raise SlurmOptionsError(f"time_limit {value!r} is zero (Slurm reads 0 as 'no limit')")


def _mem_mib(value: str) -> float:
    m = _MEM_RE.match(value) if isinstance(value, str) else None
    if m is None or int(m["n"]) == 0:
        raise SlurmOptionsError(
            f"mem_per_task {value!r} is not a memory size: use a positive integer with an "
            "optional unit K, M, G or T (e.g. '2G', '500M')"
        )
    return int(m["n"]) * _MEM_FACTOR_MIB[m["unit"]]


def check_int_option(name: str, value: object, minimum: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise SlurmOptionsError(f"{name} must be an integer >= {minimum}, got {value!r}")


@dataclass(frozen=True)
class SlurmOptions:
    """sbatch settings shared by every task of a job array.

    ``mem_per_task`` is the memory of one MPI rank (one of ``ntasks``); it is passed as
    ``--mem-per-cpu`` divided by ``cpus_per_task``. ``ntasks`` is the number of MPI ranks each
    array task gets (the task's command starts them, e.g. with ``srun`` or ``mpirun``).
    ``max_parallel`` caps how many array tasks run at once (``--array=...%N``).
    """

    partition: str | None = None
    time_limit: str = "01:00:00"
    mem_per_task: str | None = None
    account: str | None = None
    cpus_per_task: int = 1
    ntasks: int = 1
    extra_sbatch_lines: tuple[str, ...] = ()
    job_name: str = "regomech"
    max_parallel: int | None = None

    def __post_init__(self) -> None:
        for field in ("partition", "account"):
            value = getattr(self, field)
            if value is not None and (not isinstance(value, str) or not _NAME_RE.match(value)):
                raise SlurmOptionsError(
                    f"{field} {value!r} is not a valid Slurm name (letters, digits, '._+-')"
                )
        if not isinstance(self.job_name, str) or not _NAME_RE.match(self.job_name):
            raise SlurmOptionsError(
                f"job_name {self.job_name!r} must be 1-128 characters of letters, digits, '._+-'"
            )
        _check_time_limit(self.time_limit)
        if self.mem_per_task is not None:
            _mem_mib(self.mem_per_task)
        check_int_option("cpus_per_task", self.cpus_per_task)
        check_int_option("ntasks", self.ntasks)
        if self.max_parallel is not None:
            check_int_option("max_parallel", self.max_parallel)
        if isinstance(self.extra_sbatch_lines, str) or not isinstance(
            self.extra_sbatch_lines, tuple
        ):
            raise SlurmOptionsError(
                "extra_sbatch_lines must be a tuple of strings, e.g. ('#SBATCH --qos=short',), "
                f"got {type(self.extra_sbatch_lines).__name__}"
            )
        for line in self.extra_sbatch_lines:
            if not isinstance(line, str):
                raise SlurmOptionsError(f"extra_sbatch_lines entry {line!r} is not a string")
            if "\n" in line or "\r" in line or "\0" in line:
                raise SlurmOptionsError(
                    f"extra_sbatch_lines entry {line!r} contains a newline or NUL: "
                    "give one '#SBATCH ...' directive per entry"
                )
            if not line.startswith("#SBATCH ") or not line[len("#SBATCH "):].strip():
                raise SlurmOptionsError(
                    f"extra_sbatch_lines entry {line!r} must start with '#SBATCH ' followed by "
                    "an option, e.g. '#SBATCH --qos=short'"
                )

    def sbatch_directives(self) -> list[str]:
        """The ``#SBATCH`` lines for these options (without array, output and chdir lines)."""
        lines = [
            f"#SBATCH --job-name={self.job_name}",
            f"#SBATCH --time={self.time_limit}",
            f"#SBATCH --ntasks={self.ntasks}",
            f"#SBATCH --cpus-per-task={self.cpus_per_task}",
        ]
        if self.partition is not None:
            lines.append(f"#SBATCH --partition={self.partition}")
        if self.account is not None:
            lines.append(f"#SBATCH --account={self.account}")
        if self.mem_per_task is not None:
            per_cpu = math.ceil(_mem_mib(self.mem_per_task) / self.cpus_per_task)
            lines.append(f"#SBATCH --mem-per-cpu={per_cpu}M")
        lines.extend(self.extra_sbatch_lines)
        return lines


