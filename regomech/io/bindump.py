"""Reader for LIGGGHTS' binary ``dump custom`` files (a dump file name ending in ``.bin``).

The binary format stores the same frames as the text format, as the engine's own doubles, so
reading is a memory copy rather than text-to-float conversion (bench/parse.py: several times
the text reader's rate, near a plain read of the file). Layout of each frame, native byte
order, as LIGGGHTS 3.8 (LAMMPS of 2013) writes it:

    int64 step, int64 n_atoms, int32 triclinic, int32 boundary[6],
    float64 box[6] (xlo xhi ylo yhi zlo zhi) [+ float64 tilt[3] (xy xz yz) if triclinic],
    int32 n_columns, int32 n_chunks, then per chunk: int32 n_values, float64 values[n_values]

The file has no column names: pass ``columns`` (the names after ``custom ... file``), or keep
the ``<file>.columns`` text file that regomech writes beside the decks' binary dumps (one line,
the names separated by spaces, as on a text dump's ``ITEM: ATOMS`` line).
"""
from __future__ import annotations

import os
import warnings
from collections.abc import Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, BinaryIO
from pathlib import Path

import numpy as np
import pandas as pd

from regomech.errors import ParseError
from regomech.io._common import PathLike, TruncatedOutputWarning, warn_if_empty

if TYPE_CHECKING:
    from regomech.io.dump import DumpFrame

__all__ = ["COLUMNS_SUFFIX", "binary_dump_columns", "iter_binary_dump_frames", "read_binary_dump"]

#: Suffix of the file that names a binary dump's columns (``movie/wheel_dig.bin.columns``).
COLUMNS_SUFFIX = ".columns"

_BOUNDARY_CODES = "pfsm"  # LAMMPS' boundary style codes 0..3
# native byte order, as the engine writes (a file is read on the kind of machine that wrote it)
_FIXED = np.dtype([("step", "=i8"), ("n_atoms", "=i8"), ("triclinic", "=i4"), ("boundary", "=i4", (6,))])
_INT32 = np.dtype("=i4")
_FLOAT64 = np.dtype("=f8")


def binary_dump_columns(path: PathLike, columns: Sequence[str] | None = None) -> tuple[str, ...]:
    """The column names of a binary dump: ``columns`` if given, else its ``.columns`` file."""
    if columns is not None:
        names = tuple(str(c) for c in columns)
        if not names:
            raise ParseError(f"{os.fspath(path)}: columns is empty; name the dump's columns")
        return names
    side = Path(os.fspath(path) + COLUMNS_SUFFIX)
    if not side.is_file():
        raise ParseError(
            f"{os.fspath(path)}: a binary dump has no column names; pass columns=[...] "
            f"(the names after 'dump ... custom N file') or provide {side.name}"
        )
    names = tuple(side.read_text(encoding="utf-8").split())
    if not names:
        raise ParseError(f"{side}: names no columns")
    return names


