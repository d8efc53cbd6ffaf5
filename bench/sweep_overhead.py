"""Per-case overhead of our sweep code (plan/render, submit and run bookkeeping, collect) for the
local and Slurm executors, against the engine time of the same tiny cases.

    .venv/bin/python bench/sweep_overhead.py            # local; Slurm too when a cluster is up

The cases are studies/sweep_tiny.toml (4 fills of ~200 grains). Engine time is the sum of the
runs' ``wall_s`` from their provenance.json; overhead = wall time of the executor - engine time
(per case). A ratio overhead / engine time well below 1 means our code is not the bottleneck
even for the tiniest cases (real cases run for minutes to hours).
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

REPO = C.REPO

from regomech.execution.local import run_local  # noqa: E402
from regomech.execution.slurm_submit import SlurmSettings, run_slurm  # noqa: E402
from regomech.execution.results import collect  # noqa: E402
from regomech.execution.slurm import slurm_available  # noqa: E402
from regomech.study.sweep import load_sweep  # noqa: E402

STUDY = REPO / "studies" / "sweep_tiny.toml"


def _engine_s(out: Path) -> float:
    return sum(json.loads(p.read_text())["wall_s"] for p in out.rglob("provenance.json"))


def measure(executor: str, out: Path) -> dict[str, float]:
    t0 = time.perf_counter()
    plan = load_sweep(STUDY)
    t_plan = time.perf_counter() - t0
    t1 = time.perf_counter()
    if executor == "local":
        run_local(plan, out, jobs=2)
    else:
        run_slurm(plan, out, SlurmSettings(time_limit="00:10:00"), wait=True)
    t_run = time.perf_counter() - t1
    t2 = time.perf_counter()
    collect(out)
    t_collect = time.perf_counter() - t2
    n = len(plan.cases)
    engine = _engine_s(out)
    # runs overlap on 2 slots: compare per-case wall time with per-case engine time
    per_case_wall = t_run / n * 2
    per_case_engine = engine / n
    return {
        "cases": n,
        "plan_s": t_plan,
        "run_wall_s": t_run,
        "collect_s": t_collect,
        "engine_s_total": engine,
        "per_case_overhead_s": per_case_wall - per_case_engine,
        "per_case_engine_s": per_case_engine,
        "overhead_ratio": (per_case_wall - per_case_engine) / per_case_engine,
    }


def main() -> int:
    mach = C.machine()
    print(f"sweep_overhead on {C.machine_line(mach)}", flush=True)
    rows: dict[str, object] = {}
    with tempfile.TemporaryDirectory(prefix="regomech-sweep-bench-") as tmp:
        rows["local"] = measure("local", Path(tmp) / "local")
        if slurm_available():
            rows["slurm"] = measure("slurm", Path(tmp) / "slurm")
        else:
            rows["slurm"] = None
    print(f"sweep {STUDY.name}")
    print(f"{'executor':8s} {'cases':>5s} {'plan s':>7s} {'run s':>7s} {'collect s':>9s} {'engine s/case':>13s} "
          f"{'overhead s/case':>15s} {'overhead/engine':>15s}")
    for name, r in rows.items():
        if r is None:
            print(f"{name:8s} (no Slurm cluster up: start one with bash .ci/slurm_up.sh)")
            continue
        print(f"{name:8s} {r['cases']:5d} {r['plan_s']:7.2f} {r['run_wall_s']:7.2f} {r['collect_s']:9.3f} "
              f"{r['per_case_engine_s']:13.2f} {r['per_case_overhead_s']:15.2f} {r['overhead_ratio']:15.2f}")
    path = C.write_results("sweep_overhead", {**rows, "machine": mach, "loadavg_at_end": C.loadavg()})
    print(f"wrote {path.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
