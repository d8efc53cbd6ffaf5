"""Wheel dig on a pivoting arm: the Knuth et al. (2012) single-wheel rig in DEM.

plan_wheel -> write_wheel_inputs -> Engine.run -> analyse_wheel, each a small step.

The arm pivots freely in the x-z plane about a pivot at the wheel-centre height, a
distance L behind the wheel (toward -x). Superposed ``move/mesh`` fixes keep the
wheel centre exactly on the arm circle: (carriage) -> arm ``rotate/variable`` about
the pivot -> spin ``rotate/variable`` about the wheel centre. The arm angle follows
the moment balance about the pivot:

    I_arm theta'' = T_c + [(c - p) x F]_y + m g (c_x - p_x) - damping

with T_c the soil torque about the wheel centre, F the soil force on the wheel and
I_arm = m L^2 (the effective mass at the wheel). Sinkage is an outcome of that
balance, never prescribed.

Arm models: ``dynamic`` (default) integrates this equation with a proxy atom of mass
m whose x-velocity is L theta' (the rig's real inertia, verified on 1 and 2 ranks);
``quasi_static`` sets theta' = gain x net moment (clamped), which reaches the same
equilibrium without inertia and is useful for very slow rigs.
"""
from __future__ import annotations

import math
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from regomech.analysis.steady_state import block_se
from regomech.study.models import Study
from regomech.experiments.decks import common_context
from regomech.engine.liggghts import Engine, ProgressCallback, RunResult
from regomech.errors import ConfigError, EngineError
from regomech.experiments.fill import RESTART_NAME, link_bed_restart, load_bed
from regomech.io import read_dump, read_fix_print
from regomech.io.bindump import COLUMNS_SUFFIX
from regomech.experiments.meshes import build_wheel_stl, check_mesh, load_user_stl, mesh_cache_dir
from regomech.analysis.contact import inertial_number as shear_inertial_number
from regomech.study.timestep import record_and_check_overlap
from regomech.engine.markers import MARKERS
from regomech.engine.render import RenderedDeck, render_template
from regomech.util import save_figure_atomic, write_json_atomic, write_text_atomic

TIMESERIES_RAW = "wheel_raw.txt"
TIMESERIES_COLUMNS = ["step", "Fx", "Fy", "Fz", "Tx", "Ty", "Tz", "cx", "cz", "px", "w_arm", "w_spin", "r_arm"]
DUMP_NAME = "wheel_final.dump"
FINAL_STL = "wheel_final_*.stl"  # LIGGGHTS puts the step in place of *
#: Time-series particle dump (``output.dump_every_s > 0``) by ``output.dump_format``; a name
#: ending in .bin makes LIGGGHTS write binary. Read either with regomech.io.read_dump.
MOVIE_DUMP = {"binary": "movie/wheel_dig.bin", "text": "movie/wheel_dig.dump"}
MOVIE_COLUMNS = ("id", "type", "x", "y", "z", "vx", "vy", "vz", "radius")


@dataclass(frozen=True)
class WheelPlan:
    deck: RenderedDeck
    wheel_stl: Path
    centre0: tuple[float, float]
    pivot0: tuple[float, float]
    outer_radius_m: float
    settle_steps: int
    dig_steps: int
    print_every: int
    dt_s: float


def wheel_mesh(study: Study, mesh_dir: Path | None = None) -> tuple[Path, float, float]:
    """The wheel STL (generated and cached, or the user's), its outer radius and width."""
    wc = study.wheel
    grain_r = min(g.min_radius_m() for g in study.layer_grains())
    if wc.stl_file is not None:
        path = load_user_stl(Path(wc.stl_file), grain_r)
    else:
        path = build_wheel_stl(wc.geometry, mesh_dir or mesh_cache_dir())
    report = check_mesh(path, grain_r)
    lo, hi = np.asarray(report.bbox_min), np.asarray(report.bbox_max)
    outer = 0.5 * max(hi[0] - lo[0], hi[2] - lo[2])
    width = float(hi[1] - lo[1])
    return path, float(outer), width


