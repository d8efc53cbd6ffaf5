"""A stand-in for the loop's Evaluator: answers each request with a stated response (a test of
the loop's fit and report, not of any physics), counting runs as an Evaluator does."""
from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from regomech.calibration.evaluator import RunOutput

#: (case id, params, the run's study dict, role) -> the run's output
Response = Callable[[str, dict[str, float], dict[str, Any], str], RunOutput]


class StandIn:
    backend = "stand-in"
    jobs = 1

    def __init__(self, cache: Path, response: Response) -> None:
        self.cache_dir = cache
        self.response = response
        self.n = 0

    @property
    def counts(self) -> dict[str, int]:
        return {"dem_runs": self.n, "cached": 0, "failed": 0, "batches": 0}

    def evaluate(self, requests: Sequence[tuple[dict[str, float], dict[str, Any], str]]) -> list[RunOutput]:
        out = []
        for params, sd, role in requests:
            self.n += 1
            out.append(self.response(f"c-{self.n}", dict(params), sd, role))
        return out
