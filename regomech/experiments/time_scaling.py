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
*safe* when both lie within ``torque_tolerance`` (5 %) and ``sinkage_tolerance`` (10 %).

A dig is chaotic: two runs of the same physics part after a few contacts, so a change from k = 1
is partly noise. ``twins`` (default 1) more k = 1 runs on the same bed, with the spin rate
multiplied by ``1 + TWIN_PERTURBATION x j`` (a change no instrument sees, which is enough to part
the trajectories), measure that **noise floor**: their per-angle change from k = 1, computed as a
factor's is. The comparison is *resolved* when the floor lies within both tolerances; only then
can a factor be shown safe, and ``chosen_factor`` is the largest k such that it and every
smaller factor are safe (unresolved, or with no twin: 1, and ``largest_safe_factor`` says what a
comparison blind to the noise would have chosen). The steady torque and sinkage per revolution
of each run are reported too. ``per_angle.csv`` holds the bins, one ``run`` label per run.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from regomech.experiments import wheel as wheel_step
from regomech.study.models import Study
from regomech.engine.liggghts import Engine, ProgressCallback
from regomech.util import save_figure_atomic, write_json_atomic

#: relative spin-rate perturbation of twin j (j x this): far below any rig's rate accuracy
TWIN_PERTURBATION = 1e-6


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


def twin_study(study: Study, j: int) -> Study:
    """Twin j of the k = 1 run: the spin rate alone multiplied by 1 + j x TWIN_PERTURBATION."""
    wc = study.wheel
    new_wheel = wc.model_copy(update={"spin_rate_rads": wc.spin_rate_rads * (1.0 + j * TWIN_PERTURBATION),
                                      "render": False})
    return study.model_copy(update={"wheel": new_wheel})


def run_label(factor: float) -> str:
    return f"x{factor:g}".replace(".", "p")


def _runs(study: Study) -> dict[str, tuple[float, Study]]:
    """Every run of the step, in the order they run: label -> (factor, its study). k = 1 and its
    twins (factor 1) come first: without the noise floor no factor can be shown safe."""
    runs = {run_label(1.0): (1.0, scaled_study(study, 1.0))}
    for j in range(1, study.time_scaling.twins + 1):
        runs[f"twin{j}"] = (1.0, twin_study(study, j))
    runs.update({run_label(k): (float(k), scaled_study(study, k)) for k in study.time_scaling.factors if k != 1.0})
    return runs


def _dir(out_dir: Path, label: str) -> Path:
    return Path(out_dir) / "time_scaling" / label


def render(study: Study, out_dir: Path, ranks: int, bed_dir: Path) -> list[Path]:
    paths: list[Path] = []
    for label, (_, s) in _runs(study).items():
        paths.extend(wheel_step.render(s, _dir(out_dir, label), ranks, bed_dir))
    return paths


def per_angle(series: dict[str, pd.DataFrame], n_bins: int, factors: dict[str, float]) -> pd.DataFrame:
    """Mean torque and sinkage of each run's dig in ``n_bins`` equal wheel-angle bins, over the
    angle every run reached: one row per (run, bin), tidy. ``factors`` maps a run label to its
    spin-rate factor."""
    digs = {lab: ts[ts["phase"] == "dig"] for lab, ts in series.items()}
    start = max(float(d["wheel_angle_rad"].iloc[0]) for d in digs.values())
    end = min(float(d["wheel_angle_rad"].iloc[-1]) for d in digs.values())
    if not end > start:
        raise ValueError("time scaling: the runs share no wheel angle to compare over")
    edges = np.linspace(start, end, n_bins + 1)
    rows = []
    for lab, d in digs.items():
        b = np.clip(np.searchsorted(edges, d["wheel_angle_rad"].to_numpy(), side="right") - 1, 0, n_bins - 1)
        inside = ((d["wheel_angle_rad"] >= start) & (d["wheel_angle_rad"] <= end)).to_numpy()
        for i, grp in d[inside].groupby(b[inside]):
            rows.append({"run": lab, "factor": factors[lab], "bin": int(i),
                         "wheel_angle_rad": 0.5 * (edges[int(i)] + edges[int(i) + 1]),
                         "torque_Nm": float(grp["torque_Nm"].mean()), "sinkage_m": float(grp["sinkage_m"].mean()),
                         "samples": int(len(grp))})
    return pd.DataFrame(rows)


def angle_changes(bins: pd.DataFrame, reference: str = "x1") -> dict[str, dict[str, float]]:
    """Per run: mean |X_run - X_ref| over the angle bins / mean X_ref, for torque and sinkage."""
    ref = bins[bins["run"] == reference].set_index("bin")
    out = {}
    for lab, grp in bins.groupby("run"):
        g = grp.set_index("bin").reindex(ref.index)
        out[str(lab)] = {
            f"{c}_per_angle_change": float((g[col] - ref[col]).abs().mean() / abs(ref[col].mean()))
            for c, col in (("torque", "torque_Nm"), ("sinkage", "sinkage_m"))
        }
    return out


def noise_floor(changes: dict[str, dict[str, float]]) -> dict[str, float] | None:
    """Mean per-angle change of the twins from k = 1 (None without twins)."""
    twins = [v for lab, v in changes.items() if lab.startswith("twin")]
    if not twins:
        return None
    return {key: float(np.mean([t[key] for t in twins])) for key in twins[0]}