def plan_wheel(study: Study, bed: dict[str, Any], ranks: int, mesh_dir: Path | None = None) -> WheelPlan:
    """Place the wheel just above the bed and render the dig deck; check the box fits it."""
    wc = study.wheel
    stl, outer, width = wheel_mesh(study, mesh_dir)
    ctx = common_context(study, ranks, "wheel")
    box = ctx["box"]
    rmax = max(g.max_radius_m() for g in study.layer_grains())
    rmin = min(g.min_radius_m() for g in study.layer_grains())
    surface = float(bed["surface_height_m"])
    zc0 = surface + rmax + wc.start_gap_m + outer
    need_top = zc0 + outer + 4 * rmax
    if need_top > box.ztop:
        raise ConfigError(
            f"bed.box_height_m: the wheel (outer radius {outer:.4g} m) above a bed surface at {surface:.4g} m "
            f"needs a domain at least {need_top:.4g} m high; it is {box.ztop:.4g} m"
        )
    half_len = 0.5 * (box.xhi - box.xlo)
    if outer + 4 * rmax > half_len:
        raise ConfigError(
            f"bed.length_m = {box.xhi - box.xlo:.4g} m is too short for a wheel of outer diameter "
            f"{2 * outer:.4g} m: it must exceed {2 * (outer + 4 * rmax):.4g} m"
        )
    if width + 4 * rmax > box.yhi - box.ylo:
        raise ConfigError(
            f"bed.width_m = {box.yhi - box.ylo:.4g} m is too narrow for a wheel {width:.4g} m wide: "
            f"it must exceed {width + 4 * rmax:.4g} m"
        )
    dt = study.dt_s("wheel")
    print_every = max(1, int(round(wc.output_every_s / dt)))
    settle_steps = int(round(wc.settle_s / dt))
    dig_steps = max(1, int(round(wc.dig_s / dt)))
    pivot0 = (-wc.arm_length_m, zc0)
    proxy_d = 2.0 * rmin
    mat = ctx["mat"]
    ctx.update(
        {
            "bed_restart": RESTART_NAME,
            "soil_types": list(range(1, mat.n_types)),
            "wall_type": mat.wall_type,
            "centre0": (0.0, zc0),
            "pivot0": pivot0,
            "arm_length_m": wc.arm_length_m,
            "effective_mass_kg": wc.effective_mass_kg,
            "carriage_speed_ms": float(wc.carriage_speed_ms),
            "arm_model": wc.arm_model,
            "arm_damping_Nsm": wc.arm_damping_Nsm,
            "quasi_static_gain_radsNm": wc.quasi_static_gain_radsNm,
            "max_arm_rate_rads": wc.max_arm_rate_rads,
            "spin_omega_rads": wc.spin_direction * wc.spin_rate_rads,
            "proxy_xyz": [0.0, box.ylo + 2 * proxy_d, box.ztop - 2 * proxy_d],
            "proxy_diameter_m": proxy_d,
            "proxy_density_kgm3": wc.effective_mass_kg / (math.pi / 6.0 * proxy_d**3),
            "wheel_stl": "wheel.stl",
            "print_every": print_every,
            "timeseries_file": TIMESERIES_RAW,
            "timeseries_columns": TIMESERIES_COLUMNS,
            "settle_steps": settle_steps,
            "dig_steps": dig_steps,
            "dump_file": DUMP_NAME,
            "final_stl": FINAL_STL,
            "dump_every": int(round(study.output.dump_every_s / dt)) if study.output.dump_every_s > 0 else 0,
            "movie_dump": MOVIE_DUMP[study.output.dump_format],
            "movie_columns": list(MOVIE_COLUMNS),
            "movie_stl": "movie/wheel_*.stl",
        }
    )
    deck = render_template("wheel_dig.in.j2", ctx, deck_name="wheel.in")
    return WheelPlan(
        deck, stl, (0.0, zc0), pivot0, outer, settle_steps, dig_steps, print_every, dt
    )


