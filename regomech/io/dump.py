"""Reader for LIGGGHTS ``dump custom`` text files (``ITEM: TIMESTEP`` ... ``ITEM: ATOMS``).

Files named ``*.bin`` (LIGGGHTS' binary dumps) are handed to :mod:`regomech.io.bindump`.

The file is memory-mapped and scanned for frame headers with ``bytes.find``; the atom rows of
many consecutive frames are handed to pandas' C reader in one call, so the cost per number is
C-level and the memory held at any time is one chunk (about 16 MB of text), not the file.
"""
from __future__ import annotations

import bisect
import mmap
import os
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import BinaryIO

import numpy as np
import pandas as pd

from regomech.errors import ParseError
from regomech.io._common import (
    PathLike,
    TruncatedOutputWarning,
    apply_rename,
    dedupe,
    parse_numeric_block,
    sanitize_name,
    warn_if_empty,
)

__all__ = [
    "DUMP_COLUMN_UNITS",
    "DumpFrame",
    "dump_column_names",
    "is_binary_dump",
    "iter_dump_frames",
    "read_dump",
]

#: Engine column name -> unit-suffixed column name (SI units, as ``units si`` decks write them).
DUMP_COLUMN_UNITS: dict[str, str] = {
    **{c: f"{c}_m" for c in ("x", "y", "z", "xu", "yu", "zu")},
    **{c: f"{c}_ms" for c in ("vx", "vy", "vz")},
    **{c: f"{c}_N" for c in ("fx", "fy", "fz")},
    **{c: f"{c}_rads" for c in ("omegax", "omegay", "omegaz")},
    **{c: f"{c}_Nm" for c in ("tqx", "tqy", "tqz")},
    "radius": "radius_m",
    "mass": "mass_kg",
    "density": "density_kgm3",
}

#: Columns that hold integers (ids, types, image flags) and are returned as int64.
_INT_COLUMNS = frozenset({"id", "type", "mol", "ix", "iy", "iz", "proc"})

_CHUNK_BYTES = 16 << 20


@dataclass(frozen=True)
class DumpFrame:
    """One snapshot of a dump: the step, the box and one row per atom."""

    step: int
    n_atoms: int
    #: ``[[xlo, xhi], [ylo, yhi], [zlo, zhi]]`` as written (bounding box for triclinic boxes).
    box: np.ndarray
    atoms: pd.DataFrame
    #: Boundary flags from the ``BOX BOUNDS`` line, e.g. ``"ff ff ff"``.
    boundary: str = ""
    #: ``[xy, xz, yz]`` for triclinic boxes, else None.
    tilt: np.ndarray | None = field(default=None)


@dataclass
class _RawFrame:
    """A scanned frame: header values and the byte range of its atom rows (not yet parsed)."""

    step: int
    n_atoms: int
    box: np.ndarray
    tilt: np.ndarray | None
    boundary: str
    columns: tuple[str, ...]
    start: int
    end: int
    header_line: int
    row_line: int


def dump_column_names(raw: Sequence[str], rename: Mapping[str, str] | None = None) -> list[str]:
    """Column names for raw dump names: units appended (``x`` -> ``x_m``), brackets made ``_i``."""
    default = [DUMP_COLUMN_UNITS.get(c, sanitize_name(c, strip_v=False)) for c in raw]
    return dedupe(apply_rename(raw, default, rename))


class _Lines(Sequence[int]):
    """Maps a row index inside a chunk to its 1-based line in the file (used only for errors)."""

    def __init__(self, frames: Sequence[_RawFrame]) -> None:
        self._frames = frames
        self._offsets = list(np.cumsum([0] + [f.n_atoms for f in frames]))

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def __getitem__(self, i: int) -> int:  # type: ignore[override]  # rows only, no slices
        k = bisect.bisect_right(self._offsets, i) - 1
        return self._frames[k].row_line + i - int(self._offsets[k])