def compare(runs: dict[str, dict[str, Any]], study: Study, bins: pd.DataFrame) -> dict[str, Any]:
    """Each factor against k = 1, and against the twins' noise floor: per-angle changes (``bins``,
    :func:`per_angle`), safe or not, resolved or not, the chosen factor."""
    ref = runs["x1"]
    cfg = study.time_scaling
    changes = angle_changes(bins)
    floor = noise_floor(changes)
    resolved = floor is not None and (floor["torque_per_angle_change"] <= cfg.torque_tolerance
                                      and floor["sinkage_per_angle_change"] <= cfg.sinkage_tolerance)
    rows = []
    for lab, s in runs.items():
        if lab.startswith("twin"):
            continue
        k = float(s["factor"])
        dt = s["steady_torque_mean_Nm"] / ref["steady_torque_mean_Nm"] - 1.0
        ds = s["sinkage_per_revolution_m"] / ref["sinkage_per_revolution_m"] - 1.0
        ch = changes[lab]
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
    rows.sort(key=lambda r: r["factor"])
    largest_safe = 1.0
    for r in rows:
        if not r["safe"]:
            break
        largest_safe = r["factor"]
    twins = [{"run": lab, **changes[lab], "steady_torque_mean_Nm": s["steady_torque_mean_Nm"],
              "final_sinkage_m": s["final_sinkage_m"], "wall_s": s.get("wall_s")}
             for lab, s in runs.items() if lab.startswith("twin")]
    return {
        "reference_spin_rate_rads": ref["spin_rate_rads"],
        "torque_tolerance": cfg.torque_tolerance,
        "sinkage_tolerance": cfg.sinkage_tolerance,
        "angle_bins": cfg.angle_bins,
        "noise_floor": floor,
        "twins": twins,
        "resolved": bool(resolved),
        "largest_safe_factor": largest_safe,
        "chosen_factor": largest_safe if resolved else 1.0,
        "runs": rows,
        "note": ("changes are relative to factor 1, per wheel angle (mean |X_k - X_1| over the bins / mean X_1); "
                 "'safe' when torque and sinkage lie within their tolerances; noise_floor: the same change of "
                 f"k = 1 twins (spin rate x (1 + j x {TWIN_PERTURBATION:g})) from k = 1; resolved when the floor is "
                 "within both tolerances; chosen_factor: the largest k safe with every smaller k, if resolved, else 1"),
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
    floor = comparison.get("noise_floor")
    if floor:  # the twins' per-angle torque change: what a rerun of k = 1 moves by
        f = 100 * floor["torque_per_angle_change"]
        ax.axhspan(-f, f, color="0.85", zorder=0, label="k = 1 twins' per-angle torque change")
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
    for lab, g in bins.groupby("run", sort=False):
        twin = str(lab).startswith("twin")
        name = f"k = 1, {lab}" if twin else f"k = {g['factor'].iloc[0]:g}"
        fmt = "o--" if twin else "o-"
        ax_t.plot(np.degrees(g["wheel_angle_rad"]), g["torque_Nm"], fmt, ms=3, label=name)
        ax_s.plot(np.degrees(g["wheel_angle_rad"]), 1e3 * g["sinkage_m"], fmt, ms=3, label=name)
    ax_t.set_ylabel("torque (N m)")
    ax_s.set_ylabel("sinkage (mm)")
    ax_s.set_xlabel("wheel angle (deg)")
    ax_t.legend()
    for ax in (ax_t, ax_s):
        ax.grid(alpha=0.3)
    save_figure_atomic(fig, path, dpi=120)
    return path


#: per-run record of a finished run of the step: a killed step keeps its finished runs
RUN_DONE = "run_done.json"


def _finished(run_dir: Path, study: Study) -> dict[str, Any] | None:
    """The summary of a run of this step finished earlier for this very (scaled) study, else None."""
    try:
        rec = json.loads((run_dir / RUN_DONE).read_text())
    except (OSError, ValueError):
        return None
    return rec.get("summary") if rec.get("study_hash") == study.param_hash() else None


def run(study: Study, out_dir: Path, engine: Engine, progress: ProgressCallback | None, bed_dir: Path,
        *, plots: bool = True) -> dict[str, Any]:
    """Every run of the step, then the comparison. A run finished earlier for the same scaled study
    (its ``run_done.json``) is read back, not run again, so a killed comparison resumes.
    ``plots``: False for the loop's cached runs."""
    plan = _runs(study)
    runs = {}
    for label, (factor, s) in plan.items():
        run_dir = _dir(out_dir, label)
        summary = _finished(run_dir, s)
        if summary is None:
            summary = wheel_step.run(s, run_dir, engine, progress, bed_dir, plots=plots)
            write_json_atomic(run_dir / RUN_DONE, {"study_hash": s.param_hash(), "summary": summary})
        runs[label] = {**summary, "factor": factor}
    series = {lab: pd.read_csv(_dir(out_dir, lab) / "wheel" / "timeseries.csv") for lab in runs}
    bins = per_angle(series, study.time_scaling.angle_bins, {lab: f for lab, (f, _) in plan.items()})
    comparison = compare(runs, study, bins)
    base = Path(out_dir) / "time_scaling"
    bins.to_csv(base / "per_angle.csv", index=False, float_format="%.10g")
    write_json_atomic(base / "comparison.json", comparison)
    if plots:
        plot(comparison, base / "comparison.png")
        plot_per_angle(bins, base / "per_angle.png")
    return comparison
