"""Deck rendering: Jinja2 templates with StrictUndefined and typed filters.

Every value that reaches a deck passes a filter that checks and formats it:
``num`` (finite float, full precision), ``int``, ``ident`` (LIGGGHTS IDs),
``path`` (file names), ``word``/``words`` (keywords) and ``nums`` (lists). The
environment's ``finalize`` refuses any ``{{ value }}`` that did not go through
one of them, so no study value can be pasted in raw, and no string can inject
a LIGGGHTS command (LIGGGHTS has ``shell``, ``$()`` and ``&`` continuation).
"""
from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jinja2

from regomech.engine.deck_values import FILTERS, DeckToken
from regomech.engine.markers import MARKERS
from regomech.errors import RenderError
from regomech.util import write_text_atomic

def template_dir() -> Path:
    """The deck templates: package data in an installed wheel (``regomech/liggghts_templates``),
    the top-level ``liggghts_templates/`` in a source checkout or editable install."""
    here = Path(__file__).resolve().parent  # regomech/engine
    for candidate in (here.parent / "liggghts_templates", here.parent.parent / "liggghts_templates"):
        if (candidate / "fill.in.j2").is_file():
            return candidate
    raise RenderError(f"deck templates not found beside {here} (a broken install?)")


TEMPLATE_DIR = template_dir()

def _finalize(value: Any) -> Any:
    if isinstance(value, DeckToken):
        return value
    if value is None or value == "":
        return ""
    raise RenderError(
        f"value {value!r} reached a deck without a filter; use |num, |int, |ident, |path or |word"
    )


def make_environment(template_dir: Path = TEMPLATE_DIR, extra_dirs: Sequence[Path] = ()) -> jinja2.Environment:
    """The strict environment; ``extra_dirs`` (searched first) hold a plugin experiment's own
    templates, which may include the package's ``_*.j2`` pieces."""
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader([str(d) for d in (*extra_dirs, template_dir)]),
        undefined=jinja2.StrictUndefined,
        finalize=_finalize,
        autoescape=False,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters.update(FILTERS)
    env.globals["markers"] = MARKERS  # the deck protocol's print lines (regomech.engine.markers)
    return env


@dataclass(frozen=True)
class RenderedDeck:
    """A rendered deck: its file name and text (the files it reads are written by its experiment)."""

    name: str
    text: str

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()

    def write(self, directory: Path) -> Path:
        directory.mkdir(parents=True, exist_ok=True)
        return write_text_atomic(directory / self.name, self.text)


def render_template(
    template: str, context: Mapping[str, Any], deck_name: str | None = None, extra_dirs: Sequence[Path] = ()
) -> RenderedDeck:
    """Render one step template; any missing value or unsafe string raises RenderError."""
    env = make_environment(TEMPLATE_DIR, extra_dirs)
    try:
        text = env.get_template(template).render(**context)
    except jinja2.UndefinedError as err:
        raise RenderError(f"{template}: missing value: {err.message}") from None
    except jinja2.TemplateNotFound as err:
        raise RenderError(f"template not found: {err.name} (in {TEMPLATE_DIR})") from None
    name = deck_name or template.removesuffix(".j2")
    FILTERS["path"](name)  # the deck file name is checked as any path
    return RenderedDeck(name=name, text=text)
