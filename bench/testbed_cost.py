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

import math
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


# ------------------------------------------------------------------ sweep directories: drift per travel

BLOCK_TAIL = 5  # the late trend: block means of the last half of a 10-block drive


def _engine_steps(log: Path) -> int:
    """Steps the engine ran (the sum of its ``Loop time ... for N steps`` lines)."""
    if not log.is_file():
        return 0
    return sum(int(m.group(3)) for m in map(C._LOOP.match, log.read_text(errors="replace").splitlines()) if m)


def point_row(case_dir: Path) -> dict[str, Any]:
    """One testbed point of a sweep directory: cost, steady flag, where the window starts, and each
    drift channel's drift per metre of travel (the drift test's slope over its window, and the slope
    over the last half of the drive) against its standard error."""
    import json

    import numpy as np
    import pandas as pd

    from regomech.analysis.steady_state import block_slope

    tb_dir = case_dir / "testbed"
    s = json.loads((tb_dir / "steady.json").read_text())
    study = json.loads((case_dir / "study.json").read_text())
    case = json.loads((case_dir / "case.json").read_text())
    tb, bed = study["testbed"], study["bed"]
    v = float(tb["carriage_speed_ms"])
    ts = pd.read_csv(tb_dir / "timeseries.csv")
    drive = ts[ts["phase"] == "drive"].reset_index(drop=True)
    n = int(tb["n_blocks"])
    t = drive["time_s"].to_numpy()
    edges = np.linspace(t[0], t[-1] + 1e-12, n + 1)
    block = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, n - 1)
    centres_m = (0.5 * (edges[:-1] + edges[1:]) - t[0]) * v
    radii = study["grains"]["size"].get("radii_m") or [study["grains"]["size"].get("radius_m")]
    d_mean = 2 * sum(r * f for r, f in zip(radii, study["grains"]["size"].get("mass_fractions", [1.0])))
    steps = _engine_steps(tb_dir / "log.liggghts")
    row: dict[str, Any] = {
        "case_id": case_dir.name, "slip": tb["slip"], "slip_angle_deg": tb["slip_angle_deg"],
        "travel_m": tb["travel_m"], "carriage_speed_ms": v, "bed_length_m": bed["length_m"],
        "grains": s.get("n_grains"), "dt_s": s["dt_s"], "steps": steps,
        "wall_s": s.get("wall_s"), "run_s": case.get("run_s"),
        "us_per_particle_step": (s["wall_s"] / (s["n_grains"] * steps) * 1e6) if steps and s.get("wall_s") else None,
        "steady": s["steady"], "window_blocks": s["window_blocks"],
        "steady_from_travel_m": (s["window_s"][0] - t[0]) * v,
        "drifting": [c for c, d in s["drift"].items() if d["drifts"]],
        "inertial_number": s["inertial_number"], "grain_to_grouser_ratio": d_mean / tb["geometry"]["grouser_height_m"],
        "grain_radius_m": min(radii), "grouser_height_m": tb["geometry"]["grouser_height_m"],
        "drawbar_pull_N": s["drawbar_pull_N"], "drawbar_pull_N_se": s["drawbar_pull_N_se"],
        "torque_Nm": s["torque_Nm"], "torque_Nm_se": s["torque_Nm_se"], "sinkage_m": s["sinkage_m"],
        "started_at": case.get("started_at"), "finished_at": case.get("finished_at"),
        "channels": {},
    }
    for c, d in s["drift"].items():
        means = np.array([drive[c].to_numpy()[block == b].mean() for b in range(n)])
        late, late_se = block_slope(centres_m[-BLOCK_TAIL:], means[-BLOCK_TAIL:])
        row["channels"][c] = {
            "window_drift_per_m": d["slope_per_s"] / v, "window_drift_se_per_m": d["slope_se_per_s"] / v,
            "first_block_z": d["first_block_z"], "drifts": d["drifts"],
            "late_drift_per_m": late, "late_drift_se_per_m": late_se,
            "block_means": [float(x) for x in means], "block_centres_travel_m": [float(x) for x in centres_m],
        }
    return row