class _Scanner:
    """Walks the mapped file frame by frame; raises ParseError, warns on a truncated tail."""

    def __init__(self, path: PathLike, mm: mmap.mmap | bytes) -> None:
        self.path = os.fspath(path)
        self.mm = mm
        self.size = len(mm)
        self.pos = 0
        self.line = 1

    def _err(self, line: int, msg: str) -> ParseError:
        return ParseError(f"{self.path}:{line}: {msg}")

    def _truncated(self, line: int, msg: str) -> None:
        warnings.warn(f"{self.path}:{line}: {msg}; dropped", TruncatedOutputWarning, stacklevel=4)

    def _readline(self) -> tuple[str, int, bool]:
        """Next line (decoded, stripped), its number, and whether it ended with a newline."""
        end = self.mm.find(b"\n", self.pos)
        complete = end != -1
        if not complete:
            end = self.size
        raw = self.mm[self.pos : end]
        lineno = self.line
        self.pos = end + 1 if complete else self.size
        self.line += 1
        return raw.decode("utf-8", "replace").strip(), lineno, complete

    def frames(self) -> Iterator[_RawFrame]:
        """Yield scanned frames until the end of the file."""
        while self.pos < self.size:
            frame = self._frame()
            if frame is None:
                return
            yield frame

    def _header(self, expect: str, what: str, header_line: int) -> tuple[str, int] | None:
        """Read a header line that must start with ``expect``; None (after a warning) if cut."""
        text, lineno, complete = self._readline()
        if not complete:
            self._truncated(header_line, f"frame header cut at line {lineno} ({what})")
            return None
        if not text.startswith(expect):
            raise self._err(lineno, f"expected {expect!r}, found {text[:60]!r}")
        return text, lineno

    def _value(self, kind: type, what: str, header_line: int) -> tuple[list, int] | None:
        text, lineno, complete = self._readline()
        if not complete:
            self._truncated(header_line, f"frame header cut at line {lineno} ({what})")
            return None
        try:
            return [kind(t) for t in text.split()], lineno
        except ValueError:
            raise self._err(lineno, f"expected {what}, found {text[:60]!r}") from None

    def _frame(self) -> _RawFrame | None:
        # blank lines between frames or at the end are tolerated
        while True:
            save_pos, save_line = self.pos, self.line
            text, _, complete = self._readline()
            if text:
                self.pos, self.line = save_pos, save_line
                break
            if self.pos >= self.size:
                return None
        header_line = self.line
        if self._header("ITEM: TIMESTEP", "ITEM: TIMESTEP", header_line) is None:
            return None
        got = self._value(int, "the timestep (an integer)", header_line)
        if got is None:
            return None
        if len(got[0]) != 1:
            raise self._err(got[1], "expected one integer timestep")
        step = got[0][0]
        if self._header("ITEM: NUMBER OF ATOMS", "ITEM: NUMBER OF ATOMS", header_line) is None:
            return None
        got = self._value(int, "the number of atoms (an integer)", header_line)
        if got is None:
            return None
        if len(got[0]) != 1 or got[0][0] < 0:
            raise self._err(got[1], "expected one non-negative atom count")
        n_atoms = got[0][0]
        hdr = self._header("ITEM: BOX BOUNDS", "ITEM: BOX BOUNDS", header_line)
        if hdr is None:
            return None
        flags = hdr[0][len("ITEM: BOX BOUNDS") :].split()
        triclinic = flags[:3] == ["xy", "xz", "yz"]
        boundary = " ".join(flags[3:] if triclinic else flags)
        rows = []
        for _ in range(3):
            got = self._value(float, "box bounds (numbers)", header_line)
            if got is None:
                return None
            if len(got[0]) != (3 if triclinic else 2):
                raise self._err(got[1], f"expected {3 if triclinic else 2} box bound values")
            rows.append(got[0])
        box = np.array([r[:2] for r in rows], dtype=np.float64)
        tilt = np.array([r[2] for r in rows], dtype=np.float64) if triclinic else None
        hdr = self._header("ITEM: ATOMS", "ITEM: ATOMS", header_line)
        if hdr is None:
            return None
        columns = tuple(hdr[0][len("ITEM: ATOMS") :].split())
        if not columns:
            raise self._err(hdr[1], "ITEM: ATOMS line names no columns")
        return self._rows(step, n_atoms, box, tilt, boundary, columns, header_line)

    def _rows(
        self,
        step: int,
        n_atoms: int,
        box: np.ndarray,
        tilt: np.ndarray | None,
        boundary: str,
        columns: tuple[str, ...],
        header_line: int,
    ) -> _RawFrame | None:
        start = self.pos
        row_line = self.line
        # the next frame starts at a line beginning with "ITEM: TIMESTEP"
        nxt = self.mm.find(b"\nITEM: TIMESTEP", start - 1)
        last = nxt == -1
        end = self.size if last else nxt + 1
        block = self.mm[start:end]
        header_cut = False
        if last and (block.endswith(b"\n\n") or block.endswith(b"\n \n")):
            # blank lines after the last row are not rows
            content = len(block.rstrip(b" \t\r\n"))
            block = block[: block.find(b"\n", content) + 1] if content else b""
            end = start + len(block)
        if last and block and not block.endswith(b"\n"):
            tail = block[block.rfind(b"\n") + 1 :]
            if b"ITEM: TIMESTEP".startswith(tail) or tail.startswith(b"ITEM:"):
                # the next frame's header was cut while being written: not a row of this frame
                header_cut = True
                block = block[: len(block) - len(tail)]
                end = start + len(block)
        n_lines = block.count(b"\n")
        complete = not block or block.endswith(b"\n")
        frame = _RawFrame(step, n_atoms, box, tilt, boundary, columns, start, end, header_line, row_line)
        item = 0 if block.startswith(b"ITEM:") else block.find(b"\nITEM:")
        if item > 0:
            item += 1
        if n_lines == n_atoms and complete and item == -1:
            self.pos, self.line = end, row_line + n_lines
            if header_cut:
                self._truncated(row_line + n_lines, "next frame header cut")
                self.pos = self.size
            return frame
        if item != -1:
            n_before = block.count(b"\n", 0, item)
            if n_before > n_atoms:
                at = block.split(b"\n", n_atoms + 1)[n_atoms].decode("utf-8", "replace").strip()
                raise self._err(
                    row_line + n_atoms,
                    f"expected 'ITEM: TIMESTEP' after the {n_atoms} atom rows of step {step} "
                    f"(line {header_line}), found {at[:60]!r}",
                )
            text = block[item : item + 60].split(b"\n")[0].decode("utf-8", "replace").strip()
            if n_before == n_atoms:
                raise self._err(row_line + n_before, f"expected 'ITEM: TIMESTEP', found {text!r}")
            raise self._err(
                row_line + n_before,
                f"unexpected {text!r}: frame of step {step} (line {header_line}) declares "
                f"{n_atoms} atoms but has only {n_before} rows before it",
            )
        if last and n_lines < n_atoms and not header_cut:
            self._truncated(
                header_line, f"last frame (step {step}) is truncated: {n_lines} of {n_atoms} atom rows"
            )
            self.pos = self.size
            return None
        if n_lines >= n_atoms:
            raise self._err(
                row_line + n_atoms,
                f"frame of step {step} (line {header_line}) declares {n_atoms} atoms but has more rows",
            )
        raise self._err(
            row_line + n_lines,
            f"frame of step {step} (line {header_line}) declares {n_atoms} atoms but has only "
            f"{n_lines} rows",
        )