def write_wheel_inputs(plan: WheelPlan, study: Study, run_dir: Path, bed_dir: Path) -> Path:
    """Deck, wheel STL and a link to the bed restart in ``run_dir``."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "movie").mkdir(exist_ok=True)
    if study.output.dump_every_s > 0 and study.output.dump_format == "binary":
        # a binary dump carries no column names: say them beside it, for read_dump
        write_text_atomic(
            run_dir / (MOVIE_DUMP["binary"] + COLUMNS_SUFFIX), " ".join(MOVIE_COLUMNS) + "\n"
        )
    shutil.copyfile(plan.wheel_stl, run_dir / "wheel.stl")
    link_bed_restart(run_dir, bed_dir)
    write_json_atomic(run_dir / "study.json", study.model_dump(mode="json"))
    return plan.deck.write(run_dir)


def render(study: Study, out_dir: Path, ranks: int, bed_dir: Path) -> list[Path]:
    """Write the wheel deck without running; needs the bed surface, so the fill must exist
    (without it the bed's nominal fill height is used)."""
    try:
        bed = load_bed(bed_dir)
    except EngineError:
        bed = {"surface_height_m": study.bed.fill_height_m}
    plan = plan_wheel(study, bed, ranks)
    return [write_wheel_inputs(plan, study, Path(out_dir) / "wheel", bed_dir)]


# ---------------------------------------------------------------- analysis
def wheel_timeseries(raw: pd.DataFrame, plan_like: dict[str, Any]) -> pd.DataFrame:
    """Tidy time series from the deck's raw print: SI, unit-suffixed, one row per output step."""
    dt = plan_like["dt_s"]
    start = plan_like["start_step"]
    settle_end = start + plan_like["settle_steps"]
    spin_dir = plan_like["spin_direction"]
    pz = plan_like["pivot_z_m"]
    # mesh stress totals are doubled on each run's setup step: drop those rows
    df = raw[(raw["step"] != start) & (raw["step"] != settle_end)].copy()
    df = df.drop_duplicates("step").sort_values("step").reset_index(drop=True)
    t = (df["step"].to_numpy() - start) * dt
    fmag = np.sqrt(df["Fx"] ** 2 + df["Fy"] ** 2 + df["Fz"] ** 2).to_numpy()
    touching = fmag > 0.0
    first = int(np.argmax(touching)) if touching.any() else None
    cz = df["cz"].to_numpy()
    sink = np.zeros_like(cz)
    if first is not None:
        sink[first:] = cz[first] - cz[first:]
    wspin = df["w_spin"].to_numpy()
    wheel_angle = np.concatenate([[0.0], np.cumsum(0.5 * (wspin[1:] + wspin[:-1]) * np.diff(t))]) if len(t) else t
    arm_angle = np.arctan2(-(cz - pz), (df["cx"] - df["px"]).to_numpy())
    out = pd.DataFrame(
        {
            "time_s": t,
            "step": df["step"].astype("int64"),
            "phase": np.where(df["step"].to_numpy() <= settle_end, "settle", "dig"),
            "wheel_angle_rad": wheel_angle,
            "arm_angle_rad": arm_angle,
            "sinkage_m": sink,
            "centre_x_m": df["cx"],
            "centre_z_m": cz,
            "pivot_x_m": df["px"],
            "arm_radius_m": df["r_arm"],
            "torque_Nm": -spin_dir * df["Ty"],
            "soil_torque_y_Nm": df["Ty"],
            "force_x_N": df["Fx"],
            "force_y_N": df["Fy"],
            "force_z_N": df["Fz"],
            "arm_rate_rads": df["w_arm"],
            "spin_rate_rads": wspin,
            "in_contact": touching,
        }
    )
    return out


def inertial_number(
    spin_rate_rads: float, outer_radius_m: float, width_m: float, mass_kg: float, g: float,
    sinkage_m: float, d_mean_m: float, rho_p: float,
) -> float:
    """Wheel inertial number, an estimate: I = gamma_dot d / sqrt(p / rho_p) with the shear
    rate gamma_dot = omega R / (10 d) (a shear band ten grains thick under the rim) and the
    pressure p = m g / (width x contact length), contact length sqrt(2 R z) (z >= d)."""
    z = max(sinkage_m, d_mean_m)
    contact = math.sqrt(2.0 * outer_radius_m * z)
    p = mass_kg * g / (width_m * contact)
    gamma = spin_rate_rads * outer_radius_m / (10.0 * d_mean_m)
    return float(shear_inertial_number(gamma, d_mean_m, rho_p, p))


#: blocks of the steady window behind the torque's standard error (samples are autocorrelated)
SE_BLOCKS = 8


def summarise(ts: pd.DataFrame, study: Study, plan: WheelPlan, width_m: float, wall_s: float | None) -> dict[str, Any]:
    wc = study.wheel
    dig = ts[ts["phase"] == "dig"]
    if dig.empty:
        raise EngineError("the wheel dig wrote no time-series rows for its spinning phase")
    t0, t1 = float(dig["time_s"].iloc[0]), float(dig["time_s"].iloc[-1])
    t_win = t1 - wc.steady_window_fraction * (t1 - t0)
    win = dig[dig["time_s"] >= t_win]
    revs = (win["wheel_angle_rad"] / (2 * math.pi)).to_numpy()
    sink = win["sinkage_m"].to_numpy()
    if len(win) >= 3 and np.ptp(revs) > 0:
        slope = float(np.polyfit(revs, sink, 1)[0])
    else:
        slope = float("nan")
    settle = ts[ts["phase"] == "settle"]
    g = study.gravity_ms2
    d_mean = 2 * study.layer_grains()[0].mean_radius_m()
    rho_p = study.layer_grains()[0].density_kgm3
    final_sink = float(ts["sinkage_m"].iloc[-1])
    r_err = np.abs(ts["arm_radius_m"].to_numpy() / wc.arm_length_m - 1.0)
    summary: dict[str, Any] = {
        "steady_window_s": [t_win, t1],
        "steady_torque_mean_Nm": float(win["torque_Nm"].mean()),
        "steady_torque_std_Nm": float(win["torque_Nm"].std(ddof=1)) if len(win) > 1 else float("nan"),
        "steady_torque_se_Nm": block_se(win["torque_Nm"].to_numpy(), SE_BLOCKS),
        "steady_force_z_mean_N": float(win["force_z_N"].mean()),
        "final_sinkage_m": final_sink,
        "sinkage_at_spin_start_m": float(settle["sinkage_m"].iloc[-1]) if len(settle) else 0.0,
        "sinkage_per_revolution_m": slope,
        "revolutions": float(dig["wheel_angle_rad"].iloc[-1] - dig["wheel_angle_rad"].iloc[0]) / (2 * math.pi),
        "weight_N": wc.effective_mass_kg * g,
        "inertial_number": inertial_number(
            wc.spin_rate_rads, plan.outer_radius_m, width_m, wc.effective_mass_kg, g, final_sink, d_mean, rho_p
        ),
        "arm_radius_max_rel_error": float(r_err.max()),
        "dig_s": wc.dig_s,
        "spin_rate_rads": wc.spin_rate_rads,
        "gravity_ms2": g,
        "arm_model": wc.arm_model,
        "dt_s": plan.dt_s,
        "outer_radius_m": plan.outer_radius_m,
        "wheel_width_m": width_m,
        "n_rows": int(len(ts)),
    }
    if wall_s is not None:
        summary["wall_s"] = wall_s
    return summary


def wall_influence(bed_dir: Path, run_dir: Path, study: Study) -> dict[str, Any]:
    """How far grains next to each wall moved during the dig (from the bed's and the dig's
    final dumps, matched by id). Displacements far below a grain diameter near the walls,
    against centimetres under the wheel, show the walls do not drive the result."""
    from regomech.experiments.decks import bed_box
    from regomech.experiments.fill import DUMP_NAME as BED_DUMP

    before = read_dump(Path(bed_dir) / BED_DUMP)
    before = before[before["step"] == before["step"].max()].set_index("id")
    after = read_dump(run_dir / DUMP_NAME)
    after = after[after["step"] == after["step"].max()].set_index("id")
    common = before.index.intersection(after.index)
    b, a = before.loc[common], after.loc[common]
    disp = np.sqrt(((a[["x_m", "y_m", "z_m"]] - b[["x_m", "y_m", "z_m"]]) ** 2).sum(axis=1))
    box = bed_box(study)
    d = 2 * max(g.max_radius_m() for g in study.layer_grains())
    bands = {
        "x_min": b["x_m"] < box.xlo + 2 * d,
        "x_max": b["x_m"] > box.xhi - 2 * d,
        "y_min": b["y_m"] < box.ylo + 2 * d,
        "y_max": b["y_m"] > box.yhi - 2 * d,
        "floor": b["z_m"] < 2 * d,
    }
    out: dict[str, Any] = {"band_width_m": 2 * d, "grain_diameter_m": d}
    for name, mask in bands.items():
        sel = disp[mask]
        out[f"{name}_p95_displacement_m"] = float(sel.quantile(0.95)) if len(sel) else float("nan")
    out["all_p95_displacement_m"] = float(disp.quantile(0.95))
    out["max_displacement_m"] = float(disp.max())
    return out


def plot_torque_sinkage(ts: pd.DataFrame, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 5.5), tight_layout=True)
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ax1.plot(ts["time_s"], ts["torque_Nm"], lw=0.8)
    ax1.set_ylabel("torque (N m)")
    ax1.grid(alpha=0.3)
    ax2.plot(ts["time_s"], ts["sinkage_m"] * 1000, lw=1.0, color="C1")
    ax2.set_ylabel("sinkage (mm)")
    ax2.set_xlabel("time (s)")
    ax2.grid(alpha=0.3)
    dig = ts[ts["phase"] == "dig"]
    if len(dig):
        for ax in (ax1, ax2):
            ax.axvline(float(dig["time_s"].iloc[0]), color="0.5", ls="--", lw=0.8)
        ax1.text(float(dig["time_s"].iloc[0]), ax1.get_ylim()[1], " spin starts", va="top", fontsize=8, color="0.4")
    save_figure_atomic(fig, path, dpi=120)
    return path


