"""What one steady single-wheel-testbed point costs, against grain size (so grain count) and travel.

Each measured case is the reference testbed (studies/single_wheel_testbed.toml: 25 N, 58 mm rim
radius, 6 mm grousers, slip 0.2) with its grains scaled (radii r and 1.25 r) on a bed just long
enough for the case's longest travel (cases of one grain size share that bed). A case records:
grains, time step, wall time of the testbed run (fill excluded), wall time per particle per
step, whether the drift test found a steady window and where it starts (travel), the steady
drawbar pull and torque with their standard errors, the inertial number estimate, and the
grain-to-grouser ratio (mean grain diameter / grouser height).

From the measured cost per particle-step (the median of the cases) the script predicts, without
running, the wall time of one point for every candidate default: grain radius (so d/h), travel
and carriage speed, each with the grain count the fill plans for its bed, the step the automatic
time step gives, the settle time measured, and the wheel's inertial number estimate at that
speed. A default is acceptable when its predicted point fits in 10 minutes.

Run: ``.venv/bin/python bench/testbed_cost.py [--quick|--full]`` (quick: the reference grains,
travels 0.05 and 0.10 m on one bed: about 10-20 minutes on the shared 2-core machine).
Results: bench/results/testbed_cost[_quick].json.
"""
from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

from regomech.experiments import testbed  # noqa: E402
from regomech.study.models import Study  # noqa: E402
from regomech.study.load import read_study_dict  # noqa: E402
from regomech.experiments.fill import plan_fill  # noqa: E402
from regomech.study.timestep import decide_timestep  # noqa: E402
from regomech.experiments.wheel import inertial_number  # noqa: E402

LIMIT_S = 600.0  # a steady point in at most 10 minutes


def case_study(radius_m: float, travel_m: float, name: str, bed_travel_m: float | None = None,
               speed_ms: float | None = None) -> Study:
    """The reference testbed with grains of radius r and 1.25 r, its bed sized for ``bed_travel_m``
    (default: the travel itself)."""
    base = read_study_dict(C.STUDIES / "single_wheel_testbed.toml")
    base.pop("sweep", None)
    base["bed"].pop("target_bulk_density_kgm3", None)  # calibration fills would dominate the timing
    r1, r2 = radius_m, 1.25 * radius_m
    d = 2 * r2
    tb = base["testbed"]
    g = tb["geometry"]
    outer = 0.5 * g["diameter_m"] + g["grouser_height_m"]
    length = 2 * (outer + tb["wall_margin_diameters"] * d) + (bed_travel_m or travel_m) + 0.005
    width = max(0.12, g["width_m"] + 2 * (tb["wall_margin_diameters"] * d + 0.01))
    testbed_over: dict[str, Any] = {"travel_m": travel_m, "render": False}
    if speed_ms is not None:
        testbed_over["carriage_speed_ms"] = speed_ms
    over = {
        "name": name,
        "grains": {"size": {"kind": "discrete", "radii_m": [r1, r2], "mass_fractions": [0.5, 0.5]}},
        "bed": {"length_m": round(length, 4), "width_m": round(width, 4)},
        "testbed": testbed_over,
    }
    return C.study(base, **over)


def grouser_ratio(st: Study) -> float:
    """Mean grain diameter / grouser height."""
    return 2 * st.grains.mean_radius_m() / st.testbed.geometry.grouser_height_m


def run_case(radius_m: float, travel_m: float, bed_travel_m: float, slip: float | None = None) -> dict[str, Any]:
    st = case_study(radius_m, travel_m, f"tbcost_r{radius_m * 1e4:.0f}_b{bed_travel_m * 1e3:.0f}", bed_travel_m)
    if slip is not None:
        st = st.model_copy(update={"testbed": st.testbed.model_copy(update={"slip": slip})})
    bed_dir = C.ensure_bed(st)
    out = C.OUT / "testbed_cost" / f"r{radius_m * 1e4:.0f}_t{travel_m * 1e3:.0f}_i{st.testbed.slip * 100:.0f}"
    engine = C.make_engine(1, rusage=False)
    t0 = time.monotonic()
    summary = testbed.run(st, out, engine, None, bed_dir)
    wall = time.monotonic() - t0
    n = C.bed_grains(bed_dir)
    steps = int(round((summary["drive_start_time_s"] + travel_m / st.testbed.carriage_speed_ms) / summary["dt_s"]))
    return {
        "grain_radius_m": radius_m,
        "slip": st.testbed.slip,
        "grains": n,
        "bed_length_m": st.bed.length_m,
        "travel_m": travel_m,
        "dt_s": summary["dt_s"],
        "steps": steps,
        "wall_s": wall,
        "engine_wall_s": summary.get("wall_s"),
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
        "grain_to_grouser_ratio": grouser_ratio(st),
        "loadavg_after": C.loadavg(),
    }