def sweep_rows(out_dir: Path) -> list[dict[str, Any]]:
    """Every finished testbed point of a sweep directory (``regomech sweep --out DIR``)."""
    rows = []
    for case_dir in sorted((Path(out_dir) / "cases").iterdir()):
        if (case_dir / "testbed" / "steady.json").is_file():
            rows.append({"sweep": Path(out_dir).name, **point_row(case_dir)})
    return sorted(rows, key=lambda r: (r["sweep"], r["slip_angle_deg"], r["slip"]))


def print_runs(rows: list[dict[str, Any]]) -> None:
    """Cost and steadiness of each point, then each channel's drift per metre of travel."""
    print(C.table(rows, [
        ("sweep", "sweep", ""), ("slip", "i", ".3g"), ("slip_angle_deg", "beta", ".3g"),
        ("travel_m", "travel (m)", ".3g"), ("carriage_speed_ms", "v (m/s)", ".3g"), ("bed_length_m", "bed (m)", ".3g"),
        ("grains", "grains", "d"), ("steps", "steps", "d"), ("wall_s", "wall (s)", ".0f"),
        ("us_per_particle_step", "us/p-step", ".3g"), ("steady", "steady", ""),
        ("steady_from_travel_m", "window from (m)", ".3g"), ("inertial_number", "I", ".2g"),
        ("drawbar_pull_N", "DP (N)", ".3g"), ("torque_Nm", "T (N m)", ".3g"), ("sinkage_m", "sinkage (m)", ".3g"),
    ]))
    drift_rows = []
    for r in rows:
        for c, d in r["channels"].items():
            drift_rows.append({"sweep": r["sweep"], "slip": r["slip"], "slip_angle_deg": r["slip_angle_deg"], "channel": c, **d})
    print("\ndrift per metre of travel (channel units / m): over the steady test's window, and over the last half")
    print(C.table(drift_rows, [
        ("sweep", "sweep", ""), ("slip", "i", ".3g"), ("slip_angle_deg", "beta", ".3g"), ("channel", "channel", ""),
        ("window_drift_per_m", "window", ".3g"), ("window_drift_se_per_m", "se", ".2g"), ("first_block_z", "first z", ".2g"),
        ("drifts", "drifts", ""), ("late_drift_per_m", "last half", ".3g"), ("late_drift_se_per_m", "se", ".2g"),
    ]))


def scaled_costs(rows: list[dict[str, Any]], radii_m: tuple[float, ...] = (0.004, 0.003, 0.0025)) -> list[dict[str, Any]]:
    """Wall time of one point of the measured bed, travel and speed with other grains (radii r and
    1.25 r), at the points' median cost per particle-step: grains x (r0 / r)^3 and steps x r0 / r
    (the automatic step is Rayleigh-governed, proportional to r). An extrapolation, not a run."""
    out = []
    for travel, v in sorted({(r["travel_m"], r["carriage_speed_ms"]) for r in rows}):
        pts = [r for r in rows if (r["travel_m"], r["carriage_speed_ms"]) == (travel, v) and r["us_per_particle_step"]]
        if not pts:
            continue
        us = statistics.median(r["us_per_particle_step"] for r in pts)
        n0, steps0 = pts[0]["grains"], pts[0]["steps"]
        r0, h = pts[0]["grain_radius_m"], pts[0]["grouser_height_m"]
        for r in radii_m:
            k = r0 / r
            n, steps = int(n0 * k ** 3), int(steps0 * k)
            out.append({"travel_m": travel, "carriage_speed_ms": v, "grain_radius_m": r,
                        "grain_to_grouser_ratio": 2.25 * r / h, "grains": n, "steps": steps,
                        "us_per_particle_step": us, "predicted_wall_s": us * 1e-6 * n * steps})
    return out


