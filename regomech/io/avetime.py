"""Readers for the small column files a deck writes: ``fix ave/time ... file`` and ``fix print``.

Both are whitespace-separated numbers under ``#`` comment lines. Rows go through the same
vectorised block parser as dumps; a last line without a newline (engine killed mid-write) is
dropped with a :class:`TruncatedOutputWarning`.
"""
from __future__ import annotations

import os
import re
import warnings
from collections.abc import Mapping, Sequence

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
)

__all__ = ["read_ave_time", "read_fix_print"]


_LATER_COMMENT_OR_BLANK = re.compile(rb"\n[ \t]*(?:#|\n)")


class _Table:
    """A column file split into its leading comment lines and its data rows."""

    def __init__(self, path: PathLike) -> None:
        self.path = os.fspath(path)
        with open(path, "rb") as fh:
            data = fh.read()
        if data and not data.endswith(b"\n"):
            cut = data.rfind(b"\n") + 1
            cut_line = data.count(b"\n", 0, cut) + 1
            warnings.warn(
                f"{self.path}:{cut_line}: last line cut (no newline); dropped",
                TruncatedOutputWarning,
                stacklevel=3,
            )
            data = data[:cut]
        # header: leading blank and comment lines, read one by one (there are few)
        self.comments: list[tuple[int, str]] = []
        pos, lineno = 0, 1
        while pos < len(data):
            end = data.index(b"\n", pos)
            line = data[pos:end]
            if line.strip() and not line.lstrip().startswith(b"#"):
                break
            if line.strip():
                self.comments.append((lineno, line.decode("utf-8", "replace").strip()))
            pos, lineno = end + 1, lineno + 1
        self.first_data_line = lineno
        body = data[pos:]
        self.line_numbers: list[int] | None = None
        # comment or blank lines further down (a restarted deck appending) are skipped; the
        # body is split into lines only then (the common file is one block of rows)
        if body and (_LATER_COMMENT_OR_BLANK.search(body) or body.startswith(b"\n")):
            rest = body.split(b"\n")[:-1]
            keep = [
                (lineno + k, ln)
                for k, ln in enumerate(rest)
                if ln.strip() and not ln.lstrip().startswith(b"#")
            ]
            self.line_numbers = [k for k, _ in keep]
            body = b"".join(ln + b"\n" for _, ln in keep)
        self.body = body
        self.n_rows = body.count(b"\n")
        first = body[: body.find(b"\n")] if body else b""
        self.first_width = len(first.split())

    def values(self, ncols: int) -> np.ndarray:
        """The data rows as a float64 array of ``ncols`` columns (ParseError names the line)."""
        return parse_numeric_block(
            self.body, ncols, self.n_rows, self.path, self.first_data_line, self.line_numbers
        )


def _frame(values: np.ndarray, names: Sequence[str], int_first: bool) -> pd.DataFrame:
    df = pd.DataFrame(values, columns=list(names))
    if int_first and len(names):
        df[names[0]] = df[names[0]].astype(np.int64)
    return df


def read_ave_time(path: PathLike, rename: Mapping[str, str] | None = None) -> pd.DataFrame:
    """Read a ``fix ave/time ... file`` output written in (default) scalar mode.

    Columns: ``step``, then the averaged quantities with ``v_`` stripped and brackets made
    ``_i`` (``v_zmax`` -> ``zmax``, ``f_avg[3]`` -> ``f_avg_3``). ``rename`` maps either the
    engine names or those column names to your own. Vector mode (``mode vector``) raises.
    """
    table = _Table(path)
    if not table.comments:
        raise ParseError(f"{table.path}:1: no '# TimeStep ...' header line (not a fix ave/time file?)")
    for lineno, comment in table.comments:
        if "Number-of-rows" in comment.split():
            raise ParseError(f"{table.path}:{lineno}: fix ave/time mode vector output is not supported")
    lineno, header = table.comments[-1]
    words = header.lstrip("#").split()
    if len(words) < 2:
        raise ParseError(f"{table.path}:{lineno}: header names no averaged quantities: {header!r}")
    raw = words[1:]
    default = [sanitize_name(w) for w in raw]
    names = dedupe(["step"] + apply_rename(raw, default, rename))
    return _frame(table.values(len(names)), names, int_first=True)


def _is_default_print_title(words: Sequence[str]) -> bool:
    """``# Fix print output for fix ID`` is the engine's default title, not column names."""
    return [w.lower() for w in words[:5]] == ["fix", "print", "output", "for", "fix"]


def read_fix_print(
    path: PathLike, columns: Sequence[str] | None = None, expect: Sequence[str] | None = None
) -> pd.DataFrame:
    """Read a ``fix print ... file`` output: whitespace-separated numbers, one line per print.

    With ``columns=None`` the names come from the first line when it is a ``#`` title (as set
    by the deck's ``title "# step zmax ke"``); the engine's default title carries no names,
    so then ``columns`` must be given. ``expect`` is the column list the deck was rendered with
    (one definition, in the experiment's module): the file's title must name exactly these, so a
    changed template cannot be read with mislabelled columns. A ``step`` column is returned as int64.
    """
    table = _Table(path)
    if expect is not None and columns is not None:
        raise ValueError("read_fix_print: give columns= (no title) or expect= (check the title), not both")
    if columns is None:
        if not table.comments:
            raise ParseError(f"{table.path}:1: no '#' title line with column names; pass columns=")
        lineno, title = table.comments[0]
        words = title.lstrip("#").split()
        if not words or _is_default_print_title(words):
            raise ParseError(
                f"{table.path}:{lineno}: title {title!r} names no columns; pass columns= "
                "(or give the fix a title such as \"# step zmax\")"
            )
        names = dedupe(list(words))
        if expect is not None and names != list(expect):
            raise ParseError(
                f"{table.path}:{lineno}: the title names columns {names}, but the deck was rendered with {list(expect)} "
                "(a template and its experiment module disagree)"
            )
    else:
        names = dedupe(list(columns))
    if table.n_rows and table.first_width != len(names):
        raise ParseError(
            f"{table.path}:{table.line_numbers[0] if table.line_numbers else table.first_data_line}: "
            f"{table.first_width} values per row but {len(names)} column names {names}"
        )
    return _frame(table.values(len(names)), names, int_first=bool(names) and names[0] == "step")

