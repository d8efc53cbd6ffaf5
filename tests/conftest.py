"""Shared fixtures. Engine tests use the real LIGGGHTS; they are skipped only when it is absent."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from regomech.study.models import EngineConfig
from regomech.engine.liggghts import Engine

REPO = Path(__file__).resolve().parent.parent
STUDIES = REPO / "studies"


def _engine_or_skip() -> Engine:
    engine = Engine.from_config(EngineConfig())
    try:
        engine.resolved_executable()
    except Exception as err:  # pragma: no cover - CI installs LIGGGHTS
        pytest.skip(f"LIGGGHTS not available: {err}")
    return engine


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Markers that mean what they say: a test that uses the ``engine`` fixture (directly or
    through another fixture) is an ``engine`` test; one that uses the ``cluster`` fixture of
    test_slurm.py is a ``slurm`` test. So ``-m "not engine"`` never starts LIGGGHTS, and the
    pure tests of an engine module are not deselected with it."""
    for item in items:
        names = getattr(item, "fixturenames", ())
        if "engine" in names and item.get_closest_marker("engine") is None:
            item.add_marker(pytest.mark.engine)
        if "cluster" in names and item.get_closest_marker("slurm") is None:
            item.add_marker(pytest.mark.slurm)
    _longest_files_first(items)


def _longest_files_first(items: list[pytest.Item]) -> None:
    """Order the test files by expected cost, keeping each file's own order: first the files with
    a test whose own time limit (``pytest.mark.timeout``) is the longest -- set because it runs
    long -- then those with the most ``slow`` tests, then the most ``engine`` tests.
    ``--dist loadfile`` hands whole files to the workers in this order when
    ``--no-loadscope-reorder`` is given (``.ci/setup test`` gives it; by default xdist orders them by
    test count, which started the loops' few, long tests last). Starting the longest files first
    keeps one worker from idling while the other finishes them."""
    files: dict[str, list[pytest.Item]] = {}
    for item in items:
        files.setdefault(item.nodeid.split("::", 1)[0], []).append(item)

    def own_limit(item: pytest.Item) -> float:
        mark = item.get_closest_marker("timeout")
        return float(mark.args[0]) if mark is not None and mark.args else 0.0

    def cost(path: str) -> tuple[float, int, int]:
        its = files[path]
        return (-max(own_limit(it) for it in its),
                -sum(it.get_closest_marker("slow") is not None for it in its),
                -sum(it.get_closest_marker("engine") is not None for it in its))

    items[:] = [it for path in sorted(files, key=cost) for it in files[path]]


@pytest.fixture(scope="session")
def engine() -> Engine:
    return _engine_or_skip()


@pytest.fixture(scope="session")
def mpi_available() -> bool:
    return shutil.which("mpirun") is not None