class _BinaryScanner:
    """Reads a binary dump frame by frame; raises ParseError, warns on a truncated tail.

    Plain sequential reads (``np.fromfile`` on the open file): one frame in memory at a time
    and no views of a mapping outliving the file.
    """

    def __init__(self, path: PathLike, fh: BinaryIO, n_columns: int) -> None:
        self.path = os.fspath(path)
        self.fh = fh
        self.size = os.fstat(fh.fileno()).st_size
        warn_if_empty(path, self.size, stacklevel=5)
        self.n_columns = n_columns
        self.pos = 0
        self.index = 0
        #: (file offset, number of values) of every atom-data chunk seen by frames(load=False)
        self.chunk_spans: list[tuple[int, int]] = []

    def _err(self, at: int, msg: str) -> ParseError:
        return ParseError(f"{self.path}: byte {at} (frame {self.index}): {msg}")

    def _cut(self, at: int, what: str) -> None:
        warnings.warn(
            f"{self.path}: byte {at}: frame {self.index} cut in its {what} (truncated); dropped",
            TruncatedOutputWarning,
            stacklevel=4,
        )

    def _take(self, dtype: np.dtype, count: int) -> np.ndarray | None:
        nbytes = dtype.itemsize * count
        if self.pos + nbytes > self.size:
            return None
        out = np.fromfile(self.fh, dtype=dtype, count=count)
        if out.size != count:  # the file shrank while being read
            return None
        self.pos += nbytes
        return out

    def _skip(self, count: int) -> bool:
        nbytes = _FLOAT64.itemsize * count
        if self.pos + nbytes > self.size:
            return False
        self.fh.seek(nbytes, os.SEEK_CUR)
        self.pos += nbytes
        return True

    def frames(
        self, load: bool = True
    ) -> Iterator[tuple[int, int, np.ndarray, np.ndarray | None, str, np.ndarray | None]]:
        """Yield (step, n_atoms, box, tilt, boundary, values[n_atoms, n_columns]) per frame.

        ``load=False`` seeks over the atom data (values None): a cheap first pass to size
        the output before the values are read.
        """
        while self.pos < self.size:
            start = self.pos
            fixed = self._take(_FIXED, 1)
            if fixed is None:
                self._cut(start, "header")
                return
            step, n_atoms = int(fixed["step"][0]), int(fixed["n_atoms"][0])
            triclinic = int(fixed["triclinic"][0])
            codes = fixed["boundary"][0]
            if n_atoms < 0 or triclinic not in (0, 1) or np.any((codes < 0) | (codes > 3)):
                raise self._err(
                    start, f"not a binary dump frame header (step {step}, atoms {n_atoms}, "
                    f"triclinic {triclinic}); is this a text dump or another format?"
                )
            bounds = self._take(_FLOAT64, 9 if triclinic else 6)
            counts = self._take(_INT32, 2)
            if bounds is None or counts is None:
                self._cut(start, "header")
                return
            n_columns, n_chunks = int(counts[0]), int(counts[1])
            if n_columns != self.n_columns:
                raise self._err(
                    start, f"frame of step {step} has {n_columns} columns, but {self.n_columns} "
                    "column names were given"
                )
            if n_chunks < 0:
                raise self._err(start, f"negative chunk count {n_chunks}")
            parts: list[np.ndarray] = []
            spans: list[tuple[int, int]] = []
            n_total = 0
            for _ in range(n_chunks):
                n_values = self._take(_INT32, 1)
                if n_values is None:
                    self._cut(start, "atom data")
                    return
                n = int(n_values[0])
                if n < 0 or n % n_columns:
                    raise self._err(self.pos - 4, f"chunk of {n} values is not whole rows of {n_columns}")
                n_total += n
                if load:
                    chunk = self._take(_FLOAT64, n)
                    if chunk is None:
                        self._cut(start, "atom data")
                        return
                    parts.append(chunk)
                else:
                    at = self.pos
                    if not self._skip(n):
                        self._cut(start, "atom data")
                        return
                    spans.append((at, n))
            if n_total != n_atoms * n_columns:
                raise self._err(
                    start, f"frame of step {step} declares {n_atoms} atoms but holds "
                    f"{n_total // n_columns} rows"
                )
            values: np.ndarray | None = None
            if load:
                if len(parts) == 1:
                    values = parts[0].reshape(n_atoms, n_columns)
                else:
                    values = (np.concatenate(parts) if parts else np.empty(0, dtype=_FLOAT64)).reshape(
                        n_atoms, n_columns
                    )
            box = bounds[:6].reshape(3, 2).copy()
            tilt = bounds[6:9].copy() if triclinic else None
            boundary = " ".join(
                _BOUNDARY_CODES[codes[2 * k]] + _BOUNDARY_CODES[codes[2 * k + 1]] for k in range(3)
            )
            self.index += 1
            self.chunk_spans.extend(spans)  # only the chunks of complete frames
            yield step, n_atoms, box, tilt, boundary, values


def iter_binary_dump_frames(
    path: PathLike,
    columns: Sequence[str] | None = None,
    columns_rename: Mapping[str, str] | None = None,
) -> Iterator["DumpFrame"]:
    """Stream a binary dump frame by frame (one frame's values in memory at a time)."""
    from regomech.io.dump import DumpFrame, _to_frame, dump_column_names

    raw = binary_dump_columns(path, columns)
    names = dump_column_names(raw, columns_rename)
    with open(path, "rb") as fh:
        for step, n_atoms, box, tilt, boundary, values in _BinaryScanner(path, fh, len(raw)).frames():
            assert values is not None
            yield DumpFrame(
                step=step, n_atoms=n_atoms, box=box, atoms=_to_frame(values, raw, names),
                boundary=boundary, tilt=tilt,
            )


def read_binary_dump(
    path: PathLike,
    columns: Sequence[str] | None = None,
    columns_rename: Mapping[str, str] | None = None,
) -> pd.DataFrame:
    """Every frame of a binary dump in one long DataFrame: ``step`` then the per-atom columns."""
    from regomech.io.dump import _to_frame, dump_column_names

    raw = binary_dump_columns(path, columns)
    names = dump_column_names(raw, columns_rename)
    with open(path, "rb") as fh:
        # pass 1 reads the headers and seeks over the data; pass 2 reads each chunk of rows
        # into one reused buffer and transposes it (it fits in cache, unlike the file)
        # straight into its slice of the column-major result
        scanner = _BinaryScanner(path, fh, len(raw))
        sizes = [(step, n) for step, n, *_ in scanner.frames(load=False)]
        n_columns = len(raw)
        by_column = np.empty((n_columns, sum(n for _, n in sizes)), dtype=np.float64)
        spans = scanner.chunk_spans
        largest = max((n for _, n in spans), default=0)
        buffer = np.empty(largest, dtype=np.float64)
        offset = 0
        for at, n in spans:
            fh.seek(at)
            view = buffer[:n]
            if fh.readinto(memoryview(view.data).cast("B")) != 8 * n:
                raise ParseError(f"{os.fspath(path)}: byte {at}: the file shrank while being read")
            rows = n // n_columns
            by_column[:, offset : offset + rows] = view.reshape(rows, n_columns).T
            offset += rows
    df = _to_frame(by_column.T, raw, names)  # _to_frame's transpose of this view is free
    df.insert(0, "step", np.repeat(np.array([st for st, _ in sizes], dtype=np.int64),
                                   [n for _, n in sizes]))
    return df
