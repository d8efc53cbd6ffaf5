"""regomech: LIGGGHTS as a terramechanics laboratory for rover wheels and regolith."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:  # pragma: no cover
    import pandas as pd


def load_study(path: Any) -> "pd.DataFrame":
    """The results table of a study directory (or study file): one row per case, the swept
    parameters and every step's summary metrics. See :func:`regomech.execution.results.load_study`."""
    from regomech.execution.results import load_study as _load

    return _load(path)
