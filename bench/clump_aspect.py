"""Aspect ratio of two-sphere clumps against peak phi in the cube, with specimens that place every
planned grain (issue #16 item 4).

The cell test of tests/test_triaxial.py (75 mm cube, initial solid fraction 0.35) places only 322 of
583 planned clumps at aspect 2.0: long bodies do not fit a dense random insertion. Here the pour is
looser in a wider cell (90 mm, initial solid fraction 0.22: the same ~630 grains), so spheres, aspect
1.5 and aspect 2.0 start from specimens of the same grain count and preparation. Each shape runs at
two bed seeds (the insertion's seeds); the table gives peak and critical phi per seed, their mean,
and the differences against spheres and against aspect 1.5 with the seeds' spread.

    .venv/bin/python bench/clump_aspect.py [--seeds 2024,2025] [--width 0.09] [--phi0 0.22]
"""
from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import OUT, REPO, machine, machine_line, make_engine, table, write_results  # noqa: E402

from regomech.experiments import triaxial  # noqa: E402
from regomech.study.load import study_from_dict  # noqa: E402

SHAPES = {"spheres": {"kind": "sphere"},
          "clumps 1.5": {"kind": "multisphere", "n_spheres": 2, "aspect_ratio": 1.5},
          "clumps 2.0": {"kind": "multisphere", "n_spheres": 2, "aspect_ratio": 2.0}}


def base_cell() -> dict[str, Any]:
    """The cell of tests/test_triaxial.py (its BASE study)."""
    sys.path.insert(0, str(REPO / "tests"))
    import test_triaxial  # the test's own study, so the two stay one

    return copy.deepcopy(test_triaxial.BASE)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="2024,2025")
    p.add_argument("--width", type=float, default=0.09)
    p.add_argument("--phi0", type=float, default=0.22)
    args = p.parse_args()
    m = machine()
    print(machine_line(m), flush=True)
    seeds = [int(s) for s in args.seeds.split(",")]
    rows: list[dict[str, Any]] = []
    for seed in seeds:
        for name, shape in SHAPES.items():
            d = base_cell()
            d["grains"]["shape"] = shape
            d["bed"]["seed"] = seed
            d["triaxial"].update({"sample_width_m": args.width, "initial_solid_fraction": args.phi0})
            st = study_from_dict(d)
            out = OUT / "clump_aspect" / f"{name.replace(' ', '_')}_s{seed}"
            t0 = time.monotonic()
            res = triaxial.run(st, out, make_engine(1, rusage=False), None, out / "fill")
            cells = [json.loads(p.read_text()) for p in sorted((out / "triaxial").glob("s*_*/cell.json"))]
            rows.append({"shape": name, "seed": seed, "phi_peak": res["friction_angle_peak_deg"],
                         "phi_crit": res.get("friction_angle_critical_deg"),
                         "grains": min(c["n_grains"] for c in cells),
                         "placed": min(c["inserted_fraction_of_planned"] for c in cells),
                         "lost": sum(t["lost_grains"] for t in res["tests"]), "wall_s": time.monotonic() - t0})
            print(rows[-1], flush=True)
    print("\nPeak and critical phi per shape and bed seed\n")
    print(table(rows, [("shape", "grains", ""), ("seed", "bed seed", ""), ("grains", "grains in the cell", ""),
                       ("placed", "placed / planned", ".2f"), ("lost", "lost", ""), ("phi_peak", "peak phi (deg)", ".2f"),
                       ("phi_crit", "critical phi (deg)", ".2f"), ("wall_s", "wall (s)", ".0f")]))
    by = {(r["shape"], r["seed"]): r["phi_peak"] for r in rows}
    diffs = []
    for a, b in (("clumps 1.5", "spheres"), ("clumps 2.0", "spheres"), ("clumps 2.0", "clumps 1.5")):
        dphi = [float(by[(a, s)]) - float(by[(b, s)]) for s in seeds]
        diffs.append({"pair": f"{a} - {b}", "mean": statistics.mean(dphi),
                      "spread": (max(dphi) - min(dphi)) if len(dphi) > 1 else None, "per_seed": dphi})
    print("\nPeak phi differences, paired by bed seed (deg)\n")
    print(table(diffs, [("pair", "pair", ""), ("mean", "mean", "+.2f"), ("spread", "max - min over seeds", ".2f")]))
    write_results("clump_aspect", {"machine": m, "width_m": args.width, "initial_solid_fraction": args.phi0,
                                   "rows": rows, "differences": diffs}, "default")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
