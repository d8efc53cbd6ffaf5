"""Progress lines with an ETA inside a DEM batch of the loop, and its cost in core-hours.

:class:`BatchProgress` takes the executors' :class:`~regomech.execution.layout.Event` objects (both
``run_local`` and ``run_slurm`` emit them through ``on_event``) and logs one line per finished run::

      run 3/9 done (c-1234abcd, 41 s); batch ETA 2 min

The ETA is the finished runs' mean wall time x the runs left / the parallel slots. A run reported
twice (the Slurm poller sees it first, ``run_slurm`` reports every case again when it returns) is
logged once. :class:`CostLedger` keeps each run's wall time x ranks and the role it was asked for,
and groups the core-hours by effect (``design:<effect>``, ``confirm:<effect>``, ``screen:<effect>``)
or role; runs that came from the cache cost 0 and are counted.
"""
from __future__ import annotations

import math
import re
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from regomech.execution.layout import CASE_JSON, Event, case_dir, read_record

#: Role prefixes that name the effect a run was made for (``design:bed_compaction``).
EFFECT_ROLES = ("design", "confirm", "screen", "refine")
#: The group of runs made for no effect (reference, baseline designs, replicates, the prediction).
BASELINE = "baseline"
_SECONDS = re.compile(r"^\s*([0-9.]+)\s*s\b")


#: the role prefix of a cheap-fidelity screening run (regomech.calibration.fidelity.CHEAP_ROLE)
CHEAP_PREFIX = "cheap/"


def role_fidelity(role: str) -> str:
    """``screen`` for a cheap-fidelity run (``cheap/design:cohesion``), else ``full``."""
    return "screen" if role.startswith(CHEAP_PREFIX) else "full"


def role_effect(role: str) -> str:
    """The effect a role is for (``confirm:wall_friction``, ``cheap/design:wall_friction`` -> ``wall_friction``),
    else ``baseline``."""
    head, sep, tail = role.removeprefix(CHEAP_PREFIX).partition(":")
    replicate = head == "replicate" or head.startswith("replicate-")  # an effect's point's replicate: replicate-2:crust
    return tail if sep and (head in EFFECT_ROLES or replicate) and tail else BASELINE


def format_duration(seconds: float) -> str:
    """``41 s``, ``2 min``, ``1.5 h``."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def batch_eta(walls: Iterable[float], remaining: int, slots: int) -> float | None:
    """Mean wall time of the finished runs x runs left / parallel slots (None before the first)."""
    w = list(walls)
    if not w or remaining <= 0:
        return None if not w else 0.0
    return (sum(w) / len(w)) * remaining / max(1, min(slots, remaining))


class BatchProgress:
    """An ``on_event`` callback for one batch of ``total`` runs on ``slots`` parallel slots.

    ``wall_of(case_id)`` gives a finished run's wall time (its ``case.json`` ``run_s``); without it,
    or when it gives None, the event's detail (``"41.0 s"``) is read."""

    def __init__(self, total: int, slots: int, log: Callable[[str], None],
                 wall_of: Callable[[str], float | None] | None = None) -> None:
        self.total = int(total)
        self.slots = max(1, int(slots))
        self.log = log
        self.wall_of = wall_of
        self.finished: dict[str, str] = {}  # case id -> done | failed
        self.walls: dict[str, float] = {}  # done runs' wall times
        self.fills: dict[str, str] = {}
        self._lock = threading.Lock()

    def __call__(self, event: Event) -> None:
        with self._lock:
            if event.kind == "bed" and event.state in ("done", "failed") and event.ident not in self.fills:
                self.fills[event.ident] = event.state
                self.log(f"  fill {event.ident} {event.state}" + (f" ({event.detail.splitlines()[0]})" if event.detail else ""))
            elif event.kind == "case" and event.state in ("done", "failed") and event.ident not in self.finished:
                self._finished(event)

    def _finished(self, event: Event) -> None:
        self.finished[event.ident] = event.state
        n = len(self.finished)
        wall = self.wall_of(event.ident) if self.wall_of else None
        if wall is None:
            m = _SECONDS.match(event.detail or "")
            wall = float(m.group(1)) if m else None
        if event.state == "done" and wall is not None:
            self.walls[event.ident] = wall
        what = f"{event.ident}, {format_duration(wall)}" if wall is not None else event.ident
        if event.state == "failed" and event.detail:
            what += f": {event.detail.splitlines()[0][:120]}"
        line = f"  run {n}/{self.total} {event.state} ({what})"
        left = self.total - n
        eta = batch_eta(self.walls.values(), left, self.slots)
        if left > 0:
            line += f"; batch ETA {format_duration(eta)}" if eta is not None else "; batch ETA unknown (no run done yet)"
        self.log(line)


