"""What one steady single-wheel-testbed point costs, against grain size (so grain count) and travel.

Each case is the reference testbed (studies/single_wheel_testbed.toml: 25 N, 58 mm rim radius,
6 mm grousers, slip 0.2) on a bed just long enough for its travel, with the grains scaled.
A case records: grains, time step, wall time of the testbed run (fill excluded), wall time per
particle per step, whether the drift test found a steady window and how much of the travel it
needed (the window's start), the steady drawbar pull and torque with their standard errors,
the inertial number estimate, and the grain-to-grouser ratio (mean grain diameter / grouser
height). From the per-particle-step cost it extrapolates the wall time of one point at the
reference bed, so a default can be chosen that gives a steady point within 10 minutes.

Run: ``.venv/bin/python bench/testbed_cost.py [--quick|--full]`` (quick: one grain size, two
travels, a few minutes on 2 cores). Results: bench/results/testbed_cost[_quick].json.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

from regomech.experiments import testbed  # noqa: E402
from regomech.study.load import read_study_dict  # noqa: E402


def case_study(radius_m: float, travel_m: float, name: str) -> Any:
    """The reference testbed with grains of radius r and 1.25 r, its bed sized for the travel."""
    base = read_study_dict(C.STUDIES / "single_wheel_testbed.toml")
    base.pop("sweep", None)
    base["bed"].pop("target_bulk_density_kgm3", None)  # calibration fills would dominate the timing
    r1, r2 = radius_m, 1.25 * radius_m
    d = 2 * r2
    tb = base["testbed"]
    g = base["testbed"]["geometry"]
    outer = 0.5 * g["diameter_m"] + g["grouser_height_m"]
    length = 2 * (outer + tb["wall_margin_diameters"] * d) + travel_m + 0.005
    over = {
        "name": name,
        "grains": {"size": {"kind": "discrete", "radii_m": [r1, r2], "mass_fractions": [0.5, 0.5]}},
        "bed": {"length_m": round(length, 4), "width_m": round(max(0.12, g["width_m"] + 2 * (tb["wall_margin_diameters"] * d + 0.01)), 4)},
        "testbed": {"travel_m": travel_m, "render": False},
    }
    return C.study(base, **over)


def run_case(radius_m: float, travel_m: float) -> dict[str, Any]:
    st = case_study(radius_m, travel_m, f"tbcost_r{radius_m * 1e4:.0f}")
    bed_dir = C.ensure_bed(st)
    out = C.OUT / "testbed_cost" / f"r{radius_m * 1e4:.0f}_t{travel_m * 1e3:.0f}"
    engine = C.make_engine(1, rusage=False)
    t0 = time.monotonic()
    summary = testbed.run(st, out, engine, None, bed_dir)
    wall = time.monotonic() - t0
    n = C.bed_grains(bed_dir)
    steps = int(round((summary["drive_start_time_s"] + travel_m / st.testbed.carriage_speed_ms) / summary["dt_s"]))
    g = st.testbed.geometry
    d_mean = 2 * st.grains.mean_radius_m()
    return {
        "grain_radius_m": radius_m,
        "grains": n,
        "travel_m": travel_m,
        "dt_s": summary["dt_s"],
        "steps": steps,
        "wall_s": wall,
        "us_per_particle_step": wall / (n * steps) * 1e6,
        "steady": summary["steady"],
        "steady_window_start_travel_m": (summary["window_s"][0] - summary["drive_start_time_s"]) * st.testbed.carriage_speed_ms,
        "settle_s": summary["drive_start_time_s"],
        "drawbar_pull_N": summary["drawbar_pull_N"],
        "drawbar_pull_N_se": summary["drawbar_pull_N_se"],
        "torque_Nm": summary["torque_Nm"],
        "torque_Nm_se": summary["torque_Nm_se"],
        "sinkage_m": summary["sinkage_m"],
        "inertial_number": summary["inertial_number"],
        "grain_to_grouser_ratio": d_mean / g.grouser_height_m,
    }


def main(argv: list[str] | None = None) -> int:
    args = C.mode_from_argv(argv, __doc__.splitlines()[0]).parse_args(argv)
    mode = "quick" if args.quick else "full" if args.full else "default"
    if mode == "quick":
        cases = [(0.004, 0.05), (0.004, 0.10)]
    elif mode == "full":
        cases = [(0.004, 0.075), (0.004, 0.15), (0.003, 0.075), (0.0025, 0.075)]
    else:
        cases = [(0.004, 0.075), (0.004, 0.15), (0.003, 0.075)]
    m = C.machine()
    print(C.machine_line(m), flush=True)
    rows = []
    for r, travel in cases:
        print(f"case r = {r * 1e3:.1f} mm, travel {travel * 1e3:.0f} mm ...", flush=True)
        rows.append(run_case(r, travel))
        print(f"  {rows[-1]['grains']} grains, {rows[-1]['wall_s']:.0f} s, steady {rows[-1]['steady']}", flush=True)
    print(C.table(rows, [
        ("grain_radius_m", "r (m)", ".4g"), ("grains", "grains", "d"), ("travel_m", "travel (m)", ".3g"),
        ("wall_s", "wall (s)", ".0f"), ("us_per_particle_step", "us/particle-step", ".3g"),
        ("steady", "steady", ""), ("steady_window_start_travel_m", "steady from (m)", ".3g"),
        ("drawbar_pull_N", "DP (N)", ".3g"), ("drawbar_pull_N_se", "se", ".2g"),
        ("torque_Nm", "T (N m)", ".3g"), ("inertial_number", "I", ".2g"),
        ("grain_to_grouser_ratio", "d/h", ".2g"),
    ]))
    C.write_results("testbed_cost", {"machine": m, "mode": mode, "cases": rows}, mode)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
