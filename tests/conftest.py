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


@pytest.fixture(scope="session")
def engine() -> Engine:
    return _engine_or_skip()


@pytest.fixture(scope="session")
def mpi_available() -> bool:
    return shutil.which("mpirun") is not None
