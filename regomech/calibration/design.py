"""The loop's design size (issue 15 item 8): how many DEM runs calibrate and try each candidate.

A :class:`Design` sets three numbers, each chosen before anything runs:

- ``levels`` per free parameter, the reference (50 % of its range) included: the star design runs
  the others at :data:`LEVEL_FRACTIONS` of the range (3 levels: 10 % and 90 %, the loop's design
  until now; 2 levels: 90 % only, a linear surrogate in that parameter; 5 levels: 10, 30, 70, 90 %);
- ``replicates``: runs of the reference at bed seeds + 1 .. + N, the model's realisation scatter
  (:mod:`regomech.calibration.realisations`); 0 measures none: the chi2 then has the measurement
  noise alone (delta BIC overstated) and the intervals no seed part, and the loop says so;
- ``candidate_runs``: design runs per parameter of a DEM candidate (:func:`design_magnitudes`:
  1 run at the effect's largest design magnitude, 2 its own pair, 3 a third between them); each
  DEM candidate then gets one confirming run. Apparatus (output) candidates need no run.

:data:`DESIGNS` are the presets of ``regomech loop --design small|standard|full``; ``--levels``,
``--replicates`` and ``--candidate-runs`` override one number. A value out of range is refused
(:func:`make_design`, ConfigError naming the option and its range).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

from regomech.errors import ConfigError

if TYPE_CHECKING:  # the loop calls these; they only read its state
    from regomech.calibration.loop import LoopRun

__all__ = ["Design", "DESIGNS", "LEVEL_FRACTIONS", "LIMITS", "make_design", "design_magnitudes", "first_batch",
           "planned_runs", "design_notes", "design_summary"]
Requests = list[tuple[dict[str, float], str]]

#: the star design's fractions of a free parameter's range, by the number of levels (reference included)
LEVEL_FRACTIONS: dict[int, tuple[float, ...]] = {
    2: (0.9,), 3: (0.1, 0.9), 4: (0.1, 0.7, 0.9), 5: (0.1, 0.3, 0.7, 0.9),
}
#: allowed range of each number: (option, lowest, highest, what it is)
LIMITS: dict[str, tuple[str, int, int, str]] = {
    "levels": ("--levels", 2, 5, "levels per free parameter, the reference included"),
    "replicates": ("--replicates", 0, 8, "replicate runs of the reference at other bed seeds"),
    "candidate_runs": ("--candidate-runs", 1, 3, "design runs per parameter of a DEM candidate"),
}


@dataclass(frozen=True)
class Design:
    """How many DEM runs the loop spends: see the module doc."""

    name: str = "standard"
    levels: int = 3
    replicates: int = 3
    candidate_runs: int = 2

    def __post_init__(self) -> None:
        for attr, (opt, lo, hi, what) in LIMITS.items():
            v = getattr(self, attr)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ConfigError(f"design {self.name!r}: {opt} = {v!r} is out of range: {lo} to {hi} {what}")

    @property
    def fractions(self) -> tuple[float, ...]:
        """The star design's fractions of each free parameter's range (the reference's 50 % apart)."""
        return LEVEL_FRACTIONS[self.levels]

    def as_json(self) -> dict[str, Any]:
        return {**asdict(self), "free_fractions": list(self.fractions)}

    def describe(self) -> str:
        return (f"design {self.name}: {self.levels} levels per free parameter (reference + "
                f"{', '.join(f'{f:.0%}' for f in self.fractions)} of its range), {self.replicates} replicate(s), "
                f"{self.candidate_runs} design run(s) per candidate parameter + 1 confirmation")


DESIGNS: dict[str, Design] = {
    "small": Design("small", levels=2, replicates=1, candidate_runs=1),
    "standard": Design("standard", levels=3, replicates=3, candidate_runs=2),
    "full": Design("full", levels=5, replicates=5, candidate_runs=3),
}


def make_design(name: str = "standard", *, levels: int | None = None, replicates: int | None = None,
                candidate_runs: int | None = None) -> Design:
    """The preset ``name`` with any number overridden; ConfigError naming the option for a bad value."""
    if name not in DESIGNS:
        raise ConfigError(f"--design {name!r} is not a design size: one of {', '.join(DESIGNS)}")
    base = DESIGNS[name]
    over = {k: v for k, v in (("levels", levels), ("replicates", replicates), ("candidate_runs", candidate_runs))
            if v is not None}
    if not over:
        return base
    if all(getattr(base, k) == v for k, v in over.items()):
        return base
    return Design(f"{name} (custom)", **{**{k: getattr(base, k) for k in LIMITS}, **over})


def design_magnitudes(design: Sequence[float], runs: int) -> tuple[float, ...]:
    """An effect parameter's design magnitudes for ``runs`` design runs: its own when their number
    matches, one run its largest (so the surrogate's fitted range reaches that far), more runs
    evenly spaced between its first and last."""
    d = tuple(float(x) for x in design)
    if runs == len(d) or not d:
        return d
    if runs == 1:
        return (d[-1],)
    lo, hi = d[0], d[-1]
    return tuple(lo + (hi - lo) * i / (runs - 1) for i in range(runs))


# ---------------------------------------------------------------- the loop's runs under a design
def first_batch(lp: LoopRun, ref: Mapping[str, float]) -> tuple[Requests, dict[str, list[dict[str, float]]]]:
    """The first batch at full fidelity: the reference, the star design of the free parameters, the
    replicates and (unless a cheap screen ranks them first) each DEM candidate's design runs; with
    each candidate's design points."""
    from regomech.calibration.criteria import snap_to_grid
    from regomech.calibration.loop_priors import effect_design_requests
    from regomech.calibration.realisations import replicate_role

    reqs: Requests = [(dict(ref), "reference")]
    for s in lp.free:
        for frac in lp.design.fractions:
            reqs.append(({**ref, s.key: snap_to_grid(s.lo + frac * (s.hi - s.lo), s.lo, s.hi)}, "baseline-design"))
    reqs += [(dict(ref), replicate_role(k)) for k in range(1, lp.n_replicates + 1)]
    designs: dict[str, list[dict[str, float]]] = {}
    for e in lp.cands:
        if not e.needs_dem or lp.cheap is not None:
            continue
        for req in effect_design_requests(lp, e, ref):
            designs.setdefault(e.name, []).append(req)
            reqs.append((req, f"design:{e.name}"))
    return reqs, designs


def planned_runs(lp: LoopRun, ref: Mapping[str, float]) -> dict[str, Any]:
    """The run counts the design implies, before anything runs: the first batch (full and cheap),
    each candidate's runs, and round 1's total (exact without a screen; with one, the range from
    no candidate confirmed to the top ones). A run the cache holds, or one asked for twice (an
    apparatus candidate's confirmation at the baseline's parameters), costs nothing but is counted."""
    from regomech.calibration.fidelity import screen_requests
    from regomech.calibration.loop_priors import effect_design_requests

    full, _ = first_batch(lp, ref)
    cheap = screen_requests(lp, ref) if lp.cheap is not None else []
    per: dict[str, dict[str, Any]] = {}
    for e in lp.cands:
        if not e.needs_dem:
            per[e.name] = {"design": 0, "confirm": 1, "cheap_design": 0, "total": 1,
                           "note": "apparatus: fitted on the runs there are; one confirming run at its joint fit's "
                                   "free parameters (the baseline's confirmation, from the cache, when they agree)"}
            continue
        n = len(effect_design_requests(lp, e, ref))
        row: dict[str, Any] = {"design": n, "confirm": 1, "cheap_design": 0, "total": n + 1}
        if lp.cheap is not None:
            row["cheap_design"] = len(effect_design_requests(lp.cheap, lp.cheap.effect(e.name), ref))
            row["note"] = "design + confirm at full fidelity only if the cheap screen ranks it among the top"
        per[e.name] = row
    first = len(full) + len(cheap)
    # contention (regomech.calibration.contention): only when two or more candidates pass and one is a DEM
    # effect; at most the replicates of each candidate's points and a refined fit with its replicates
    reps = lp.n_replicates
    cont = 0
    if reps and len(lp.cands) > 1 and any(e.needs_dem for e in lp.cands):
        cont = sum((per[e.name]["design"] + 1) * reps + 1 + reps if e.needs_dem else reps for e in lp.cands)
    r1: dict[str, Any]
    if lp.cheap is None or lp.screen is None:
        r1 = {"min": first + 1 + len(per), "max": first + 1 + len(per)}
    else:
        n_top = lp.screen.top
        low = first + 1 + sum(1 for e in lp.cands if not e.needs_dem)
        top = sorted((per[e.name]["total"] for e in lp.cands if e.needs_dem), reverse=True)[:n_top]
        r1 = {"min": low, "max": low + sum(top),
              "note": f"max with the top {n_top} candidate(s) confirmed (more only when others are within the "
                      "confounding margin of the last one)"}
    r1["max_with_contention"] = r1["max"] + cont
    return {"design": lp.design.as_json(), "batch1": first, "batch1_full": len(full), "batch1_cheap": len(cheap),
            "per_candidate": per, "round1": r1,
            "contention": {"max": cont, "note": "only when two or more candidates pass and one changes the DEM: "
                                                f"{reps} replicate(s) of each contender's points, one refined fit each "
                                                "with its replicates (regomech.calibration.contention)"},
            "later_rounds": "round >= 2: at most one confirming run per remaining candidate the surrogate predicts to pass"}


def design_notes(lp: LoopRun) -> list[str]:
    """What the design size leaves unestimated, said in the report."""
    from regomech.calibration.realisations import NO_REPLICATES

    d = lp.design
    out = []
    if lp.model_noise and not lp.n_replicates:
        out.append(f"{d.name} design, 0 replicates: model noise {NO_REPLICATES}")
    elif lp.n_replicates == 1:
        out.append(f"{d.name} design, 1 replicate: the realisation scatter is from 2 runs (its seed part carries the "
                   "Student-t factor of 1 degree of freedom, 1.84)")
    if d.levels == 2 and lp.free:
        out.append(f"{d.name} design, 2 levels per free parameter: the surrogate is linear in each free parameter "
                   "and its own (leave-one-out) error is not estimated")
    if d.candidate_runs == 1 and any(e.needs_dem for e in lp.cands):
        out.append(f"{d.name} design, 1 design run per candidate parameter: each DEM candidate's surrogate is linear, "
                   "its fit reaches at most 10 % past that run")
        joint = [e.name for e in lp.cands if e.needs_dem and e.joint_design]
        if joint:
            out.append(f"{d.name} design: {', '.join(joint)} (a joint design) get(s) one point, scored as it is, "
                       "not fitted")
    return out


def design_summary(lp: LoopRun) -> dict[str, Any]:
    """``summary.json``'s ``design`` and ``screening`` (None without a cheap screen)."""
    return {"design": {**lp.design.as_json(), "replicates_run": lp.n_replicates},
            "screening": lp.screening}