#: wheel/angle_bins.csv: torque and sinkage per eighth of a revolution
ANGLE_BINS_PER_REVOLUTION = 8


def angle_bins(ts: pd.DataFrame, bins_per_revolution: int = 4) -> pd.DataFrame:
    """Torque and sinkage of the dig phase averaged in wheel-angle bins (revolutions since the spin
    start): a dig in place has no steady state, so runs at other rates or gravities compare per
    angle. One row per bin: ``revolution_from``, ``revolution_to``, ``torque_mean_Nm``,
    ``sinkage_mean_m``, ``samples``."""
    if bins_per_revolution < 1:
        raise ValueError(f"bins_per_revolution = {bins_per_revolution} is out of range: 1 or more")
    dig = ts[ts["phase"] == "dig"]
    cols = ["revolution_from", "revolution_to", "torque_mean_Nm", "sinkage_mean_m", "samples"]
    if dig.empty:
        return pd.DataFrame(columns=cols)
    rev = (dig["wheel_angle_rad"] - float(dig["wheel_angle_rad"].iloc[0])).to_numpy() / (2 * math.pi)
    b = np.floor(rev * bins_per_revolution + 1e-9).astype(int)
    g = pd.DataFrame({"b": b, "t": dig["torque_Nm"].to_numpy(), "s": dig["sinkage_m"].to_numpy()}).groupby("b")
    n = g.size()
    return pd.DataFrame({"revolution_from": n.index / bins_per_revolution,
                         "revolution_to": np.minimum((n.index + 1) / bins_per_revolution, float(rev.max())),
                         "torque_mean_Nm": g["t"].mean().to_numpy(), "sinkage_mean_m": g["s"].mean().to_numpy(),
                         "samples": n.to_numpy()}).reset_index(drop=True)


