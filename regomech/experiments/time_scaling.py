"""Time scaling of the wheel dig: is spinning k times faster a safe DEM speed-up?

A slow lab test (0.3 rad/s) is expensive in DEM, so users spin faster. That is safe
while the soil stays quasi-static (inertial number I well below ~1e-3 to 1e-2). This step
runs the same dig on the same bed at each factor k of the spin rate (carriage speed and
output interval scaled with it, dig time divided by k, so every run turns through the
same angle) and reports how torque and sinkage change relative to k = 1, with the inertial
number of each run.

Runs at different rates are compared **per wheel angle**, so they overlay: the dig of each run
is cut into ``angle_bins`` equal bins of wheel angle over the angle every run reached, and each
bin holds the mean torque and sinkage. A factor's torque change is the mean over the bins of
``|T_k - T_1|`` over the mean of ``T_1`` (sinkage likewise, over the mean sinkage of k = 1); it is
*safe* when both lie within ``torque_tolerance`` (5 %) and ``sinkage_tolerance`` (10 %). The
chosen factor is the largest k such that it and every smaller factor are safe. The steady torque
and sinkage per revolution of each run are reported too. ``per_angle.csv`` holds the bins.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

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


def per_angle(series: dict[float, pd.DataFrame], n_bins: int) -> pd.DataFrame:
    """Mean torque and sinkage of each run's dig in ``n_bins`` equal wheel-angle bins, over the
    angle every run reached: one row per (factor, bin), tidy."""
    digs = {k: ts[ts["phase"] == "dig"] for k, ts in series.items()}
    start = max(float(d["wheel_angle_rad"].iloc[0]) for d in digs.values())
    end = min(float(d["wheel_angle_rad"].iloc[-1]) for d in digs.values())
    if not end > start:
        raise ValueError("time scaling: the runs share no wheel angle to compare over")
    edges = np.linspace(start, end, n_bins + 1)
    rows = []
    for k, d in sorted(digs.items()):
        b = np.clip(np.searchsorted(edges, d["wheel_angle_rad"].to_numpy(), side="right") - 1, 0, n_bins - 1)
        inside = (d["wheel_angle_rad"] >= start) & (d["wheel_angle_rad"] <= end)
        g = d[inside.to_numpy()].groupby(b[inside.to_numpy()])
        for i, grp in g:
            rows.append({"factor": k, "bin": int(i), "wheel_angle_rad": 0.5 * (edges[int(i)] + edges[int(i) + 1]),
                         "torque_Nm": float(grp["torque_Nm"].mean()), "sinkage_m": float(grp["sinkage_m"].mean()),
                         "samples": int(len(grp))})
    return pd.DataFrame(rows)


def angle_changes(bins: pd.DataFrame) -> dict[float, dict[str, float]]:
    """Per factor: mean |X_k - X_1| over the angle bins / mean X_1, for torque and sinkage."""
    ref = bins[bins["factor"] == 1.0].set_index("bin")
    out = {}
    for k, grp in bins.groupby("factor"):
        g = grp.set_index("bin").reindex(ref.index)
        out[float(k)] = {
            f"{c}_per_angle_change": float((g[col] - ref[col]).abs().mean() / abs(ref[col].mean()))
            for c, col in (("torque", "torque_Nm"), ("sinkage", "sinkage_m"))
        }
    return out


def compare(runs: dict[float, dict[str, Any]], study: Study, bins: pd.DataFrame) -> dict[str, Any]:
    """Each factor against k = 1: per-angle changes (``bins``, :func:`per_angle`), safe or not, the chosen factor."""
    ref = runs[1.0]
    cfg = study.time_scaling
    changes = angle_changes(bins)
    rows = []
    for k, s in sorted(runs.items()):
        dt = s["steady_torque_mean_Nm"] / ref["steady_torque_mean_Nm"] - 1.0
        ds = s["sinkage_per_revolution_m"] / ref["sinkage_per_revolution_m"] - 1.0
        ch = changes[k]
        safe = ch["torque_per_angle_change"] <= cfg.torque_tolerance and ch["sinkage_per_angle_change"] <= cfg.sinkage_tolerance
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
                **ch,
                "safe": bool(safe),
                "wall_s": s.get("wall_s"),
            }
        )
    chosen = 1.0
    for r in rows:
        if not r["safe"]:
            break
        chosen = r["factor"]
    return {
        "reference_spin_rate_rads": ref["spin_rate_rads"],
        "torque_tolerance": cfg.torque_tolerance,
        "sinkage_tolerance": cfg.sinkage_tolerance,
        "angle_bins": cfg.angle_bins,
        "chosen_factor": chosen,
        "runs": rows,
        "note": ("changes are relative to factor 1, per wheel angle (mean |X_k - X_1| over the bins / mean X_1); "
                 "'safe' when torque and sinkage lie within their tolerances; chosen_factor: the largest k that "
                 "is safe with every smaller k"),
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


def plot_per_angle(bins: pd.DataFrame, path: Path) -> Path:
    """Torque and sinkage against wheel angle, one line per factor: runs at any rate overlay."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 5.5), tight_layout=True)
    FigureCanvasAgg(fig)
    ax_t, ax_s = fig.subplots(2, 1, sharex=True)
    for k, g in bins.groupby("factor"):
        ax_t.plot(np.degrees(g["wheel_angle_rad"]), g["torque_Nm"], "o-", ms=3, label=f"k = {k:g}")
        ax_s.plot(np.degrees(g["wheel_angle_rad"]), 1e3 * g["sinkage_m"], "o-", ms=3, label=f"k = {k:g}")
    ax_t.set_ylabel("torque (N m)")
    ax_s.set_ylabel("sinkage (mm)")
    ax_s.set_xlabel("wheel angle (deg)")
    ax_t.legend()
    for ax in (ax_t, ax_s):
        ax.grid(alpha=0.3)
    save_figure_atomic(fig, path, dpi=120)
    return path


def run(study: Study, out_dir: Path, engine: Engine, progress: ProgressCallback | None, bed_dir: Path) -> dict[str, Any]:
    runs = {k: wheel_step.run(scaled_study(study, k), _dir(out_dir, k), engine, progress, bed_dir)
            for k in study.time_scaling.factors}
    series = {k: pd.read_csv(_dir(out_dir, k) / "wheel" / "timeseries.csv") for k in runs}
    bins = per_angle(series, study.time_scaling.angle_bins)
    comparison = compare(runs, study, bins)
    base = Path(out_dir) / "time_scaling"
    bins.to_csv(base / "per_angle.csv", index=False, float_format="%.10g")
    write_json_atomic(base / "comparison.json", comparison)
    plot(comparison, base / "comparison.png")
    plot_per_angle(bins, base / "per_angle.png")
    return comparison
