"""Time scaling of the wheel dig: is spinning k times faster a safe DEM speed-up?

A slow lab test (0.3 rad/s) is expensive in DEM, so users spin faster. That is safe
while the soil stays quasi-static (inertial number I well below ~1e-3 to 1e-2). This step
runs the same dig on the same bed at each factor k of the spin rate (carriage speed and
output interval scaled with it, dig time divided by k, so every run turns through the
same angle) and reports how the steady torque and the sinkage per revolution change
relative to k = 1, with the inertial number of each run.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from regomech.experiments import wheel as wheel_step
from regomech.study.models import Study
from regomech.engine.liggghts import Engine, ProgressCallback
from regomech.util import save_figure_atomic, write_json_atomic


def scaled_study(study: Study, factor: float) -> Study:
    wc = study.wheel
    new_wheel = wc.model_copy(
        update={
            "spin_rate_rads": wc.spin_rate_rads * factor,
            "carriage_speed_ms": wc.carriage_speed_ms * factor,
            "dig_s": wc.dig_s / factor,
            "output_every_s": wc.output_every_s / factor,
            "render": False,
        }
    )
    return study.model_copy(update={"wheel": new_wheel})


def _dir(out_dir: Path, factor: float) -> Path:
    return Path(out_dir) / "time_scaling" / f"x{factor:g}".replace(".", "p")


def render(study: Study, out_dir: Path, ranks: int, bed_dir: Path) -> list[Path]:
    paths: list[Path] = []
    for k in study.time_scaling.factors:
        paths.extend(wheel_step.render(scaled_study(study, k), _dir(out_dir, k), ranks, bed_dir))
    return paths


def compare(runs: dict[float, dict[str, Any]], study: Study) -> dict[str, Any]:
    ref = runs[1.0]
    cfg = study.time_scaling
    rows = []
    for k, s in sorted(runs.items()):
        dt = s["steady_torque_mean_Nm"] / ref["steady_torque_mean_Nm"] - 1.0
        ds = s["sinkage_per_revolution_m"] / ref["sinkage_per_revolution_m"] - 1.0
        rows.append(
            {
                "factor": k,
                "spin_rate_rads": s["spin_rate_rads"],
                "inertial_number": s["inertial_number"],
                "steady_torque_mean_Nm": s["steady_torque_mean_Nm"],
                "steady_torque_std_Nm": s["steady_torque_std_Nm"],
                "sinkage_per_revolution_m": s["sinkage_per_revolution_m"],
                "final_sinkage_m": s["final_sinkage_m"],
                "torque_change": dt,
                "sinkage_per_revolution_change": ds,
                "safe": bool(abs(dt) <= cfg.torque_tolerance and abs(ds) <= cfg.sinkage_tolerance),
                "wall_s": s.get("wall_s"),
            }
        )
    return {
        "reference_spin_rate_rads": ref["spin_rate_rads"],
        "torque_tolerance": cfg.torque_tolerance,
        "sinkage_tolerance": cfg.sinkage_tolerance,
        "runs": rows,
        "note": "changes are relative to factor 1; 'safe' when both lie within the tolerances",
    }


def plot(comparison: dict[str, Any], path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = comparison["runs"]
    fig = Figure(figsize=(6.5, 4), tight_layout=True)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    k = [r["factor"] for r in rows]
    ax.plot(k, [100 * r["torque_change"] for r in rows], "o-", label="steady torque")
    ax.plot(k, [100 * r["sinkage_per_revolution_change"] for r in rows], "s-", label="sinkage per revolution")
    ax.axhline(0, color="0.5", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("spin-rate factor k")
    ax.set_ylabel("change from k = 1 (%)")
    for r in rows:
        ax.annotate(f"I={r['inertial_number']:.1e}", (r["factor"], 100 * r["torque_change"]), fontsize=7,
                    textcoords="offset points", xytext=(4, 4))
    ax.legend()
    ax.grid(alpha=0.3)
    save_figure_atomic(fig, path, dpi=120)
    return path


def run(study: Study, out_dir: Path, engine: Engine, progress: ProgressCallback | None, bed_dir: Path) -> dict[str, Any]:
    runs = {k: wheel_step.run(scaled_study(study, k), _dir(out_dir, k), engine, progress, bed_dir)
            for k in study.time_scaling.factors}
    comparison = compare(runs, study)
    base = Path(out_dir) / "time_scaling"
    write_json_atomic(base / "comparison.json", comparison)
    plot(comparison, base / "comparison.png")
    return comparison
