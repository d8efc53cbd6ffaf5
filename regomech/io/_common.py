"""Helpers shared by the output-file parsers: warnings, column naming, numeric blocks."""
from __future__ import annotations

import io
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from regomech.errors import ParseError

PathLike = str | os.PathLike[str]

__all__ = [
    "PathLike",
    "TruncatedOutputWarning",
    "EmptyOutputWarning",
    "apply_rename",
    "dedupe",
    "parse_numeric_block",
    "sanitize_name",
]


class TruncatedOutputWarning(UserWarning):
    """An output file ends mid-record (engine killed or still writing); the partial record was dropped."""


class EmptyOutputWarning(UserWarning):
    """An output file is empty (0 bytes): the engine wrote nothing into it; the result is empty."""


def warn_if_empty(path: PathLike, size: int, stacklevel: int = 3) -> bool:
    """Warn (:class:`EmptyOutputWarning`) and return True when the file is 0 bytes."""
    if size:
        return False
    warnings.warn(f"{os.fspath(path)}: file is empty (0 bytes); nothing to read", EmptyOutputWarning,
                  stacklevel=stacklevel)
    return True


#: Below this many rows pandas' reader is as fast as pyarrow's (which has a fixed start-up cost).
_ARROW_MIN_ROWS = 2000

_BRACKET = re.compile(r"\[(\d+)\]")


def sanitize_name(name: str, strip_v: bool = True) -> str:
    """Turn an engine name into a column name: ``v_a`` -> ``a``, ``f_x[3]`` -> ``f_x_3``.

    Brackets are replaced so that every column is a valid Python identifier-like name.
    """
    if strip_v and name.startswith("v_"):
        name = name[2:]
    return _BRACKET.sub(r"_\1", name)


def dedupe(names: Sequence[str]) -> list[str]:
    """Make column names unique (``a``, ``a_2``, ...): duplicates would break DataFrame indexing."""
    seen: dict[str, int] = {}
    out: list[str] = []
    for name in names:
        count = seen.get(name, 0) + 1
        seen[name] = count
        out.append(name if count == 1 else f"{name}_{count}")
    return out


def apply_rename(raw: Sequence[str], default: Sequence[str], rename: Mapping[str, str] | None) -> list[str]:
    """Apply a user mapping, keyed by the raw engine name or by the default column name."""
    if not rename:
        return list(default)
    return [rename.get(r, rename.get(d, d)) for r, d in zip(raw, default)]


def _locate_bad_row(
    buf: bytes, ncols: int, path: PathLike, first_line: int, line_numbers: Sequence[int] | None
) -> None:
    """Find the first row that is not ``ncols`` numbers and raise; only runs on the error path."""
    lines = buf.split(b"\n")
    if lines and not lines[-1]:
        lines.pop()  # the empty string after the final newline is not a row
    for i, line in enumerate(lines):
        tokens = line.split()
        lineno = line_numbers[i] if line_numbers is not None and i < len(line_numbers) else first_line + i
        text = line.decode("utf-8", "replace").strip()
        if len(tokens) != ncols:
            raise ParseError(
                f"{os.fspath(path)}:{lineno}: expected {ncols} numeric fields, "
                f"found {len(tokens)}: {text[:80]!r}"
            )
        try:
            np.array([t.decode("ascii", "replace") for t in tokens], dtype=np.float64)
        except ValueError:
            raise ParseError(f"{os.fspath(path)}:{lineno}: non-numeric value in row: {text[:80]!r}") from None


def _read(buf: bytes, ncols: int, sep: str, extra: int) -> np.ndarray | None:
    """One pandas C-engine pass; None when the text does not have the expected shape."""
    try:
        df = pd.read_csv(
            io.BytesIO(buf),
            sep=sep,
            header=None,
            names=list(range(ncols + extra)),
            dtype=np.float64,
            engine="c",
            skip_blank_lines=False,
        )
    except (ValueError, pd.errors.ParserError):
        return None
    arr = df.to_numpy(dtype=np.float64, copy=False)
    if extra:
        if not np.isnan(arr[:, ncols:]).all():
            return None
        arr = arr[:, :ncols]
    return arr


def _read_arrow(buf: bytes, ncols: int, n_rows: int) -> np.ndarray | None:
    """pyarrow's multithreaded C reader for rows of single-space-separated numbers.

    LIGGGHTS writes dump rows as ``value `` per field (one trailing space) and column files
    without it; rows of any other shape (padding, a missing field) make this return None and
    the pandas paths take over. Returns a column-major block (``(n_rows, ncols)`` view of a
    ``(ncols, n_rows)`` array): the DataFrame built from it needs no transpose.
    """
    import pyarrow as pa
    import pyarrow.csv as pacsv

    first = buf[: buf.find(b"\n")]
    trailing = first.endswith(b" ")
    names = [f"c{i}" for i in range(ncols + (1 if trailing else 0))]
    types: dict[str, Any] = {n: pa.float64() for n in names[:ncols]}
    if trailing:
        types[names[-1]] = pa.string()
    try:
        table = pacsv.read_csv(
            pa.py_buffer(buf),
            read_options=pacsv.ReadOptions(column_names=names, block_size=4 << 20),
            parse_options=pacsv.ParseOptions(delimiter=" ", quote_char=False, double_quote=False),
            convert_options=pacsv.ConvertOptions(
                column_types=types, strings_can_be_null=False, quoted_strings_can_be_null=False
            ),
        )
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return None
    if table.num_rows != n_rows:
        return None
    if trailing:
        import pyarrow.compute as pc

        extra = table.column(ncols)
        if extra.null_count or not pc.all(pc.equal(extra, "")).as_py():
            return None
    out = np.empty((ncols, n_rows), dtype=np.float64)
    for j in range(ncols):
        col = table.column(j)
        if col.null_count:
            return None  # an empty field: not this file's shape
        out[j] = col.to_numpy()
    return out.T


def parse_numeric_block(
    buf: bytes,
    ncols: int,
    n_rows: int,
    path: PathLike,
    first_line: int,
    line_numbers: Sequence[int] | None = None,
) -> np.ndarray:
    """Parse ``n_rows`` lines of ``ncols`` whitespace-separated numbers into a float64 array.

    Vectorised on purpose: pyarrow's C reader (2-4x pandas' here, bench/parse.py) takes
    LIGGGHTS' output (one space between fields, a trailing space on dump rows); then pandas'
    C reader with a single-space separator; any other spacing falls back to the whitespace
    reader. Only when both disagree with the expected
    shape is the block scanned line by line, to name the offending line in the ParseError.
    ``buf`` must end with a newline (or be empty).
    """
    if n_rows == 0:
        if buf.strip():
            _locate_bad_row(buf, 0, path, first_line, line_numbers)
        return np.empty((0, ncols), dtype=np.float64)
    arr = _read_arrow(buf, ncols, n_rows) if n_rows >= _ARROW_MIN_ROWS else None
    if arr is not None and not np.isnan(arr).any():
        return arr
    arr = _read(buf, ncols, " ", 1)
    if arr is not None and arr.shape[0] == n_rows and not np.isnan(arr).any():
        return arr
    arr = _read(buf, ncols, r"\s+", 0)
    if arr is not None and arr.shape[0] == n_rows and not np.isnan(arr).any():
        return arr
    _locate_bad_row(buf, ncols, path, first_line, line_numbers)
    # every line is valid: the NaNs are genuine "nan" values written by the engine
    if arr is not None and arr.shape[0] == n_rows:
        return arr
    raise ParseError(f"{os.fspath(path)}:{first_line}: expected {n_rows} rows of {ncols} numbers")
