"""The loop's inputs: measurements with their base studies, loaded and checked before anything runs.

Shared by :func:`regomech.calibration.loop.run_loop`, the run plan (:mod:`regomech.calibration.plan`)
and the CLI's dry run, so that all three refuse the same inputs the same way.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from regomech.calibration.effects import get_effect
from regomech.calibration.fidelity import Fidelity, check_screenable
from regomech.calibration.measured import Measured, load_measured
from regomech.calibration.model import model_study_dict
from regomech.errors import ConfigError
from regomech.study.load import read_study_dict

__all__ = ["as_lists", "check_inputs", "load_inputs"]


def as_lists(measured: Measured | Sequence[Measured], base: Mapping[str, Any] | Sequence[Mapping[str, Any]]
             ) -> tuple[list[Measured], list[Mapping[str, Any]]]:
    """One measurement or several, with one base study each (or one for all), as two equal lists."""
    ms = [measured] if isinstance(measured, Measured) else list(measured)
    bases = [base] * len(ms) if isinstance(base, Mapping) else list(base)
    if not ms or len(bases) != len(ms):
        raise ConfigError(f"the loop needs one base study per measurement (got {len(ms)} measurement(s), {len(bases)} "
                          "base stud(ies))")
    return ms, bases


def check_inputs(ms: Sequence[Measured], bases: Sequence[Mapping[str, Any]], candidates: Sequence[str] | None,
                 screen: Fidelity | None = None) -> None:
    """Every check of the loop's inputs that needs no run (ConfigError naming the field), before anything is written."""
    from regomech.calibration.checks import check_loop_inputs

    for m, b in zip(ms, bases):
        check_loop_inputs(m, model_study_dict(b, m))
    for c in candidates or ():
        get_effect(c)
    if screen is not None:
        check_screenable(ms, [model_study_dict(b, m) for m, b in zip(ms, bases)], screen)


def load_inputs(measured_paths: Sequence[Path], study_path: Path | None
                ) -> tuple[list[Measured], list[dict[str, Any]], list[str]]:
    """Measurements and their base studies: a sidecar's own ``study`` key (relative to it), else
    ``study_path``; ConfigError naming a sidecar that has neither."""
    ms, bases, sources = [], [], []
    for p in measured_paths:
        m = load_measured(p)
        sp = m.study_path or study_path
        if sp is None:
            raise ConfigError(f"{m.sidecar_path}: no base study: give study = \"...\" in the sidecar (relative to it) "
                              "or --study")
        ms.append(m)
        bases.append(read_study_dict(sp))
        sources.append(str(sp))
    return ms, bases, sources