def plot_against_angle(series: Mapping[str, pd.DataFrame], path: Path, bins_per_revolution: int = 72) -> Path:
    """Torque and sinkage against wheel angle (revolutions since the spin start), one line per
    labelled run: digs at different spin rates or gravities overlay. Each line is the mean in
    ``bins_per_revolution`` angle bins (5 deg by default), the raw samples faint behind it."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 5.5), tight_layout=True)
    FigureCanvasAgg(fig)
    ax_t, ax_s = fig.subplots(2, 1, sharex=True)
    for i, (label, ts) in enumerate(series.items()):
        dig = ts[ts["phase"] == "dig"]
        if dig.empty:
            continue
        rev = (dig["wheel_angle_rad"] - float(dig["wheel_angle_rad"].iloc[0])).to_numpy() / (2 * math.pi)
        g = angle_bins(ts, bins_per_revolution)
        centre = g["revolution_from"].to_numpy() + 0.5 / bins_per_revolution
        colour = f"C{i % 10}"
        ax_t.plot(rev, dig["torque_Nm"], lw=0.4, alpha=0.25, color=colour)
        ax_t.plot(centre, g["torque_mean_Nm"], lw=1.4, color=colour, label=label)
        ax_s.plot(centre, 1e3 * g["sinkage_mean_m"], lw=1.4, color=colour, label=label)
    ax_t.set_ylabel("torque (N m)")
    ax_s.set_ylabel("sinkage (mm)")
    ax_s.set_xlabel("wheel angle since the spin start (revolutions)")
    for ax in (ax_t, ax_s):
        ax.grid(alpha=0.3)
    ax_t.legend(fontsize=8)
    save_figure_atomic(fig, path, dpi=120)
    return path


def render_png(run_dir: Path, path: Path) -> Path:
    """Off-screen pyvista picture: the wheel in its trench, grains coloured by speed."""
    return render_scene(run_dir / DUMP_NAME, sorted(run_dir.glob(FINAL_STL)), run_dir / "wheel.stl", path,
                        azimuth=25, elevation=20, opacity=0.55)


def render_scene(dump: Path, final_stls: list[Path], fallback_stl: Path, path: Path, *,
                 azimuth: float, elevation: float, opacity: float) -> Path:
    """Grains of the dump's last frame as spheres coloured by speed, and the last wheel STL
    (else ``fallback_stl``), seen from the side; the dig's and the testbed's render."""
    import pyvista as pv

    atoms = read_dump(dump)
    atoms = atoms[atoms["step"] == atoms["step"].max()]
    cloud = pv.PolyData(atoms[["x_m", "y_m", "z_m"]].to_numpy())
    cloud["speed_ms"] = np.sqrt(atoms["vx_ms"] ** 2 + atoms["vy_ms"] ** 2 + atoms["vz_ms"] ** 2).to_numpy()
    cloud["diameter"] = 2 * atoms["radius_m"].to_numpy()
    glyphs = cloud.glyph(geom=pv.Sphere(radius=0.5, theta_resolution=8, phi_resolution=8), scale="diameter", orient=False)
    plotter = pv.Plotter(off_screen=True, window_size=[1200, 800])
    plotter.add_mesh(glyphs, scalars="speed_ms", cmap="viridis", scalar_bar_args={"title": "grain speed (m/s)"})
    wheel = pv.read(str(final_stls[-1] if final_stls else fallback_stl))
    plotter.add_mesh(wheel, color="silver", opacity=opacity, smooth_shading=False)
    plotter.camera_position = "xz"
    plotter.camera.azimuth = azimuth
    plotter.camera.elevation = elevation
    plotter.reset_camera()  # type: ignore[call-arg]  # pyvista's decorator hides the signature
    plotter.screenshot(str(path))
    plotter.close()
    return path


def run(
    study: Study, out_dir: Path, engine: Engine, progress: ProgressCallback | None, bed_dir: Path,
    *, plots: bool = True,
) -> dict[str, Any]:
    """Dig the wheel into the bed in ``bed_dir``; write timeseries.csv, summary.json and (unless
    ``plots`` is False: the loop's cached runs) the plots."""
    bed = load_bed(bed_dir)
    run_dir = Path(out_dir) / "wheel"
    plan = plan_wheel(study, bed, engine.ranks)
    _, _, width = wheel_mesh(study)
    deck = write_wheel_inputs(plan, study, run_dir, bed_dir)
    result: RunResult = engine.run(
        deck,
        total_steps=plan.settle_steps + plan.dig_steps,
        progress=progress,
        inputs={"study": study.model_dump(mode="json"), "step": "wheel", "bed_dir": str(bed_dir)},
    )
    return analyse(study, plan, run_dir, bed, width, result.wall_s, bed_dir, plots=plots)


def _start_step(screen: Path) -> int:
    found = MARKERS["wheel_start"].first(screen)
    if found is None:
        raise EngineError(f"{screen}: no WHEEL_START line; the deck did not start")
    return int(found["step"])


def _grains_at_end(screen: Path) -> int | None:
    found = MARKERS["wheel_done"].first(screen)
    return int(found["grains"]) if found is not None else None


def analyse(
    study: Study,
    plan: WheelPlan,
    run_dir: Path,
    bed: dict[str, Any],
    width_m: float,
    wall_s: float | None,
    bed_dir: Path | None = None,
    *,
    plots: bool = True,
) -> dict[str, Any]:
    start = _start_step(run_dir / "screen.txt")
    raw = read_fix_print(run_dir / TIMESERIES_RAW, expect=TIMESERIES_COLUMNS)
    ts = wheel_timeseries(
        raw,
        {
            "dt_s": plan.dt_s,
            "start_step": start,
            "settle_steps": plan.settle_steps,
            "spin_direction": study.wheel.spin_direction,
            "pivot_z_m": plan.pivot0[1],
        },
    )
    n_end = _grains_at_end(run_dir / "screen.txt")
    lost = int(bed.get("n_spheres", bed["n_grains"])) - n_end if n_end is not None else None
    summary = summarise(ts, study, plan, width_m, wall_s)
    summary["n_grains"] = int(bed["n_grains"])
    summary["lost_grains"] = lost
    final = read_dump(run_dir / DUMP_NAME)
    final = final[final["step"] == final["step"].max()]
    summary["overlap"] = record_and_check_overlap(
        study, "wheel", final, run_dir, max_types=len(study.bed.layers) or 1
    )
    if bed_dir is not None:
        summary["wall_influence"] = wall_influence(bed_dir, run_dir, study)
    write_text_atomic(run_dir / "timeseries.csv", ts.to_csv(index=False, float_format="%.10g"))
    if plots:
        plot_torque_sinkage(ts, run_dir / "torque_sinkage.png")
        plot_against_angle({study.name: ts}, run_dir / "torque_sinkage_angle.png")
    write_text_atomic(run_dir / "angle_bins.csv", angle_bins(ts, ANGLE_BINS_PER_REVOLUTION).to_csv(index=False, float_format="%.8g"))
    if study.wheel.render and plots:
        try:
            render_png(run_dir, run_dir / "render.png")
        except Exception as err:  # rendering is a picture, not a result: keep the run
            summary["render_error"] = f"{type(err).__name__}: {err}"
            warnings.warn(f"render.png not written: {err}", stacklevel=2)
    write_json_atomic(run_dir / "summary.json", summary)
    if lost:
        raise EngineError(f"the wheel dig lost {lost} grains", run_dir=str(run_dir))
    return summary
