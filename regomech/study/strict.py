"""Strict numbers for the study models: a TOML boolean is never read as 1.0 or 0.

Pydantic's lax mode turns ``true`` into 1.0 for a float field, so ``contact.friction = true``
ran as friction 1.0. These aliases refuse booleans and keep every other lax conversion
(a TOML int for a float field, e.g. ``gravity = 10``, still works).
"""
from __future__ import annotations

from typing import Annotated, Any

from pydantic import BeforeValidator


def _no_bool(value: Any) -> Any:
    """Refuse a boolean where a number is expected (bool is an int subclass in Python)."""
    if isinstance(value, bool):
        raise ValueError(f"a boolean ({str(value).lower()}) where a number is expected")
    return value


#: A float field that refuses booleans (ints are accepted and converted).
Num = Annotated[float, BeforeValidator(_no_bool)]
#: An int field that refuses booleans.
Int = Annotated[int, BeforeValidator(_no_bool)]
