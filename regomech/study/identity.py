"""Identity: one canonical hash for everything that names a run by its inputs.

Case IDs (a resolved study), fill keys (the parts of a study a bed depends on), study hashes
(a finished step's record) and wheel mesh names all use :func:`canonical_hash`: SHA-256 of the
JSON with sorted keys and compact separators, so equal inputs give equal names on any machine.
"""
from __future__ import annotations

import hashlib
import json
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from regomech.study.models import Study

CASE_ID_PREFIX = "c-"
CASE_ID_HEX = 12


def canonical_json(data: Any) -> str:
    return json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)


def canonical_hash(data: Any, length: int = 16) -> str:
    """The first ``length`` hex digits of the SHA-256 of ``data``'s canonical JSON."""
    return hashlib.sha256(canonical_json(data).encode("utf-8")).hexdigest()[:length]


#: The study's tables that belong to one rig each; a case hashes only those its steps read.
RIG_TABLES = ("wheel", "triaxial", "time_scaling", "testbed")


def rig_tables_used(study: Study) -> set[str]:
    """The rig tables the study's steps read (every one, if a step does not declare its own)."""
    from regomech.experiments import registry

    used: set[str] = set()
    for step in study.steps:
        tables = registry.get(step).study_tables
        if tables is None:
            return set(RIG_TABLES)
        used.update(tables)
    return used


def case_id(study: Study) -> str:
    """Stable ID of a resolved study: ``c-`` + 12 hex digits of the hash of its canonical JSON,
    without the sweep table and the tables of rigs its steps do not run (a wheel study's ID does
    not move when a testbed default does)."""
    unused = set(RIG_TABLES) - rig_tables_used(study)
    return CASE_ID_PREFIX + canonical_hash(study.model_dump(mode="json", exclude={"sweep", *unused}), CASE_ID_HEX)


def fill_inputs(study: Study) -> dict[str, Any]:
    """The parts of a study the filled bed depends on (cases equal here share one bed)."""
    d = study.model_dump(mode="json")
    return {k: d[k] for k in ("gravity", "grains", "contact", "bed", "timestep")} | {"ranks": study.engine.ranks}


def fill_key(study: Study) -> str:
    """Hash of :func:`fill_inputs`: the key of a reusable bed restart."""
    return canonical_hash(fill_inputs(study))