def criterion_rates(n_runs: int = 400, seed: int = 14) -> list[dict[str, Any]]:
    """How often the package's drift test (regomech.analysis.steady_state, 10 blocks, at least 4,
    drift_t 2, three channels) calls a drive unsteady when it is stationary white noise after a
    start-up ramp over a fraction of the drive (false rejections), and how often it catches a
    channel that keeps drifting over the whole drive (power). No engine: 300 samples per drive,
    as a testbed drive writes."""
    import numpy as np
    import pandas as pd

    from regomech.analysis.steady_state import steady_state

    rng = np.random.default_rng(seed)
    chans = ["a", "b", "c"]
    t = np.arange(300) * 0.005
    out = []
    cases = [("stationary after a ramp", f, 0.0) for f in (0.0, 0.3, 0.4, 0.5, 0.6)]
    cases += [("steady half, then a drift of 1 block sd per block in one channel", 0.0, 1.0),
              ("steady half, then a drift of 0.5 block sd per block in one channel", 0.0, 0.5)]
    block_sd = 1.0 / math.sqrt(30.0)  # white noise of unit sd, 30 samples a block
    for label, frac, drift in cases:
        unsteady = 0
        named = 0
        for _ in range(n_runs):
            cols = {c: rng.normal(size=t.size) for c in chans}
            k = int(frac * t.size)
            for c in chans:
                cols[c][:k] += np.linspace(5.0, 0.0, k)
            if drift:
                late = t >= t[t.size // 2]
                cols["a"][late] += drift * block_sd * (t[late] - t[t.size // 2]) / (t[-1] / 10)
            s = steady_state(pd.DataFrame({"time_s": t, **cols}), 10, 4, 2.0, chans, chans)
            unsteady += not s["steady"]
            named += bool(s["drift"]["a"]["drifts"]) and not s["steady"]
        out.append({"case": label, "ramp_fraction": frac, "drift_block_sd_per_block": drift,
                    "unsteady_fraction": unsteady / n_runs, "drifting_channel_named_fraction": named / n_runs,
                    "runs": n_runs})
    return out


def main(argv: list[str] | None = None) -> int:
    parser = C.mode_from_argv(argv, __doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="only the chosen default: reference grains, 0.15 m travel, at --slip (results: testbed_cost_check)")
    parser.add_argument("--slip", type=float, default=None, help="slip of the measured cases (default: the study's, 0.2)")
    parser.add_argument("--runs", nargs="+", type=Path, default=None,
                        help="no engine run: analyse finished sweep directories (probes, the reference sweep)")
    parser.add_argument("--name", default="testbed_cost_runs", help="with --runs: results file name")
    parser.add_argument("--criterion", action="store_true",
                        help="no engine run: false-rejection rate and power of the steady-state drift test")
    args = parser.parse_args(argv)
    if args.criterion:
        crit = criterion_rates()
        print(C.table(crit, [("case", "drive", ""), ("ramp_fraction", "ramp (of drive)", ".2g"),
                             ("unsteady_fraction", "called unsteady", ".3f"),
                             ("drifting_channel_named_fraction", "drifting channel named", ".3f"), ("runs", "runs", "d")]))
        C.write_results("testbed_cost_criterion", {"mode": "criterion", "rates": crit}, "criterion")
        return 0
    if args.runs:
        m = C.machine()
        print(C.machine_line(m), flush=True)
        rows = [r for d in args.runs for r in sweep_rows(d)]
        print_runs(rows)
        scaled = scaled_costs(rows)
        print("\npredicted wall time of one point with other grains (same bed, travel, speed; median measured cost):")
        print(C.table(scaled, [("travel_m", "travel (m)", ".3g"), ("carriage_speed_ms", "v (m/s)", ".3g"),
                               ("grain_radius_m", "r (m)", ".4g"), ("grain_to_grouser_ratio", "d/h", ".2g"),
                               ("grains", "grains", "d"), ("steps", "steps", "d"),
                               ("us_per_particle_step", "us/p-step", ".3g"), ("predicted_wall_s", "wall (s)", ".0f")]))
        C.write_results(args.name, {"machine": m, "mode": "runs", "sweeps": [str(d.resolve()) for d in args.runs],
                                    "points": rows, "other_grain_sizes": scaled}, "runs")
        return 0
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
