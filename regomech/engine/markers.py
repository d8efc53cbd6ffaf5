"""The protocol lines a deck prints to its screen, defined once.

A deck marks its protocol points (grains inserted, bed settled, spin started, cell
consolidated, ...) with ``print`` lines of the form ``WORD key value key value ...``. Each
line is one :class:`Marker`: the template renders it (``{{ markers.settled.render(tag=tag) }}``,
the ``markers`` global of the deck environment) and the experiment's parser reads it back with
the same object, so the two cannot drift apart. Values are LIGGGHTS expressions (``$(step)``,
``${nsoil}``); ``<name>`` is a value given at render time (an identifier or a number, checked
by the deck filters).
"""
from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from regomech.engine.deck_values import DeckToken, deck_value
from regomech.errors import ParseError

_PLACEHOLDER = re.compile(r"<(\w+)>")


@dataclass(frozen=True)
class Marker:
    """One protocol line: ``word`` then ``key value`` pairs, each value a LIGGGHTS expression."""

    word: str
    fields: tuple[tuple[str, str], ...]

    def render(self, **values: Any) -> DeckToken:
        """The line's text for a deck ``print``; ``values`` fill the ``<name>`` placeholders."""
        safe = {k: str(deck_value(v)) for k, v in values.items()}

        def fill(m: re.Match[str]) -> str:
            if m.group(1) not in safe:
                raise ParseError(f"marker {self.word}: no value for <{m.group(1)}>")
            return safe[m.group(1)]

        return DeckToken(" ".join([self.word, *(f"{k} {_PLACEHOLDER.sub(fill, e)}" for k, e in self.fields)]))

    def parse(self, line: str) -> dict[str, str] | None:
        """The ``key: value`` pairs of ``line`` if it is this marker (extra pairs kept), else None."""
        words = line.split()
        if not words or words[0] != self.word:
            return None
        pairs = dict(zip(words[1::2], words[2::2]))
        missing = [k for k, _ in self.fields if k not in pairs]
        if missing:
            raise ParseError(f"marker {self.word}: the line {line.strip()!r} lacks {missing} (a deck from another version?)")
        return pairs

    def find_all(self, lines: Iterable[str]) -> list[dict[str, str]]:
        return [p for p in (self.parse(ln) for ln in lines) if p is not None]

    def first(self, screen: Path) -> dict[str, str] | None:
        """The first such line of a screen file, or None."""
        found = self.find_all(screen.read_text(errors="replace").splitlines())
        return found[0] if found else None


def _m(word: str, *fields: tuple[str, str]) -> Marker:
    return Marker(word, tuple(fields))


_STEP = ("step", "$(step)")

#: Every marker of the shipped decks, by the name the templates use.
MARKERS: dict[str, Marker] = {
    # fill (fill.in.j2, _settle.j2)
    "inserted": _m("INSERTED", ("layer", "<tag>"), ("grains", "$(count(<tag>))"), ("mass_kg", "$(mass(<tag>))")),
    "settle": _m("SETTLE", ("layer", "<tag>"), ("chunk", "${it_<tag>}"), ("ke", "${kenow}"), ("threshold", "<threshold>")),
    "settled": _m("SETTLED", ("layer", "<tag>"), _STEP, ("ke", "$(ke)")),
    "fill_done": _m("FILL_DONE", ("atoms", "$(atoms)"), ("ke", "$(ke)")),
    # wheel dig (wheel_dig.in.j2)
    "wheel_start": _m("WHEEL_START", _STEP, ("grains", "${nsoil}")),
    "spin_start": _m("SPIN_START", _STEP, ("cx", "$(v_cx)"), ("cz", "$(v_cz)")),
    "wheel_done": _m("WHEEL_DONE", _STEP, ("grains", "$(count(soil))")),
    # single-wheel testbed (testbed.in.j2)
    "testbed_start": _m("TESTBED_START", _STEP, ("grains", "${nsoil}")),
    "slide_settle": _m(
        "SLIDE_SETTLE", ("chunk", "${ic}"), _STEP, ("fz_mean", "$(f_sav[1])"), ("load", "${W}"), ("rel_err", "$(v_ferr)"),
        ("v_mean", "$(f_sav[2])"), ("v_now", "$(v_vzs)"), ("ok", "${okn}"),
    ),
    "slide_settle_failed": _m(
        "SLIDE_SETTLE_FAILED", _STEP, ("fz_mean", "$(f_sav[1])"), ("load", "${W}"), ("rel_err", "$(v_ferr)"),
        ("v_mean", "$(f_sav[2])"), ("v_now", "$(v_vzs)"),
    ),
    "slide_settled": _m(
        "SLIDE_SETTLED", _STEP, ("fz_mean", "$(f_sav[1])"), ("load", "${W}"), ("rel_err", "$(v_ferr)"),
        ("v_mean", "$(f_sav[2])"), ("v_now", "$(v_vzs)"), ("cx", "$(v_cx)"), ("cy", "$(v_cy)"), ("cz", "$(v_cz)"),
    ),
    "drive_start": _m("DRIVE_START", _STEP, ("cx", "$(v_cx)"), ("cy", "$(v_cy)"), ("cz", "$(v_cz)")),
    "testbed_done": _m("TESTBED_DONE", _STEP, ("cx", "$(v_cx)"), ("cy", "$(v_cy)"), ("cz", "$(v_cz)"), ("grains", "$(count(soil))")),
    # triaxial cell (triaxial.in.j2)
    "cell_inserted": _m("CELL_INSERTED", ("grains", "$(count(all))"), ("mass_kg", "$(mass(all))")),
    "consolidated": _m(
        "CONSOLIDATED", _STEP, ("H0", "$(v_Zp-v_Zm)"), ("V0", "$(v_vol)"), ("sxx", "$(v_sxx)"), ("syy", "$(v_syy)"),
        ("szz", "$(v_szz)"), ("grains", "$(count(all))"), ("mass_kg", "$(mass(all))"),
    ),
    "shear_done": _m("SHEAR_DONE", _STEP, ("grains", "$(count(all))")),
    # cylindrical triaxial cell (triaxial_cylinder.in.j2): radial stress from the staves
    "cylinder_consolidated": _m(
        "CYLINDER_CONSOLIDATED", _STEP, ("H0", "$(v_Zp-v_Zm)"), ("V0", "$(v_vol)"), ("R0", "$(v_Rmean)"),
        ("srr", "$(v_srr)"), ("szz", "$(v_szz)"), ("grains", "$(count(all))"), ("mass_kg", "$(mass(all))"),
    ),
}