def _open_map(path: PathLike) -> tuple[BinaryIO, mmap.mmap | bytes]:
    fh = open(path, "rb")
    try:
        if warn_if_empty(path, os.fstat(fh.fileno()).st_size, stacklevel=5):
            return fh, b""
        return fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    except BaseException:
        fh.close()
        raise


def _parse_chunk(path: PathLike, mm: mmap.mmap | bytes, frames: list[_RawFrame]) -> np.ndarray:
    buf = b"".join(mm[f.start : f.end] for f in frames)
    n_rows = sum(f.n_atoms for f in frames)
    lines = _Lines(frames)
    values = parse_numeric_block(buf, len(frames[0].columns), n_rows, path, frames[0].row_line, line_numbers=lines)
    finite = np.isfinite(values)
    if not finite.all():  # nan/inf in an atom row: the engine's state blew up, not data
        row, col = (int(i) for i in np.argwhere(~finite)[0])
        raise ParseError(
            f"{os.fspath(path)}:{lines[row]}: non-finite value {values[row, col]} in column "
            f"{frames[0].columns[col]!r} (frame of step {_frame_of(frames, row).step})"
        )
    return values


def _frame_of(frames: Sequence[_RawFrame], row: int) -> _RawFrame:
    for f in frames:
        if row < f.n_atoms:
            return f
        row -= f.n_atoms
    return frames[-1]


def _parse_pending(
    path: PathLike, mm: mmap.mmap | bytes, frames: list[_RawFrame]
) -> Iterator[tuple[list[_RawFrame], np.ndarray]]:
    """Parse a chunk; if it holds a corrupt row, yield the frames before it one by one first."""
    try:
        values = _parse_chunk(path, mm, frames)
    except ParseError:
        if len(frames) == 1:
            raise
        for frame in frames:  # error path only: re-parse frame by frame to stream the good ones
            yield [frame], _parse_chunk(path, mm, [frame])
        raise
    yield frames, values


