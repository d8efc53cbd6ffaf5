"""The base of every study table: unknown keys are errors, and a validated table is frozen."""
from __future__ import annotations


from pydantic import (
    BaseModel,
    ConfigDict,
)




class FrozenModel(BaseModel):
    """Base: unknown keys are errors, models are immutable once validated."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


