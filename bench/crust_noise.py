"""Why the loop names a rig torque for the crust dataset: each candidate scored under its own
realisation scatter (issue #15, ``tests/test_loop.py::test_crust_is_named_or_said_confounded``).

The loop measures the model's realisation scatter once, on the reference (the baseline soil at
bed seeds + 1 .. + N), and scores every candidate under it. A cohesive crust of a few grains'
depth breaks in chunks, so a crusted bed's torque may scatter far more between bed seeds than
the plain bed's; scored under the plain bed's scatter, such a candidate pays for its own
realisation noise as misfit. This script measures that:

1. the loop on ``studies/measured/wheel_crust.toml`` (round 1; candidates crust, cohesion, rig
   torque): each candidate's delta BIC under the shared covariance C0;
2. replicates (bed seeds + 1 .. + N) of each DEM candidate's best run, of its confirming run
   and of the model at the data's truth (friction, crust thickness and cohesion from
   ``wheel_crust.truth.json``): the scatter per series (level and per bin) against the
   baseline's, and each point's Gaussian deviance under its own covariance,
   ``delta BIC_own = [chi2 + ln det C + k ln n]_candidate - [...]_baseline`` (output-only
   effects keep C0), in-sample and leave-one-out (each run under the other runs' scatter).

``--cache DIR`` reuses a loop cache (runs repeat exactly); about 15 DEM runs of the 1.6k-grain
dig on a cold cache (~1 min each alone).

    .venv/bin/python bench/crust_noise.py [--cache DIR] [--replicates 3]
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import OUT, STUDIES, machine, machine_line, table, write_results  # noqa: E402

from regomech.calibration.attribution import evaluate_candidate  # noqa: E402
from regomech.calibration.contention import own_comparison, own_deviance  # noqa: E402
from regomech.calibration.evaluator import Evaluator  # noqa: E402
from regomech.calibration.loop import LoopRun, load_inputs  # noqa: E402
from regomech.calibration.realisations import replicate_role  # noqa: E402

DATA = STUDIES / "measured" / "wheel_crust.toml"
BASE = STUDIES / "measured" / "base_wheel.toml"
CANDIDATES = ["crust", "cohesion", "rig_friction_torque"]


def scatter(comp: Any, ys: list[Any]) -> dict[str, dict[str, float]]:
    """Per channel: the sd of the realisations' series means (level) and the mean per-bin sd about them."""
    import numpy as np

    arr = np.vstack(ys)
    out: dict[str, dict[str, float]] = {}
    for s in comp.series:
        seg = arr[:, s.offset:s.offset + len(s.meas)]
        rest = seg - seg.mean(axis=1, keepdims=True)
        out[s.channel] = {"level_sd": float(seg.mean(axis=1).std(ddof=1)),
                          "bin_sd": float(math.sqrt(float(rest.var(axis=0, ddof=1).mean())))}
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", type=Path, default=OUT / "crust_noise_cache")
    p.add_argument("--replicates", type=int, default=3)
    args = p.parse_args()
    t0 = time.monotonic()
    m = machine()
    print(machine_line(m), flush=True)
    ms, bases, sources = load_inputs([DATA], BASE)
    ev = Evaluator(args.cache, jobs=1)
    lp = LoopRun(ms, bases, ev, CANDIDATES, lambda msg: print(msg, flush=True), 1, True, sources, args.replicates, None, None)
    res = lp.execute()
    state = res["baseline"]
    d0 = own_deviance(lp.comp, state.score.y, state.score.k)
    truth = json.loads(DATA.with_suffix(".truth.json").read_text())
    truth_params = {**truth["free"], **{f"crust:{k}": float(v) for k, v in truth["effects"]["crust"].items()}}

    def own(params: dict[str, float], k: int, first: Any | None) -> dict[str, Any]:
        reqs = [] if first is not None else [(params, "bench-point")]
        outs = lp.run(reqs + [(params, replicate_role(i)) for i in range(1, args.replicates + 1)])
        ys = ([lp.vectors[first.case_id]] if first is not None else []) + [lp.vectors[o.case_id] for o in outs if o.ok]
        c = own_comparison(lp.comp, ys)
        row: dict[str, Any] = {"params": params, "runs": len(ys), "scatter": scatter(lp.comp, ys),
                               "chi2_shared": [lp.comp.chi2(y) for y in ys], "chi2_own": [c.chi2(y) for y in ys],
                               "log_det_own": c.log_det(),
                               "delta_bic_own": [own_deviance(c, y, k) - d0 for y in ys]}
        loo = []
        for i in range(len(ys)):
            c2 = own_comparison(lp.comp, [y for j, y in enumerate(ys) if j != i])
            loo.append(own_deviance(c2, ys[i], k) - d0)
        row["delta_bic_own_loo"] = loo
        return row

    results: dict[str, Any] = {"baseline": {"chi2": state.score.chi2, "log_det": lp.comp.log_det(), "k": state.score.k,
                                            "scatter": scatter(lp.comp, lp.realisations)}, "candidates": {}, "points": {}}
    for e in lp.cands:
        r = evaluate_candidate(lp, state, e, {})
        if "_score" not in r:
            results["candidates"][e.name] = {"status": r["status"]}
            continue
        sc = r["_score"]
        row = {"delta_bic_shared": r["delta_bic"], "structured_gain": r["signature"]["gain_structured"],
               "significant": r["significant"], "best_run": sc.run.role, "params": dict(sc.run.params)}
        if e.needs_dem:
            row["own"] = own(dict(sc.run.params), sc.k, sc.run)
        results["candidates"][e.name] = row
        print(f"{e.name}: delta BIC {r['delta_bic']:+.1f} (shared C0)"
              + (f", {row['own']['delta_bic_own'][0]:+.1f} under its own scatter" if "own" in row else ""), flush=True)
    conf = next((r for r in lp.runs if r.role == "confirm:crust" and r.ok), None)
    if conf is not None:
        results["points"]["crust confirming run"] = own(dict(conf.params), state.score.k + 2, conf)
    results["points"]["the data's truth"] = own(truth_params, state.score.k + 2, None)
    rows = [{"model": "baseline (reference replicates)", **_sc(results["baseline"]["scatter"])}]
    for name, row in [*((f"{k} best run", v.get("own")) for k, v in results["candidates"].items()),
                      *results["points"].items()]:
        if row:
            rows.append({"model": name, **_sc(row["scatter"]), "chi2_c0": min(row["chi2_shared"]),
                         "own0": row["delta_bic_own"][0], "loo_med": statistics.median(row["delta_bic_own_loo"])})
    print("\nScatter between bed seeds (N m, m) and each point's delta BIC under its own covariance\n")
    print(table(rows, [("model", "model", ""), ("t_level", "torque level sd", ".3g"), ("t_bin", "torque bin sd", ".3g"),
                       ("s_level", "sinkage level sd", ".3g"), ("s_bin", "sinkage bin sd", ".3g"),
                       ("chi2_c0", "min chi2 under C0", ".4g"), ("own0", "dBIC own (first run)", "+.1f"),
                       ("loo_med", "dBIC own, leave-one-out median", "+.1f")]))
    rig = results["candidates"].get("rig_friction_torque", {})
    if "delta_bic_shared" in rig:
        print(f"\nrig torque (output only, shared C0): delta BIC {rig['delta_bic_shared']:+.1f}, score "
              f"{rig['delta_bic_shared'] - rig['structured_gain']:+.1f}")
    results["machine"] = m
    results["wall_s"] = time.monotonic() - t0
    results["dem_runs_executed"] = ev.executed
    write_results("crust_noise", results, "default")
    return 0


def _sc(s: dict[str, dict[str, float]]) -> dict[str, float]:
    return {"t_level": s["torque_Nm"]["level_sd"], "t_bin": s["torque_Nm"]["bin_sd"],
            "s_level": s["sinkage_m"]["level_sd"], "s_bin": s["sinkage_m"]["bin_sd"]}


if __name__ == "__main__":
    raise SystemExit(main())
