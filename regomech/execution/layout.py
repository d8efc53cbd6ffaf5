"""The layout of a study directory: file names, paths of cases and beds, reading records.

Layout of a study directory (``STUDYDIR``, the ``--out`` of ``regomech sweep``)::

    STUDYDIR/
      sweep.json                 the plan: cases (id, index, parameters, fill key), shared beds
      .lock                      held by the runner working on this directory
      beds/<fill_key>/           one fill shared by every case with these fill inputs
        study.json  state.json  runner.log  .lock
        fill/                    bed.json, bed.restart, fill.in, log.liggghts, provenance.json
      cases/<case_id>/
        study.json               the resolved study of this case
        case.json                status: state, reason, excerpt, timestamps, host, run time
        summaries.json           what each step returned (written before state 'done')
        runner.log  .lock
        wheel/ triaxial/ ...     the steps after the fill (decks, provenance.json, outputs)
      slurm/<NNN>/               batch scripts, task lists, logs/ and submission.json
      results.parquet  results.csv

States: ``pending`` -> ``running`` -> ``done`` | ``failed``. A case is complete only when
``case.json`` says done *and* every output it lists exists; ``running`` with nobody holding the
case's lock means its runner died (partial), and it is always run again; failed cases run
again only with ``retry_failed``. Every record is written atomically (temp file + rename)
and changed only by the holder of the directory's ``.lock`` (``fcntl.flock``: released by
the kernel when a holder dies, even by SIGKILL).

Each case or bed runs in its own process (``python -m regomech.cli.main case|bed DIR``), both in the
local pool and as a Slurm array task, so one crashing case never takes others down.
"""
from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from regomech.experiments import registry as experiments

SWEEP_JSON = "sweep.json"
CASE_JSON = "case.json"
BED_STATE_JSON = "state.json"
SUMMARIES_JSON = "summaries.json"
RUNNER_LOG = "runner.log"
#: Where each step leaves its summary, relative to the run directory (from the experiment registry).
STEP_OUTPUTS = experiments.SUMMARY_FILES
STATES = ("pending", "running", "done", "failed")
EventCallback = Callable[["Event"], None]


@dataclass(frozen=True)
class Event:
    """Something a runner did: a bed or case started, finished or was skipped."""

    kind: str  # "bed" | "case" | "slurm"
    ident: str
    state: str
    detail: str = ""


# ---------------------------------------------------------------- small helpers
def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def case_dir(out_dir: Path, case_id: str) -> Path:
    return Path(out_dir) / "cases" / case_id


def bed_root(out_dir: Path, key: str) -> Path:
    return Path(out_dir) / "beds" / key


def read_record(path: Path) -> dict[str, Any] | None:
    """A JSON status record, or None if it is missing or unreadable."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _tail(path: Path, lines: int = 30) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""
