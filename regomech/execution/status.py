"""Where the cases of a study stand: completion checks, one case's status, the whole study's.

A case is complete only when ``case.json`` says done *and* every output it lists exists;
``running`` with nobody holding the case's lock (and no Slurm task running it) means its
runner died, and it is pending again.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from regomech.errors import ExecutorError
from regomech.execution.layout import CASE_JSON, SWEEP_JSON, case_dir, read_record
from regomech.execution.locks import LOCK_NAME, lock_is_held
from regomech.experiments.fill import RESTART_NAME


# ---------------------------------------------------------------- verification
def bed_done(root: Path, key: str | None = None) -> bool:
    """A finished fill in ``root/fill``: bed.json (of this fill key) and its restart."""
    return fill_done(Path(root) / "fill", key)


def fill_done(fill_dir: Path, key: str | None = None) -> bool:
    """``fill_dir`` holds a finished fill: bed.json (of this fill key) and its restart."""
    fill_dir = Path(fill_dir)
    bed = read_record(fill_dir / "bed.json")
    if bed is None or not (fill_dir / RESTART_NAME).is_file():
        return False
    return key is None or bed.get("fill_key") == key


def case_outputs_present(cdir: Path, record: dict[str, Any]) -> bool:
    """Every output a done record lists exists (paths relative to the case directory)."""
    outputs = record.get("outputs") or {}
    if not outputs:
        return False
    return all((Path(cdir) / rel).is_file() for rel in outputs.values())


def case_complete(cdir: Path, record: dict[str, Any] | None = None) -> bool:
    rec = record if record is not None else read_record(Path(cdir) / CASE_JSON)
    return rec is not None and rec.get("state") == "done" and case_outputs_present(cdir, rec)


# ---------------------------------------------------------------- status
@dataclass(frozen=True)
class CaseStatus:
    """Where one case stands. ``state`` is one of pending/running/done/failed; ``detail`` says
    more (e.g. 'runner died: will run again', 'queued in Slurm (PENDING)')."""

    case_id: str
    index: int
    params: dict[str, Any]
    fill_key: str
    state: str
    detail: str = ""
    record: dict[str, Any] | None = None

    @property
    def run_s(self) -> float | None:
        return (self.record or {}).get("run_s")


def _slurm_states(job_ids: Sequence[str]) -> dict[str, str]:
    if not job_ids:
        return {}
    from regomech.execution import slurm

    if not slurm.slurm_available():
        return {}
    try:
        return slurm.job_states(list(job_ids))
    except ExecutorError:
        return {}


def _queued(rec: dict[str, Any] | None, states: dict[str, str]) -> str | None:
    """The Slurm state of a record's job when it is still queued or running there."""
    from regomech.execution.slurm import ACTIVE_STATES

    job = (rec or {}).get("slurm_job")
    st = states.get(job) if job else None
    return st if st in ACTIVE_STATES else None


def case_status(out_dir: Path, entry: dict[str, Any], slurm_states: dict[str, str] | None = None) -> CaseStatus:
    """Classify one case of ``sweep.json`` from its record, its outputs and its lock."""
    cid = entry["case_id"]
    cdir = case_dir(out_dir, cid)
    rec = read_record(cdir / CASE_JSON)
    args = (cid, entry.get("index", 0), entry.get("params", {}), entry.get("fill_key", ""))
    if rec is None:
        return CaseStatus(*args, "pending", "not started")
    state = rec.get("state", "pending")
    queued = _queued(rec, slurm_states or {})
    if state == "done":
        if case_outputs_present(cdir, rec):
            return CaseStatus(*args, "done", "", rec)
        return CaseStatus(*args, "pending", "outputs missing: will run again", rec)
    if state == "running":
        if lock_is_held(cdir / LOCK_NAME) or queued == "RUNNING":
            return CaseStatus(*args, "running", f"on {rec.get('host')}", rec)
        return CaseStatus(*args, "pending", "runner died: will run again", rec)
    if state == "failed":
        return CaseStatus(*args, "failed", rec.get("reason") or "", rec)
    if queued:
        return CaseStatus(*args, "pending" if queued == "PENDING" else "running", f"Slurm {rec['slurm_job']} {queued}", rec)
    return CaseStatus(*args, "pending", rec.get("reason") or "", rec)


def sweep_entries(out_dir: Path) -> list[dict[str, Any]]:
    """The cases listed in ``STUDYDIR/sweep.json``; ExecutorError when it is missing."""
    plan = read_record(Path(out_dir) / SWEEP_JSON)
    if plan is None:
        raise ExecutorError(f"{out_dir} holds no sweep ({SWEEP_JSON} is missing): run `regomech sweep` first")
    return list(plan.get("cases") or [])


def study_status(out_dir: Path, entries: list[dict[str, Any]] | None = None, query_slurm: bool = True) -> list[CaseStatus]:
    """Status of every case (from ``sweep.json`` unless ``entries`` are given)."""
    out_dir = Path(out_dir)
    entries = sweep_entries(out_dir) if entries is None else entries
    records = [read_record(case_dir(out_dir, e["case_id"]) / CASE_JSON) for e in entries]
    jobs = sorted({r["slurm_job"] for r in records if r and r.get("slurm_job") and r.get("state") in ("pending", "running")})
    states = _slurm_states(jobs) if query_slurm else {}
    return [case_status(out_dir, e, states) for e in entries]


def status_counts(statuses: Sequence[CaseStatus]) -> dict[str, int]:
    counts = {s: 0 for s in ("done", "running", "failed", "pending")}
    for st in statuses:
        counts[st.state] = counts.get(st.state, 0) + 1
    return counts
