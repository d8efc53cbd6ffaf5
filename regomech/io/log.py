"""Reader for LIGGGHTS log files (``-log``): thermo blocks of every ``run`` plus loop statistics.

LIGGGHTS 3.8 writes, per ``run``: ``Memory usage per processor = ...``, a thermo header that
starts with ``Step`` (``v_``/``c_`` prefixes dropped, ``f_w[3]`` shown as ``w[3]``), the thermo
rows (possibly interleaved with INFO/WARNING lines), ``Loop time of T on P procs for N steps
with A atoms``, a timing breakdown and ``Neighbor list builds = n`` / ``Dangerous builds = n``.
"""
from __future__ import annotations

import os
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from regomech.errors import ParseError
from regomech.io._common import PathLike, TruncatedOutputWarning, dedupe, warn_if_empty

__all__ = ["LOG_COLUMN_UNITS", "LogData", "read_log"]

#: Thermo keyword as printed in the header -> column name (SI units, ``units si``).
LOG_COLUMN_UNITS: dict[str, str] = {
    "Step": "step",
    "Atoms": "atoms",
    "KinEng": "ke_J",
    "CPU": "cpu_s",
    "Time": "time_s",
    "Volume": "volume_m3",
}

_INT_LOG_COLUMNS = frozenset({"step", "atoms"})

_NUM = r"[-+]?(?:\d+\.?\d*(?:[eE][-+]?\d+)?|\.\d+(?:[eE][-+]?\d+)?|nan|inf(?:inity)?)"
_INT = r"[-+]?\d+"
_NUMERIC_TOKEN = re.compile(rf"^{_NUM}$", re.IGNORECASE)
_LOOP = re.compile(
    r"^Loop time of\s+(\S+)\s+on\s+(\d+)\s+procs?\s+for\s+(\d+)\s+steps\s+with\s+(\d+)\s+atoms"
)
_NEIGH = re.compile(r"^Neighbor list builds\s*=\s*(\d+)")
_DANGER = re.compile(r"^Dangerous builds\s*=\s*(\d+)")
_MEMORY_LINES = ("Memory usage per processor", "Per MPI rank memory")
_VERSION = re.compile(r"^LIGGGHTS \(Version\s+([^,)]+)")


@dataclass
class LogData:
    """Everything a log says about its runs; lists are aligned with ``runs``.

    Metadata of a run whose ``Loop time`` line is missing (log truncated, engine error) is None.
    """

    runs: list[pd.DataFrame] = field(default_factory=list)
    loop_time_s: list[float | None] = field(default_factory=list)
    n_procs: list[int | None] = field(default_factory=list)
    n_steps: list[int | None] = field(default_factory=list)
    n_atoms: list[int | None] = field(default_factory=list)
    neighbor_builds: list[int | None] = field(default_factory=list)
    dangerous_builds: list[int | None] = field(default_factory=list)
    version: str | None = None
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def thermo(self, drop_setup_rows: bool = False) -> pd.DataFrame:
        """All runs in one table with a ``run_index`` column (columns united, gaps NaN).

        Each run's first row is its setup step, which repeats the previous run's last row;
        ``drop_setup_rows=True`` removes it (the field notes also advise this for mesh stress
        totals, which come out doubled on the setup step).
        """
        parts = []
        for i, df in enumerate(self.runs):
            part = df.iloc[1:] if drop_setup_rows else df
            parts.append(part.assign(run_index=np.int64(i)))
        if not parts:
            return pd.DataFrame({"run_index": pd.Series(dtype=np.int64)})
        out = pd.concat(parts, ignore_index=True)
        cols = ["run_index"] + [c for c in out.columns if c != "run_index"]
        return out[cols]


def thermo_column_names(header: Sequence[str]) -> list[str]:
    """Column names for a thermo header: well-known keywords get units, the rest lower-case."""
    return dedupe([LOG_COLUMN_UNITS.get(h, h.lower()) for h in header])


def _is_header(tokens: list[str], after_memory_line: bool, in_block: bool) -> bool:
    """A thermo header follows the memory-usage line; a ``Step``-led line is accepted too,
    but never inside a block, so that stray text (``print "Step ..."``) cannot split a run."""
    if not tokens or any(_NUMERIC_TOKEN.match(t) for t in tokens):
        return False
    return after_memory_line or (tokens[0] == "Step" and not in_block)