@dataclass(frozen=True)
class CostEntry:
    """One run (or fill) the loop asked for: its role, wall time and ranks; cached ones cost 0."""

    case_id: str
    role: str
    wall_s: float
    ranks: int
    cached: bool = False
    kind: str = "case"  # case | fill

    @property
    def effect(self) -> str:
        return role_effect(self.role)

    @property
    def core_hours(self) -> float:
        return 0.0 if self.cached else self.wall_s * self.ranks / 3600.0


class CostLedger:
    """Core-hours of the loop's runs, by role and by effect."""

    def __init__(self) -> None:
        self.entries: list[CostEntry] = []

    def add(self, entry: CostEntry) -> None:
        self.entries.append(entry)

    def _group(self, key: Callable[[CostEntry], str]) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for e in self.entries:
            g = out.setdefault(key(e), {"core_hours": 0.0, "runs": 0, "cached": 0, "fills": 0})
            g["core_hours"] += e.core_hours
            if e.kind == "fill":
                g["fills"] += 1
            elif e.cached:
                g["cached"] += 1
            else:
                g["runs"] += 1
        for g in out.values():
            g["core_hours"] = round(g["core_hours"], 6)
        return out

    def by_effect(self) -> dict[str, dict[str, Any]]:
        """``{effect | "baseline": {core_hours, runs, cached, fills}}``: runs counts executed cases,
        cached the requests that cost nothing (the run was in the cache, made by an earlier batch, or
        asked for twice in one batch), fills the shared beds filled for that group's first request."""
        return self._group(lambda e: e.effect)

    def by_role(self) -> dict[str, dict[str, Any]]:
        return self._group(lambda e: e.role)

    def summary(self, last: int | None = None) -> dict[str, Any]:
        """Totals and groups of every entry, or of the ``last`` ones (those of one loop)."""
        part = CostLedger()
        part.entries = self.entries if last is None else self.entries[max(0, len(self.entries) - last):] if last > 0 else []
        return {
            "core_hours": round(sum(e.core_hours for e in part.entries), 6),
            "fill_core_hours": round(sum(e.core_hours for e in part.entries if e.kind == "fill"), 6),
            "by_effect": part.by_effect(),
            "by_role": part.by_role(),
            "by_fidelity": part._group(lambda e: role_fidelity(e.role)),  # screen (cheap runs) and full
        }


def case_wall_s(cache_dir: Path, case_id: str) -> float | None:
    """``run_s`` of a case's record (None while it has none)."""
    rec = read_record(case_dir(cache_dir, case_id) / CASE_JSON) or {}
    v = rec.get("run_s")
    return float(v) if isinstance(v, (int, float)) else None


class RecordPoller:
    """While a Slurm batch runs, read the batch's ``case.json`` (and its beds' ``state.json``) records
    every ``poll_s`` and report each case (bed) that reached done/failed since the batch began as the
    executor's Event (``run_slurm`` reports cases only when the whole batch has ended, beds never).
    Used as a context manager around the executor call."""

    def __init__(self, cache_dir: Path, case_ids: Iterable[str], on_event: Callable[[Event], None],
                 poll_s: float = 2.0, beds: Iterable[str] = ()) -> None:
        from regomech.execution.layout import now_iso

        self.since = now_iso()  # a record finished before the batch began is an earlier attempt's
        self.cache_dir = Path(cache_dir)
        self.case_ids = list(case_ids)
        self.beds = list(beds)  # fill keys: their state.json are polled too
        self.on_event = on_event
        self.poll_s = max(0.05, float(poll_s))
        self.max_running = 0
        self.on_poll: Callable[[RecordPoller], None] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="regomech-batch-poller", daemon=True)

    def poll(self) -> None:
        from regomech.execution.layout import BED_STATE_JSON, bed_root

        for key in self.beds:
            rec = read_record(bed_root(self.cache_dir, key) / BED_STATE_JSON) or {}
            st = rec.get("state")
            if st in ("done", "failed") and str(rec.get("finished_at") or "") >= self.since:
                self.on_event(Event("bed", key, st, f"{rec.get('run_s') or 0:.1f} s" if st == "done" else (rec.get("reason") or "")))
        running = 0
        for cid in self.case_ids:
            rec = read_record(case_dir(self.cache_dir, cid) / CASE_JSON) or {}
            st = rec.get("state")
            if st == "running":
                running += 1
            elif st in ("done", "failed") and str(rec.get("finished_at") or "") >= self.since:
                detail = f"{rec.get('run_s') or 0:.1f} s" if st == "done" else (rec.get("reason") or "")
                self.on_event(Event("case", cid, st, detail))
        self.max_running = max(self.max_running, running)
        if self.on_poll:
            self.on_poll(self)

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            self.poll()

    def __enter__(self) -> RecordPoller:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