def predict(radius_m: float, travel_m: float, speed_ms: float, us_pps: float, settle_s: float,
            sinkage_m: float) -> dict[str, Any]:
    """Predicted wall time of one point (no engine run): planned grains x steps x measured cost."""
    st = case_study(radius_m, travel_m, "tbcost_predict", speed_ms=speed_ms)
    n = plan_fill(st).expected_grains
    dt = decide_timestep(st, "testbed").dt_s
    steps = int(round((settle_s + travel_m / speed_ms) / dt))
    wall = us_pps * 1e-6 * n * steps
    tb = st.testbed
    g = st.gravity_ms2
    grains = st.layer_grains()
    r_slip = tb.geometry.radius_m if tb.slip_radius == "rim" else tb.geometry.outer_radius_m
    omega = testbed.spin_rate_for_slip(tb.slip, speed_ms, 0.0, r_slip)
    inum = inertial_number(omega, tb.geometry.outer_radius_m, tb.geometry.width_m, tb.mass_kg(g), g,
                          sinkage_m, 2 * grains[-1].mean_radius_m(), grains[-1].density_kgm3)
    return {
        "grain_radius_m": radius_m, "grain_to_grouser_ratio": grouser_ratio(st), "bed_length_m": st.bed.length_m,
        "travel_m": travel_m, "carriage_speed_ms": speed_ms, "grains_planned": n, "dt_s": dt, "steps": steps,
        "predicted_wall_s": wall, "fits_10_min": wall <= LIMIT_S, "inertial_number": inum,
    }


def main(argv: list[str] | None = None) -> int:
    parser = C.mode_from_argv(argv, __doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="only the chosen default: reference grains, 0.15 m travel, at --slip (results: testbed_cost_check)")
    parser.add_argument("--slip", type=float, default=None, help="slip of the measured cases (default: the study's, 0.2)")
    args = parser.parse_args(argv)
    mode = "check" if args.check else "quick" if args.quick else "full" if args.full else "default"
    if mode == "check":
        cases = [(0.004, 0.15)]
    elif mode == "quick":
        cases = [(0.004, 0.05), (0.004, 0.10)]
    elif mode == "full":
        cases = [(0.004, 0.075), (0.004, 0.15), (0.003, 0.075), (0.0025, 0.075)]
    else:
        cases = [(0.004, 0.075), (0.004, 0.15), (0.003, 0.075)]
    bed_travel = {r: max(t for rr, t in cases if rr == r) for r, _ in cases}
    m = C.machine()
    print(C.machine_line(m), flush=True)
    rows = []
    for r, travel in cases:
        print(f"case r = {r * 1e3:.1f} mm, travel {travel * 1e3:.0f} mm ...", flush=True)
        rows.append(run_case(r, travel, bed_travel[r], args.slip))
        print(f"  {rows[-1]['grains']} grains, {rows[-1]['wall_s']:.0f} s, steady {rows[-1]['steady']}", flush=True)
    print(C.table(rows, [
        ("grain_radius_m", "r (m)", ".4g"), ("grains", "grains", "d"), ("travel_m", "travel (m)", ".3g"),
        ("wall_s", "wall (s)", ".0f"), ("us_per_particle_step", "us/particle-step", ".3g"),
        ("steady", "steady", ""), ("steady_window_start_travel_m", "steady from (m)", ".3g"),
        ("drawbar_pull_N", "DP (N)", ".3g"), ("drawbar_pull_N_se", "se", ".2g"),
        ("torque_Nm", "T (N m)", ".3g"), ("inertial_number", "I", ".2g"),
        ("grain_to_grouser_ratio", "d/h", ".2g"),
    ]))
    us_pps = statistics.median(r["us_per_particle_step"] for r in rows)
    settle_s = max(r["settle_s"] for r in rows)
    sink = statistics.median(r["sinkage_m"] for r in rows)
    preds = [predict(r, t, v, us_pps, settle_s, sink)
             for r in (0.004, 0.003, 0.0025, 0.002) for t in (0.10, 0.15) for v in (0.1, 0.05)]
    print(f"\npredicted wall time of one point at the measured {us_pps:.3g} us per particle-step "
          f"(settle {settle_s:.2f} s, sinkage {sink * 1e3:.0f} mm):")
    print(C.table(preds, [
        ("grain_radius_m", "r (m)", ".4g"), ("grain_to_grouser_ratio", "d/h", ".2g"),
        ("travel_m", "travel (m)", ".3g"), ("carriage_speed_ms", "v (m/s)", ".3g"),
        ("bed_length_m", "bed (m)", ".3g"), ("grains_planned", "grains", "d"), ("dt_s", "dt (s)", ".2g"),
        ("steps", "steps", "d"), ("predicted_wall_s", "wall (s)", ".0f"), ("fits_10_min", "<= 10 min", ""),
        ("inertial_number", "I", ".2g"),
    ]))
    data = {"machine": m, "mode": mode, "cases": rows, "us_per_particle_step": us_pps, "predictions": preds, "limit_s": LIMIT_S}
    C.write_results("testbed_cost_check" if mode == "check" else "testbed_cost", data, mode)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