class _Run:
    """Rows of one thermo block collected as text and converted in one numpy call at the end."""

    def __init__(self, header: list[str]) -> None:
        self.header = header
        self.names = thermo_column_names(header)
        n = len(header)
        first = _INT if header[0] == "Step" else _NUM
        self.row = re.compile(rf"^\s*{first}(?:\s+{_NUM}){{{n - 1}}}\s*$", re.IGNORECASE)
        self.rows: list[str] = []
        #: rows parsed in one piece by _fast_block (then ``rows`` stays empty)
        self.values: np.ndarray | None = None

    @property
    def has_rows(self) -> bool:
        return bool(self.rows) or (self.values is not None and len(self.values) > 0)

    def frame(self) -> pd.DataFrame:
        n = len(self.names)
        if self.values is not None:
            values = self.values
        else:
            values = np.array(" ".join(self.rows).split(), dtype=np.float64).reshape(-1, n)
        df = pd.DataFrame(values, columns=self.names)
        for name in self.names:
            if name in _INT_LOG_COLUMNS:
                df[name] = df[name].astype(np.int64)
        return df


_DIRTY = re.compile(rb"[^-+.0-9eE \t\n]")  # a byte that cannot be part of a numeric row
_MESSAGE_START = (b"ERROR", b"WARNING")


