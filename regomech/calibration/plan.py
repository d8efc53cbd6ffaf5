"""``regomech loop --dry-run``: the loop's inputs checked and its first batch of DEM runs costed."""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, cast

from regomech.calibration.criteria import MAX_ROUNDS
from regomech.calibration.design import Design, planned_runs
from regomech.calibration.evaluator import Evaluator
from regomech.calibration.fidelity import Fidelity, screen_requests
from regomech.calibration.loop import LoopRun
from regomech.calibration.loop_inputs import as_lists, check_inputs
from regomech.calibration.measured import Measured
from regomech.calibration.realisations import DEFAULT_REPLICATES
from regomech.errors import ConfigError
from regomech.study.load import study_from_dict

__all__ = ["plan_loop"]


def plan_loop(
    measured: Measured | Sequence[Measured],
    base: Mapping[str, Any] | Sequence[Mapping[str, Any]],
    *,
    candidates: Sequence[str] | None = None,
    model_noise: bool = True,
    ranks: int = 1,
    replicates: int = DEFAULT_REPLICATES,
    design: Design | None = None,
    screen: Fidelity | None = None,
) -> dict[str, Any]:
    """What ``regomech loop --dry-run`` shows: every input checked (sidecars, studies, ``[free]``
    bounds, unit slips, the design size and screen), the first batch of DEM runs (with a screen, its
    cheap runs too) with each run's estimated cost, and the run counts of the design
    (:func:`~regomech.calibration.design.planned_runs`: per candidate, round 1). Runs nothing and
    writes nothing. Later batches depend on the first one's results."""
    from regomech.experiments.cost import estimate_cost

    ms, bases = as_lists(measured, base)
    check_inputs(ms, bases, candidates, screen)
    # no evaluator: the dry run only builds requests, it never runs one
    lp = LoopRun(ms, bases, cast(Evaluator, None), candidates, lambda msg: None, MAX_ROUNDS, model_noise,
                 replicates=replicates, design=design, screen=screen)
    ref = lp.reference_params()
    reqs, _ = lp.batch1_requests(ref)
    runs: list[dict[str, Any]] = []
    todo = [(lp, params, role) for params, role in reqs]
    if lp.cheap is not None:
        todo += [(lp.cheap, params, lp.cheap.role_prefix + role) for params, role in screen_requests(lp, ref)]
    for loop, params, role in todo:
        dem_params, legs = loop.cases(params, role)
        for leg, (d, pts) in zip(loop.legs, legs):
            for row, sd in pts if pts is not None else [(-1, d)]:
                extra: dict[str, Any] = {"measurement": leg.name} if lp.joint else {}
                if row >= 0:
                    extra["point"] = {"slip": sd["testbed"]["slip"], "slip_angle_deg": sd["testbed"]["slip_angle_deg"]}
                try:
                    study = study_from_dict(sd, source=f"loop run {role}")
                except ConfigError as err:  # the loop records such a run as failed; the plan says why
                    runs.append({"role": role, "params": dem_params, "cost": None, "invalid": str(err), **extra})
                    continue
                runs.append({"role": role, "params": dem_params, "cost": estimate_cost(study, ranks), **extra})
    return {
        "kind": lp.kind,
        "measurements": [leg.name for leg in lp.legs],
        "notes": lp.notes(),
        "skipped_points": lp.skipped_points,
        "free": {s.key: [s.lo, s.hi] for s in lp.free},
        "shared": {s.key: [lp.legs[i].name for i in lp.free_legs[s.key]] for s in lp.free},
        "priors": {leg.name: [pr.describe() for pr in leg.m.priors.priors.values()] for leg in lp.legs},
        "ties": {leg.name: [t.describe() for t in leg.m.priors.tie_list] for leg in lp.legs},
        "candidates": [e.name for e in lp.cands],
        "not_applicable": lp.not_applicable,
        "runs": runs,
        "core_hours": sum(r["cost"].core_hours for r in runs if r["cost"] is not None),
        "planned": planned_runs(lp, ref),
        "screen": lp.screen.as_json() if lp.cheap is not None and lp.screen is not None else None,
    }
