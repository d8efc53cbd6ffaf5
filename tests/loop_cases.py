"""What the measured-data loop's engine tests share (tests/test_loop.py, tests/test_loop_crust.py):
the shipped synthetic datasets, their truths, and one loop run on a shared DEM cache."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from regomech.calibration.evaluator import Evaluator
from regomech.calibration.loop import run_loop
from regomech.calibration.measured import load_measured
from regomech.study.load import read_study_dict

REPO = Path(__file__).resolve().parent.parent
MEASURED = REPO / "studies" / "measured"


def truth(name: str) -> dict[str, Any]:
    """The effect a dataset hides, and its magnitude (NAME.truth.json, written by make_datasets.py)."""
    return json.loads((MEASURED / f"{name}.truth.json").read_text())


def run_case(name: str, study: str, out: Path, ev: Evaluator, candidates: list[str], other: str | None = None,
             other_study: str | None = None, predict: bool = False) -> dict[str, Any]:
    """The loop on dataset ``name`` against base study ``study``; ``_runs_this_loop`` is the DEM runs
    it did not find in ``ev``'s cache."""
    m = load_measured(MEASURED / f"{name}.toml")
    o = load_measured(MEASURED / f"{other}.toml") if other else None
    ob = read_study_dict(MEASURED / other_study) if other_study else None
    before = ev.executed
    s = run_loop(m, read_study_dict(MEASURED / study), out, evaluator=ev, candidates=candidates, other=o,
                 other_base=ob, predict=predict or o is not None, study_source=study)
    s["_runs_this_loop"] = ev.executed - before
    return s


def added(s: dict[str, Any]) -> list[str]:
    """The effects the loop added, in order."""
    return [e["name"] for e in s["effects_added"]]


def round1(s: dict[str, Any]) -> dict[str, Any]:
    return s["rounds"][0]


def confounded_or_added(s: dict[str, Any], effect: str, rivals: tuple[str, ...]) -> bool:
    """The loop's answer for an injected ``effect`` that ``rivals`` may mimic: True when round 1
    says confounded (it names ``effect`` and a rival, adds neither of them); False when it added
    ``effect`` itself, with no rival within the margin. Naming a rival alone fails."""
    conf = round1(s).get("confounded")
    if conf:
        assert effect in conf["effects"] and set(conf["effects"]) & set(rivals), conf
        assert "confounded" in conf["message"] and not set(added(s)) & {effect, *rivals}
        return True
    names = added(s)
    assert names and names[0] == effect, f"named {names} for an injected {effect}"
    return False