def _numbers(body: bytes) -> np.ndarray:
    """Every number in ``body`` (numpy's C text parser); empty if anything else is in it."""
    if not body or body.isspace():
        return np.empty(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # older numpy warns, then stops
        try:
            return np.fromstring(body, dtype=np.float64, sep=" ")
        except ValueError:  # numpy 2: text that is not all numbers
            return np.empty(0)


def _count_rows(body: bytes) -> int:
    return body.count(b"\n") + (0 if body.endswith(b"\n") or not body or body.isspace() else 1)


def _fast_block(data: bytes, start: int, run: _Run, data_out: LogData) -> int | None:
    """Parse a thermo block's rows in one C call; return where its ``Loop time`` line starts.

    The block is everything from ``start`` to the next ``Loop time of`` line. When it holds
    only numbers (or numbers and ERROR/WARNING message lines, which are recorded) and every
    row has the header's width, the rows are converted by ``np.fromstring`` at C speed.
    Otherwise (no Loop line, or any other text inside) None: the caller walks the block
    line by line.
    """
    end = data.find(b"\nLoop time of", start - 1)
    if end == -1:
        return None
    end += 1
    body = data[start:end]
    n = len(run.names)
    values = _numbers(body)
    n_rows = _count_rows(body)
    messages: list[bytes] = []
    if values.size != n_rows * n and _DIRTY.search(body) is not None:
        # not all numbers: drop ERROR/WARNING lines (recorded), keep rows with nan/inf
        kept: list[bytes] = []
        for line in body.split(b"\n"):
            if _DIRTY.search(line) is None:
                kept.append(line)
            elif line.lstrip().startswith(_MESSAGE_START):
                messages.append(line.strip())
            elif run.row.match(line.decode("utf-8", "replace")):
                kept.append(line)
            else:
                return None
        body = b"\n".join(kept)
        values = _numbers(body)
        n_rows = _count_rows(body)
    if values.size != n_rows * n or n_rows == 0:
        return None
    values = values.reshape(n_rows, n)
    if run.header[0] == "Step" and not np.all(values[:, 0] == np.floor(values[:, 0])):
        return None
    run.values = values
    for m in messages:
        text = m.decode("utf-8", "replace")
        (data_out.errors if text.startswith("ERROR") else data_out.warnings).append(text)
    return end


_NUMBERISH = re.compile(r"^[-+.0-9eE]+$|^[-+]?(nan|inf(inity)?)$", re.IGNORECASE)


def _looks_like_row(stripped: str, run: _Run) -> bool:
    """A line inside a thermo block that was meant as a row but is not one (a corrupt number):
    it starts with a step number and its words are number-like, or it has the row's width
    with all but one word numeric. INFO/WARNING text does not look like this."""
    tokens = stripped.split()
    if not tokens or not re.fullmatch(_INT if run.header[0] == "Step" else _NUM, tokens[0], re.IGNORECASE):
        return False
    if all(_NUMBERISH.match(t) for t in tokens):
        return True
    n = len(run.names)
    return n >= 3 and len(tokens) == n and sum(bool(_NUMERIC_TOKEN.match(t)) for t in tokens) >= n - 1


_CONTROL = re.compile(rb"[\x00-\x08\x0e-\x1f\x7f]")
#: Above this fraction of control or non-UTF-8 bytes a file is binary, not a log. (LIGGGHTS
#: itself sometimes echoes a few stray bytes in an ERROR line, so a handful must pass.)
_BINARY_FRACTION = 0.05


def _check_text(path: PathLike, raw: bytes) -> None:
    """A log is text: a file whose bytes are more than 5 % control or non-UTF-8 bytes is refused."""
    text = raw.decode("utf-8", errors="replace")
    n_bad = text.count("\ufffd") + len(_CONTROL.findall(raw))
    if n_bad <= _BINARY_FRACTION * max(len(raw), 1):
        return
    first = _CONTROL.search(raw)
    at = first.start() if first else len(raw)
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError as err:
        at = min(at, err.start)
    lineno = raw.count(b"\n", 0, at) + 1
    raise ParseError(
        f"{os.fspath(path)}:{lineno}: not a LIGGGHTS log: binary data ({n_bad} of {len(raw)} bytes are not "
        f"text, the first at byte {at})"
    )


def read_log(path: PathLike) -> LogData:
    """Parse a LIGGGHTS log into one DataFrame per ``run`` plus per-run loop statistics.

    Lines inside a thermo block that are not rows of the header's width (INFO, WARNING,
    insertion reports) are skipped. If the file ends without a newline, its last line is
    treated as cut: it is not used as a row, and a :class:`TruncatedOutputWarning` is issued.

    A line inside a thermo block that looks like a row but is not one (``1.2.3`` for a
    number), and a file that is not text, raise :class:`ParseError` naming the file and line.
    An empty file gives an empty :class:`LogData` with an :class:`EmptyOutputWarning`.

    Speed: the lines around the thermo blocks are read one by one, but a block of rows (the
    bulk of a log) is handed whole to numpy's C parser when it holds only numbers and
    ERROR/WARNING lines (:func:`_fast_block`); other blocks are read line by line.
    """
    with open(path, "rb") as fh:
        raw = fh.read()
    data = LogData()
    if warn_if_empty(path, len(raw)):
        return data
    _check_text(path, raw)
    cut_line: int | None = None
    if raw and not raw.endswith(b"\n"):
        cut_line = raw.count(b"\n") + 1
        raw = raw[: raw.rfind(b"\n") + 1]
    raw = raw.replace(b"\r\n", b"\n") if b"\r" in raw else raw
    runs: list[_Run] = []
    current: _Run | None = None
    after_memory = False
    pos, size = 0, len(raw)
    while pos < size:
        nl = raw.find(b"\n", pos)
        line = raw[pos:nl].decode("utf-8", errors="replace")
        pos = nl + 1
        stripped = line.strip()
        if stripped.startswith("ERROR"):
            data.errors.append(stripped)
        elif stripped.startswith("WARNING"):
            data.warnings.append(stripped)
        if current is not None:
            if current.row.match(line):
                current.rows.append(line)
                continue
            if _looks_like_row(stripped, current):
                lineno = raw.count(b"\n", 0, pos)
                raise ParseError(
                    f"{os.fspath(path)}:{lineno}: corrupt thermo row (expected {len(current.names)} numbers "
                    f"under {' '.join(current.header)}): {stripped[:80]!r}"
                )
            m = _LOOP.match(stripped)
            if m:
                data.loop_time_s[-1] = float(m.group(1))
                data.n_procs[-1] = int(m.group(2))
                data.n_steps[-1] = int(m.group(3))
                data.n_atoms[-1] = int(m.group(4))
                current = None
                continue
        else:
            m = _NEIGH.match(stripped)
            if m and runs:
                data.neighbor_builds[-1] = int(m.group(1))
                continue
            m = _DANGER.match(stripped)
            if m and runs:
                data.dangerous_builds[-1] = int(m.group(1))
                continue
            if data.version is None:
                m = _VERSION.match(stripped)
                if m:
                    data.version = m.group(1).strip()
        tokens = stripped.split()
        if _is_header(tokens, after_memory, current is not None and current.has_rows):
            current = _Run(tokens)
            runs.append(current)
            for lst in (
                data.loop_time_s,
                data.n_procs,
                data.n_steps,
                data.n_atoms,
                data.neighbor_builds,
                data.dangerous_builds,
            ):
                lst.append(None)
            loop_at = _fast_block(raw, pos, current, data)
            if loop_at is not None:
                pos = loop_at  # the Loop line is read next, closing the run
        after_memory = stripped.startswith(_MEMORY_LINES)
    if cut_line is not None:
        warnings.warn(
            f"{os.fspath(path)}:{cut_line}: log ends mid-line (truncated); last line ignored",
            TruncatedOutputWarning,
            stacklevel=2,
        )
    # a header-like line with no rows and no loop statistics was not a run (stray text)
    keep = [i for i, r in enumerate(runs) if r.has_rows or data.loop_time_s[i] is not None]
    for name in ("loop_time_s", "n_procs", "n_steps", "n_atoms", "neighbor_builds", "dangerous_builds"):
        values = getattr(data, name)
        setattr(data, name, [values[i] for i in keep])
    data.runs = [runs[i].frame() for i in keep]
    return data
