"""Deck values: the typed filters every value passes before it is written into a deck.

``num`` (finite float, full precision), ``int``, ``ident`` (LIGGGHTS IDs), ``path`` (file names),
``word``/``words`` (keywords), ``idents`` (column names) and ``nums`` (lists). Each returns a
:class:`DeckToken`, the only kind of value the deck environment lets through.
"""
from __future__ import annotations

import math
import re
from typing import Any

from regomech.errors import RenderError

_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")
_PATH = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+/*-]{0,250}$")  # '*': per-step dump file names
_WORD = re.compile(r"^[a-z][a-z0-9_/]{0,31}$")


class DeckToken(str):
    """A string that has been checked by a deck filter and may be written into a deck."""


def _num(value: Any) -> DeckToken:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RenderError(f"expected a number for a deck value, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise RenderError(f"non-finite number {value!r} cannot go into a deck")
    return DeckToken(repr(v))


def _int(value: Any) -> DeckToken:
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise RenderError(f"expected an integer for a deck value, got {value!r}")
    return DeckToken(str(int(value)))


def _ident(value: Any) -> DeckToken:
    if not isinstance(value, str) or not _IDENT.fullmatch(value):
        raise RenderError(f"{value!r} is not a safe LIGGGHTS identifier (allowed: [A-Za-z_][A-Za-z0-9_]*)")
    return DeckToken(value)


def _path(value: Any) -> DeckToken:
    s = str(value)
    if not _PATH.fullmatch(s) or ".." in s.split("/"):
        raise RenderError(
            f"{s!r} is not a safe deck file name (allowed: letters, digits, _ . + - /, "
            "relative, no '..', no spaces or shell characters)"
        )
    return DeckToken(s)


def _word(value: Any) -> DeckToken:
    if not isinstance(value, str) or not _WORD.fullmatch(value):
        raise RenderError(f"{value!r} is not a safe LIGGGHTS keyword")
    return DeckToken(value)


def _words(values: Any) -> DeckToken:
    if isinstance(values, str):
        raise RenderError(f"expected a list of keywords, got the string {values!r}")
    return DeckToken(" ".join(_word(v) for v in values))


def _idents(values: Any) -> DeckToken:
    """Identifiers joined by spaces: a ``fix print`` title's column names, defined in Python once."""
    if isinstance(values, str):
        raise RenderError(f"expected a list of identifiers, got the string {values!r}")
    return DeckToken(" ".join(_ident(v) for v in values))


def _nums(values: Any) -> DeckToken:
    return DeckToken(" ".join(_num(v) for v in values))


def deck_value(value: Any) -> DeckToken:
    """An identifier (a string) or a number, checked as by ``|ident`` or ``|num``."""
    if isinstance(value, DeckToken):
        return value
    if isinstance(value, str):
        return _ident(value)
    if isinstance(value, int) and not isinstance(value, bool):
        return _int(value)
    return _num(value)


#: The filters of the deck environment, by name.
FILTERS = {
    "num": _num, "int": _int, "ident": _ident, "path": _path, "word": _word, "words": _words,
    "idents": _idents, "nums": _nums,
}