def _iter_chunks(path: PathLike, chunk_bytes: int) -> Iterator[tuple[list[_RawFrame], np.ndarray]]:
    """Yield runs of consecutive frames with equal columns, parsed together in one C call."""
    fh, mm = _open_map(path)
    try:
        scanner = _Scanner(path, mm)
        frames = scanner.frames()
        pending: list[_RawFrame] = []
        size = 0
        while True:
            try:
                frame = next(frames)
            except StopIteration:
                break
            except ParseError:
                if pending:  # hand out what was good before the corrupt frame
                    yield from _parse_pending(path, mm, pending)
                raise
            if pending and (frame.columns != pending[0].columns or size >= chunk_bytes):
                yield from _parse_pending(path, mm, pending)
                pending, size = [], 0
            pending.append(frame)
            size += frame.end - frame.start
        if pending:
            yield from _parse_pending(path, mm, pending)
    finally:
        if isinstance(mm, mmap.mmap):
            mm.close()
        fh.close()


def _to_frame(values: np.ndarray, raw: Sequence[str], names: Sequence[str]) -> pd.DataFrame:
    """Float64 block as a DataFrame (contiguous columns), integer columns cast to int64.

    Built from a dict of columns: about half the cost of casting columns in place, which
    matters when a dump has thousands of small frames.
    """
    cols = np.ascontiguousarray(values.T)
    data = {
        n: (cols[j].astype(np.int64) if r in _INT_COLUMNS else cols[j])
        for j, (r, n) in enumerate(zip(raw, names))
    }
    return pd.DataFrame(data, copy=False)


def is_binary_dump(path: PathLike) -> bool:
    """LIGGGHTS' own rule: a dump file whose name ends in ``.bin`` is written in binary."""
    return os.fspath(path).endswith(".bin")


def iter_dump_frames(
    path: PathLike,
    columns_rename: Mapping[str, str] | None = None,
    chunk_bytes: int = _CHUNK_BYTES,
    columns: Sequence[str] | None = None,
) -> Iterator[DumpFrame]:
    """Stream a dump frame by frame, holding about ``chunk_bytes`` of text in memory at a time.

    A ``.bin`` file is read as a binary dump (:mod:`regomech.io.bindump`; ``columns`` names
    its columns, else its ``.columns`` file does). A truncated last frame is dropped with a
    :class:`TruncatedOutputWarning`; a corrupt file raises :class:`ParseError` naming the file
    and the 1-based line (the byte offset for a binary dump).
    """
    if is_binary_dump(path):
        from regomech.io.bindump import iter_binary_dump_frames

        yield from iter_binary_dump_frames(path, columns, columns_rename)
        return
    for frames, values in _iter_chunks(path, chunk_bytes):
        names = dump_column_names(frames[0].columns, columns_rename)
        offset = 0
        for f in frames:
            block = values[offset : offset + f.n_atoms]
            offset += f.n_atoms
            yield DumpFrame(
                step=f.step,
                n_atoms=f.n_atoms,
                box=f.box,
                atoms=_to_frame(block, f.columns, names),
                boundary=f.boundary,
                tilt=f.tilt,
            )


def read_dump(
    path: PathLike,
    columns_rename: Mapping[str, str] | None = None,
    columns: Sequence[str] | None = None,
) -> pd.DataFrame:
    """Read every frame of a dump into one long DataFrame: ``step`` then the per-atom columns.

    ``columns_rename`` maps engine names (``c_cn[1]``) or default names (``c_cn_1``) to your
    own. Frames may differ in atom count; if the columns change between frames the result
    holds the union (missing values NaN). A ``.bin`` file is read as a binary dump, whose
    column names come from ``columns`` or its ``.columns`` file (text dumps name their own).
    """
    if is_binary_dump(path):
        from regomech.io.bindump import read_binary_dump

        return read_binary_dump(path, columns, columns_rename)
    if columns is not None:
        raise ValueError("columns is for binary (.bin) dumps; a text dump names its own columns")
    parts: list[tuple[tuple[str, ...], np.ndarray, np.ndarray]] = []
    for frames, values in _iter_chunks(path, _CHUNK_BYTES):
        steps = np.repeat(
            np.array([f.step for f in frames], dtype=np.int64), [f.n_atoms for f in frames]
        )
        parts.append((frames[0].columns, steps, values))
    if not parts:
        return pd.DataFrame({"step": pd.Series(dtype=np.int64)})
    if all(p[0] == parts[0][0] for p in parts):
        raw = parts[0][0]
        values = parts[0][2] if len(parts) == 1 else np.concatenate([p[2] for p in parts])
        steps = parts[0][1] if len(parts) == 1 else np.concatenate([p[1] for p in parts])
        groups = [(raw, steps, values)]
    else:
        groups = parts
    out = []
    for raw, steps, values in groups:
        names = dump_column_names(raw, columns_rename)
        df = _to_frame(values, raw, names)
        df.insert(0, "step", steps)
        out.append(df)
    return out[0] if len(out) == 1 else pd.concat(out, ignore_index=True)
