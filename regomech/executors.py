"""Kept for compatibility: the executors now live in :mod:`regomech.execution`.

This module only re-exports the names it used to define (and the engine helpers it used to
re-export), so older imports such as ``from regomech.executors import run_local`` keep working.
New code imports from the modules themselves:

- :mod:`regomech.execution.layout`: file names, ``case_dir``, ``bed_root``, ``read_record``;
- :mod:`regomech.execution.locks`: ``FileLock``, ``study_lock``, ``LOCK_NAME``, ``stop_stale_engines``;
- :mod:`regomech.execution.status`: ``CaseStatus``, ``case_status``, ``study_status``, completion checks;
- :mod:`regomech.execution.runner`: ``run_case``, ``run_bed``, ``prepare``;
- :mod:`regomech.execution.local`: ``select_work``, ``run_local``, ``SweepOutcome``;
- :mod:`regomech.execution.slurm_submit`: ``SlurmSettings``, ``submit_slurm``, ``run_slurm``.

Patching a name here (``monkeypatch.setattr(executors, ...)``) does not reach the code that
uses it: patch the module that looks it up.
"""
from __future__ import annotations

from regomech.engine import (
    ENGINE_PROCESS_NAMES,
    Engine,
    engine_processes_in,
    failure_excerpt,
    process_alive,
    stop_engines_in,
)
from regomech.execution.layout import (
    BED_STATE_JSON,
    CASE_JSON,
    RUNNER_LOG,
    STATES,
    STEP_OUTPUTS,
    SUMMARIES_JSON,
    SWEEP_JSON,
    Event,
    EventCallback,
    _tail,
    bed_root,
    case_dir,
    now_iso,
    read_record,
)
from regomech.execution.local import (
    SweepOutcome,
    Work,
    _child_env,
    _fail_dependants,
    _final_states,
    _Job,
    _package_root,
    _shell_line,
    _stop_jobs,
    available_cores,
    cli_command,
    run_local,
    select_work,
)
from regomech.execution.locks import (
    LOCK_NAME,
    FileLock,
    _alive,
    _ancestors,
    _mark,
    _try_lock,
    lock_is_held,
    stop_stale_engines,
    study_lock,
)
from regomech.execution.runner import (
    _base_record,
    _engine_excerpt,
    _failure,
    _finish,
    _read_study,
    _recording_end,
    _short_reason,
    _slurm_task_id,
    _start,
    new_case_record,
    prepare,
    run_bed,
    run_case,
)
from regomech.execution.slurm_submit import (
    SlurmSettings,
    _attempts,
    _job_name,
    _next_submission_dir,
    _submit,
    _unchanged,
    reconcile_slurm,
    run_slurm,
    submit_slurm,
)
from regomech.execution.status import (
    CaseStatus,
    _queued,
    _slurm_states,
    bed_done,
    case_complete,
    case_outputs_present,
    case_status,
    fill_done,
    status_counts,
    study_status,
    sweep_entries,
)

__all__ = [
    "BED_STATE_JSON", "CASE_JSON", "ENGINE_PROCESS_NAMES", "LOCK_NAME", "RUNNER_LOG", "STATES", "STEP_OUTPUTS",
    "SUMMARIES_JSON", "SWEEP_JSON",
    "CaseStatus", "Engine", "Event", "EventCallback", "FileLock", "SlurmSettings", "SweepOutcome", "Work",
    "available_cores", "bed_done", "bed_root", "case_complete", "case_dir", "case_outputs_present", "case_status",
    "cli_command", "engine_processes_in", "failure_excerpt", "fill_done", "lock_is_held", "new_case_record", "now_iso",
    "prepare", "process_alive", "read_record", "reconcile_slurm", "run_bed", "run_case", "run_local", "run_slurm",
    "select_work", "status_counts", "stop_engines_in", "stop_stale_engines", "study_lock", "study_status",
    "submit_slurm", "sweep_entries",
    # private names, re-exported for tests and older callers
    "_Job", "_alive", "_ancestors", "_attempts", "_base_record", "_child_env", "_engine_excerpt", "_fail_dependants",
    "_failure", "_final_states", "_finish", "_job_name", "_mark", "_next_submission_dir", "_package_root", "_queued",
    "_read_study", "_recording_end", "_short_reason", "_shell_line", "_slurm_states", "_slurm_task_id", "_start",
    "_stop_jobs", "_submit", "_tail", "_try_lock", "_unchanged",
]
