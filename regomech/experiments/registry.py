"""The registry of experiments: one place that knows each experiment's name, order and outputs.

Why: a step's name, order, output files and reader used to live in six places that disagreed
(a sweep over ``["fill", "time_scaling"]`` ran and was then recorded failed). Now study
validation (``Study.steps``), the runner (``regomech.experiments.pipeline``), the executor's completion check,
the results table and the loop's evaluator all ask this registry.

An experiment is implemented by one module, imported only when the experiment is rendered or
run (so validating a study imports nothing heavy). The module provides, as ASE's calculators
do for write-input / execute / read-results:

- ``render(study, out_dir, ranks, bed_dir) -> list[Path]``: write its decks, run nothing;
- ``run(study, out_dir, engine, progress, bed_dir) -> dict``: write inputs, run the engine
  (``regomech.engine.liggghts.Engine``), read the results; returns the summary it also writes to
  ``out_dir/<summary_file>``. A ``run`` that also takes the keyword ``plots`` is told when its
  plots are not wanted (the loop's cached runs: pictures nobody opens, 5-10 % of a small run);
  one without it makes them always.

Adding an experiment is one module, its templates, its tests and one :func:`register` call
(below for the shipped ones; a plugin or a test may register its own). Registration order is
the pipeline order.
"""
from __future__ import annotations

import importlib
import inspect
import json
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

from regomech.errors import ConfigError


@dataclass(frozen=True)
class Experiment:
    """What every consumer needs to know of one experiment, declared once."""

    name: str
    module: str
    needs_bed: bool
    summary_file: str  # relative to the run directory
    table_file: str | None = None  # the tidy table the loop and users read, relative to the run directory
    templates: tuple[str, ...] = ()
    description: str = ""
    #: whose stress scale bounds this experiment's time step and overlap (regomech.study.timestep):
    #: "fill" (overburden), "wheel" or "testbed" (wheel contact pressure), "triaxial" (sigma3)
    stress_scale: str = "fill"
    #: the study's rig tables (``wheel``, ``triaxial``, ``time_scaling``, ``testbed``) the experiment
    #: reads; a case ID hashes only the tables of its steps (regomech.study.identity), so a default
    #: changed in one rig's table leaves other studies' IDs alone. None: not declared, all count.
    study_tables: tuple[str, ...] | None = None

    def implementation(self) -> ModuleType:
        return importlib.import_module(self.module)

    def render(self, study: Any, out_dir: Path, ranks: int, bed_dir: Path) -> list[Path]:
        return list(self.implementation().render(study, Path(out_dir), ranks, Path(bed_dir)))

    def run(self, study: Any, out_dir: Path, engine: Any, progress: Callable[[int, int], None] | None,
            bed_dir: Path, *, plots: bool = True) -> dict[str, Any]:
        impl = self.implementation().run
        if not plots and "plots" in inspect.signature(impl).parameters:
            return dict(impl(study, Path(out_dir), engine, progress, Path(bed_dir), plots=False))
        return dict(impl(study, Path(out_dir), engine, progress, Path(bed_dir)))

    def read_summary(self, run_dir: Path) -> dict[str, Any]:
        """The summary this experiment left in ``run_dir`` (raises OSError/ValueError if absent)."""
        return dict(json.loads((Path(run_dir) / self.summary_file).read_text()))


_REGISTRY: dict[str, Experiment] = {}


def register(experiment: Experiment, replace: bool = False) -> Experiment:
    """Add ``experiment`` at the end of the pipeline order."""
    if experiment.name in _REGISTRY and not replace:
        raise ValueError(f"experiment {experiment.name!r} is already registered")
    _REGISTRY[experiment.name] = experiment
    return experiment


def unregister(name: str) -> None:
    """Remove a registered experiment (for tests that register their own)."""
    if name == "fill":
        raise ValueError("the fill cannot be unregistered: every other experiment starts from its bed")
    _REGISTRY.pop(name, None)


def get(name: str) -> Experiment:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ConfigError(f"steps: unknown experiment {name!r} (registered: {', '.join(_REGISTRY)})") from None


def names() -> tuple[str, ...]:
    """Registered experiment names in pipeline order (the fill first)."""
    return tuple(_REGISTRY)


def order_key(name: str) -> int:
    """Position of ``name`` in the pipeline (unknown names last)."""
    keys = names()
    return keys.index(name) if name in keys else len(keys)


class _SummaryFiles(Mapping[str, str]):
    """``{name: summary_file}`` read live from the registry (experiments registered later appear)."""

    def __getitem__(self, key: str) -> str:
        if key not in _REGISTRY:
            raise KeyError(key)
        return _REGISTRY[key].summary_file

    def __iter__(self) -> Iterator[str]:
        return iter(list(_REGISTRY))

    def __len__(self) -> int:
        return len(_REGISTRY)


#: Where each experiment leaves its summary, relative to the run directory.
SUMMARY_FILES: Mapping[str, str] = _SummaryFiles()


register(Experiment("fill", "regomech.experiments.fill", needs_bed=False, summary_file="fill/bed.json",
                    templates=("fill.in.j2",), study_tables=(), description="pour and settle the bed; calibrated pouring to a density"))
register(Experiment("wheel", "regomech.experiments.wheel", needs_bed=True, summary_file="wheel/summary.json",
                    table_file="wheel/timeseries.csv", templates=("wheel_dig.in.j2",), stress_scale="wheel",
                    study_tables=("wheel",), description="a wheel digging in place on a pivoting arm (Knuth et al. 2012)"))
register(Experiment("triaxial", "regomech.experiments.triaxial", needs_bed=False, summary_file="triaxial/strength.json",
                    table_file="triaxial/curves.csv", templates=("triaxial.in.j2",), stress_scale="triaxial",
                    study_tables=("triaxial",), description="servo triaxial cell (poured, or a core from the bed) and Mohr-Coulomb fit"))
register(Experiment("time_scaling", "regomech.experiments.time_scaling", needs_bed=True,
                    summary_file="time_scaling/comparison.json", templates=("wheel_dig.in.j2",), stress_scale="wheel",
                    study_tables=("wheel", "time_scaling"), description="the dig at 1x and k x the spin rate over the same revolutions"))
register(Experiment("testbed", "regomech.experiments.testbed", needs_bed=True, summary_file="testbed/steady.json",
                    table_file="testbed/timeseries.csv", templates=("testbed.in.j2",), stress_scale="testbed",
                    study_tables=("testbed",), description="single-wheel testbed: prescribed slip and slip angle on a vertical slide"))
