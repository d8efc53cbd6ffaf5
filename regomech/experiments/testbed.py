"""Single-wheel testbed: prescribed slip and slip angle on a free vertical slide.

plan_testbed -> write_testbed_inputs -> Engine.run -> analyse, each a small step.

The wheel hangs on a vertical slide (no arm): a lone proxy atom of the slide's mass m
(``normal_load_N / g`` or ``effective_mass_kg``) integrates m z'' = F_z - W - c z', and
its z-velocity moves the wheel mesh (``move/mesh linear/variable``), so the wheel carries
the load W through the soil and sinkage is an outcome. The same mover drives the carriage
along +x at v once the wheel has settled; a second mover spins the wheel about its axle.

Geometry. ``slip_angle_deg`` beta yaws the wheel about +z (the STL is rotated before it
is loaded): heading h = (cos b, sin b, 0), axle a = (-sin b, cos b, 0). The wheel spins at
omega about +a, which rolls it toward +h. Forces are reported in the wheel frame:
drawbar pull DP = F.h (soil force on the wheel along the heading, positive forward),
side force = F.a, normal load = F_z, torque = the motor's torque about +a (minus the soil
torque about the axle: positive when driving, negative when braked).

Slip. i = 1 - v_x / (omega r), v_x = v cos(beta) the carriage speed along the heading and
r the radius named by ``testbed.slip_radius`` (rim by default). The spin rate for the
commanded slip is omega = v cos(beta) / (r (1 - i)). steady.json records the slip measured
on both radii: v from the travel of the mesh's reference point, omega from the final mesh's
rotation against the initial one (the engine's own mesh, not the command).

Free spin (``drive`` "towed" or "torque"). A second proxy atom of mass I / L^2 carries the
spin: its x-velocity is L omega (lever L = SPIN_LEVER_M), pushed by ``fix addforce`` with
(T_drive + T_soil) / L, so I domega/dt = T_drive + T_soil about the axle (T_soil: the soil's
torque about +a through the centre; T_drive 0 when towed). The spin mover reads omega from it
and starts at the free-rolling rate; the slip is measured (steady.json: ``slip_steady``).

Protocol. The slide settles with carriage and spin off, in chunks, until the chunk-mean
vertical force is within ``load_tolerance`` of W and the slide is at rest (chunk-mean and
current speed below ``rest_speed_ms``); each chunk's figures are printed and kept in
steady.json. Only then does the spin start, about the centre as it is then, with the
carriage. A settle that never converges is run through to the end, its outputs written,
and then raised as an EngineError.

Steady state (``steady.json``): regomech.analysis.steady_state's drift test on block means over the
drive, cut into ``n_blocks`` equal blocks (equal travel); drawbar pull, torque and sinkage (and
the spin rate when it is free) must not drift. Means carry a block-averaging standard error.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from regomech.study.models import Study
from regomech.experiments.decks import common_context
from regomech.engine.liggghts import Engine, ProgressCallback, RunResult
from regomech.errors import ConfigError, EngineError
from regomech.experiments.fill import RESTART_NAME, link_bed_restart, load_bed
from regomech.io import read_fix_print
from regomech.io.bindump import COLUMNS_SUFFIX
from regomech.experiments.meshes import build_wheel_stl, mesh_cache_dir
from regomech.experiments.mesh_checks import check_mesh, load_user_stl
from regomech.engine.markers import MARKERS
from regomech.engine.render import RenderedDeck, render_template
from regomech.analysis.steady_state import steady_state
from regomech.util import save_figure_atomic, write_json_atomic, write_text_atomic
from regomech.experiments.testbed_geometry import (
    stl_points,
    heading_axle,
    slip_from,
    spin_rate_for_slip,
    write_yawed_stl,
)


STEP_DIR = "testbed"
TIMESERIES_RAW = "testbed_raw.txt"
TIMESERIES_COLUMNS = ["step", "Fx", "Fy", "Fz", "Tx", "Ty", "Tz", "cx", "cy", "cz", "vz", "w_spin", "drive"]
DUMP_NAME = "testbed_final.dump"
FINAL_STL = "testbed_final_*.stl"
WHEEL_STL = "wheel.stl"
MOVIE_DUMP = {"binary": "movie/testbed.bin", "text": "movie/testbed.dump"}
MOVIE_COLUMNS = ("id", "type", "x", "y", "z", "vx", "vy", "vz", "radius")
#: Channels of the steady-state table, in the order of the slip-curve columns.
CHANNELS = ("drawbar_pull_N", "side_force_N", "normal_load_N", "torque_Nm", "sinkage_m")
#: Channels whose drift decides whether a window is steady.
DRIFT_CHANNELS = ("drawbar_pull_N", "torque_Nm", "sinkage_m")
#: With a free spin (towed, torque) the spin rate is a channel too, and must not drift.
SPIN_CHANNEL = "spin_rate_rads"
#: Lever L of the free spin's proxy atom: its x-velocity is L omega, so it moves by L x (wheel
#: angle): 0.1 mm per radian keeps it inside any bed over hundreds of turns.
SPIN_LEVER_M = 1e-4


@dataclass(frozen=True)
class TestbedPlan:
    """Everything the analysis needs to know about how the deck was set up."""

    __test__ = False

    deck: RenderedDeck
    wheel_stl: Path
    centre0: tuple[float, float, float]
    rim_radius_m: float
    outer_radius_m: float
    width_m: float
    slip_radius_m: float
    slip_angle_rad: float
    spin_omega_rads: float  # commanded (drive = "slip"), or the free spin's start (free rolling)
    spin_free: bool
    drive_torque_Nm: float  # 0 unless drive = "torque"
    inertia_kgm2: float | None  # the free spin's moment of inertia about the axle
    load_N: float
    mass_kg: float
    settle_chunk_steps: int
    drive_steps: int
    print_every: int
    dt_s: float


def testbed_mesh(study: Study, mesh_dir: Path | None = None) -> tuple[Path, float, float, float]:
    """The unyawed wheel STL (generated and cached, or the user's), its rim radius, outer
    radius and width. A user STL's rim radius is taken as its outer radius."""
    tb = study.testbed
    grain_r = min(g.min_radius_m() for g in study.layer_grains())
    if tb.stl_file is not None:
        path = load_user_stl(Path(tb.stl_file), grain_r)
    else:
        path = build_wheel_stl(tb.geometry, mesh_dir or mesh_cache_dir())  # never inside the installed package
    report = check_mesh(path, grain_r)
    lo, hi = np.asarray(report.bbox_min), np.asarray(report.bbox_max)
    outer = 0.5 * float(max(hi[0] - lo[0], hi[2] - lo[2]))
    rim = tb.geometry.radius_m if tb.stl_file is None else outer
    return path, rim, outer, float(hi[1] - lo[1])


# ---------------------------------------------------------------- plan
def plan_testbed(study: Study, bed: dict[str, Any], ranks: int, mesh_dir: Path | None = None) -> TestbedPlan:
    """Place the wheel near the -x end just above the bed and render the deck; check the
    travel fits before the far wall and the wheel fits in the box."""
    tb = study.testbed
    stl, rim, outer, width = testbed_mesh(study, mesh_dir)
    ctx = common_context(study, ranks, "testbed")
    box = ctx["box"]
    grains = study.layer_grains()
    rmax = max(g.max_radius_m() for g in grains)
    rmin = min(g.min_radius_m() for g in grains)
    d_mean = 2.0 * grains[-1].mean_radius_m()
    g = study.gravity_ms2
    beta = math.radians(tb.slip_angle_deg)
    ex, ey = tb.footprint_half_extents_m(outer, width)
    margin = tb.wall_margin_diameters * 2.0 * rmax
    x0 = box.xlo + ex + margin
    x_end = x0 + tb.travel_m
    if x_end + ex + margin > box.xhi + 1e-12:
        raise ConfigError(
            f"testbed.travel_m = {tb.travel_m:.4g} m does not fit in bed.length_m = {box.xhi - box.xlo:.4g} m with a "
            f"wheel half-length of {ex:.4g} m and testbed.wall_margin_diameters = {tb.wall_margin_diameters:g} "
            f"({margin:.4g} m): bed.length_m must be >= {2 * (ex + margin) + tb.travel_m:.4g} m"
        )
    if 2.0 * (ey + margin) > box.yhi - box.ylo + 1e-12:
        raise ConfigError(
            f"bed.width_m = {box.yhi - box.ylo:.4g} m is too narrow for the testbed wheel "
            f"(half-width {ey:.4g} m + margin {margin:.4g} m each side): it must be >= {2 * (ey + margin):.4g} m"
        )
    surface = float(bed["surface_height_m"])
    zc0 = surface + rmax + tb.start_gap_m + outer
    proxy_d = 2.0 * rmin
    need_top = zc0 + outer + 4.0 * rmax
    if need_top > box.ztop:
        raise ConfigError(
            f"bed.box_height_m: the testbed wheel (outer radius {outer:.4g} m) above a bed surface at {surface:.4g} m "
            f"needs a domain at least {need_top:.4g} m high; it is {box.ztop:.4g} m"
        )
    r_slip = rim if tb.slip_radius == "rim" else outer
    # a free spin (towed, torque) starts at the free-rolling rate
    omega = spin_rate_for_slip(0.0 if tb.spin_free else tb.slip, tb.carriage_speed_ms, beta, r_slip)
    inertia = tb.inertia_kgm2(g, rim) if tb.spin_free else None
    torque = float(tb.drive_torque_Nm or 0.0)
    dt = float(ctx["dt_s"])  # the step the deck runs at (decks.common_context)
    print_every = max(1, int(round(tb.output_every_s / dt)))
    chunk = max(1, int(round(tb.settle_chunk_s / dt / print_every))) * print_every
    drive_steps = max(1, int(round(tb.drive_s / dt)))
    load = tb.load_N(g)
    mass = tb.mass_kg(g)
    damping = tb.settle_damping_Nsm if tb.settle_damping_Nsm is not None else 2.0 * mass * math.sqrt(g / d_mean)
    _, axle = heading_axle(beta)
    mat = ctx["mat"]
    ctx.update(
        {
            "bed_restart": RESTART_NAME,
            "soil_types": list(range(1, mat.n_types)),
            "wall_type": mat.wall_type,
            "wheel_stl": WHEEL_STL,
            "centre0": [x0, 0.0, zc0],
            "slip_angle_deg": tb.slip_angle_deg,
            "axle": [float(axle[0]), float(axle[1]), 0.0],
            "load_N": load,
            "carriage_speed_ms": tb.carriage_speed_ms,
            "spin_omega_rads": omega,
            "proxy_xyz": [x0, box.ylo + 2 * proxy_d, box.ztop - 2 * proxy_d],
            "proxy_diameter_m": proxy_d,
            "proxy_density_kgm3": mass / (math.pi / 6.0 * proxy_d**3),
            "spin_free": tb.spin_free,
            "spin_lever_m": SPIN_LEVER_M,
            "drive_torque_Nm": torque,
            "spin_proxy_xyz": [0.5 * (box.xlo + box.xhi), box.ylo + 2 * proxy_d, box.ztop - 2 * proxy_d],
            "spin_proxy_density_kgm3": (inertia or 0.0) / SPIN_LEVER_M**2 / (math.pi / 6.0 * proxy_d**3),
            "settle_damping_Nsm": damping,
            "drive_damping_Nsm": tb.drive_damping_Nsm,
            "load_tolerance": tb.load_tolerance,
            "rest_speed_ms": tb.rest_speed_ms,
            "settle_chunk_steps": chunk,
            "settle_min_chunks": max(1, int(math.ceil(tb.settle_min_s / (chunk * dt) - 1e-9))),
            "settle_max_chunks": max(1, int(math.ceil(tb.settle_max_s / (chunk * dt) - 1e-9))),
            "print_every": print_every,
            "timeseries_file": TIMESERIES_RAW,
            "timeseries_columns": TIMESERIES_COLUMNS,
            "drive_steps": drive_steps,
            "dump_file": DUMP_NAME,
            "final_stl": FINAL_STL,
            # a multiple of the time-series interval, so every frame has its time-series row
            "dump_every": (max(1, int(round(study.output.dump_every_s / dt / print_every))) * print_every
                           if study.output.dump_every_s > 0 else 0),
            "movie_dump": MOVIE_DUMP[study.output.dump_format],
            "movie_columns": list(MOVIE_COLUMNS),
            "movie_stl": "movie/wheel_*.stl",
        }
    )
    deck = render_template("testbed.in.j2", ctx, deck_name="testbed.in")
    return TestbedPlan(
        deck=deck, wheel_stl=stl, centre0=(x0, 0.0, zc0), rim_radius_m=rim, outer_radius_m=outer, width_m=width,
        slip_radius_m=r_slip, slip_angle_rad=beta, spin_omega_rads=omega, spin_free=tb.spin_free,
        drive_torque_Nm=torque, inertia_kgm2=inertia, load_N=load, mass_kg=mass,
        settle_chunk_steps=chunk, drive_steps=drive_steps, print_every=print_every, dt_s=dt,
    )


def write_testbed_inputs(plan: TestbedPlan, study: Study, run_dir: Path, bed_dir: Path) -> Path:
    """Deck, yawed wheel STL and a link to the bed restart in ``run_dir``."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "movie").mkdir(exist_ok=True)
    if study.output.dump_every_s > 0 and study.output.dump_format == "binary":
        write_text_atomic(run_dir / (MOVIE_DUMP["binary"] + COLUMNS_SUFFIX), " ".join(MOVIE_COLUMNS) + "\n")
    write_yawed_stl(plan.wheel_stl, run_dir / WHEEL_STL, plan.slip_angle_rad)
    link_bed_restart(run_dir, bed_dir)
    write_json_atomic(run_dir / "study.json", study.model_dump(mode="json"))
    return plan.deck.write(run_dir)


def render(study: Study, out_dir: Path, ranks: int, bed_dir: Path) -> list[Path]:
    """Write the testbed deck without running (the bed's nominal height if no fill yet)."""
    try:
        bed = load_bed(bed_dir)
    except EngineError:
        bed = {"surface_height_m": study.bed.fill_height_m}
    plan = plan_testbed(study, bed, ranks)
    return [write_testbed_inputs(plan, study, Path(out_dir) / STEP_DIR, bed_dir)]


# ---------------------------------------------------------------- screen markers
def parse_screen(screen: Path) -> dict[str, Any]:
    """The deck's markers: start step, settle chunks, settled/failed line, drive start, end."""
    out: dict[str, Any] = {"settle_chunks": [], "settled": None, "settle_failed": None}

    def numbers(pairs: dict[str, str]) -> dict[str, float]:
        return {k: float(v) for k, v in pairs.items()}

    lines = screen.read_text(errors="replace").splitlines()
    if start := MARKERS["testbed_start"].find_all(lines):
        out["start_step"] = int(start[0]["step"])
        out["grains_start"] = int(start[0]["grains"])
    out["settle_chunks"] = [numbers(p) for p in MARKERS["slide_settle"].find_all(lines)]
    for key, name in (("settled", "slide_settled"), ("settle_failed", "slide_settle_failed"),
                      ("drive_start", "drive_start"), ("done", "testbed_done")):
        if found := MARKERS[name].find_all(lines):
            out[key] = numbers(found[-1])
    if "start_step" not in out:
        raise EngineError(f"{screen}: no TESTBED_START line; the deck did not start")
    if "drive_start" not in out:
        raise EngineError(f"{screen}: no DRIVE_START line; the deck stopped before driving")
    return out


# ---------------------------------------------------------------- analysis
def testbed_timeseries(raw: pd.DataFrame, plan: TestbedPlan, drive_step: int) -> pd.DataFrame:
    """Tidy time series in the wheel frame, SI and unit-suffixed, one row per output step."""
    # a step printed twice is a run boundary: the first print is the end of the run, the
    # second the next run's setup step, whose mesh stress totals are doubled
    df = raw.drop_duplicates("step", keep="first").sort_values("step").reset_index(drop=True)
    df = df[df["step"] > 0].reset_index(drop=True)  # the run 0 setup row
    dt = plan.dt_s
    t = df["step"].to_numpy() * dt
    h, a = heading_axle(plan.slip_angle_rad)
    F = df[["Fx", "Fy", "Fz"]].to_numpy()
    T = df[["Tx", "Ty", "Tz"]].to_numpy()
    touching = np.linalg.norm(F, axis=1) > 0.0
    cz = df["cz"].to_numpy()
    sink = np.zeros_like(cz)
    if touching.any():
        first = int(np.argmax(touching))
        sink[first:] = cz[first] - cz[first:]
    driving = df["step"].to_numpy() > drive_step
    cx = df["cx"].to_numpy()
    x_drive = float(np.interp(drive_step * dt, t, cx)) if len(t) else 0.0
    wspin = df["w_spin"].to_numpy()
    angle = np.concatenate([[0.0], np.cumsum(0.5 * (wspin[1:] + wspin[:-1]) * np.diff(t))]) if len(t) else t
    vx = np.gradient(cx, t) if len(t) > 1 else np.zeros_like(cx)
    with np.errstate(divide="ignore", invalid="ignore"):
        slip = np.where(wspin > 0, 1.0 - vx * math.cos(plan.slip_angle_rad) / (wspin * plan.slip_radius_m), np.nan)
    return pd.DataFrame(
        {
            "time_s": t,
            "step": df["step"].astype("int64"),
            "phase": np.where(driving, "drive", "settle"),
            "travel_m": np.where(driving, cx - x_drive, 0.0),
            "slip": slip,
            "drawbar_pull_N": F @ h,
            "side_force_N": F @ a,
            "normal_load_N": F[:, 2],
            "torque_Nm": -(T @ a),
            "sinkage_m": sink,
            "centre_x_m": cx,
            "centre_y_m": df["cy"].to_numpy(),
            "centre_z_m": cz,
            "slide_velocity_ms": df["vz"].to_numpy(),
            "spin_rate_rads": wspin,
            "wheel_angle_rad": angle,
            "force_x_N": F[:, 0],
            "force_y_N": F[:, 1],
            "force_z_N": F[:, 2],
            "in_contact": touching,
        }
    )


def measured_spin_angle(initial_stl: Path, final_stl: Path, centre0: np.ndarray, centre1: np.ndarray,
                        axle: np.ndarray, commanded_rad: float) -> tuple[float, float]:
    """Rotation of the final mesh about the axle against the initial one (same vertex order),
    unwrapped near the commanded angle; and the rms residual of the fit (m)."""
    p0 = stl_points(initial_stl) - centre0
    p1 = stl_points(final_stl) - centre1
    if p0.shape != p1.shape:
        return float("nan"), float("nan")
    # components in the plane normal to the axle
    e1 = np.cross(axle, [0.0, 0.0, 1.0])
    e1 = e1 / np.linalg.norm(e1) if np.linalg.norm(e1) > 0 else np.array([1.0, 0.0, 0.0])
    e2 = np.cross(axle, e1)
    z0 = (p0 @ e1) + 1j * (p0 @ e2)
    z1 = (p1 @ e1) + 1j * (p1 @ e2)
    w = np.abs(z0) > 1e-9
    rot = np.sum(z1[w] * np.conj(z0[w]))
    phi = float(np.angle(rot))
    resid = float(np.sqrt(np.mean(np.abs(z1[w] - np.exp(1j * phi) * z0[w]) ** 2)))
    turns = round((commanded_rad - phi) / (2 * math.pi))
    return phi + 2 * math.pi * turns, resid


def summarise(ts: pd.DataFrame, study: Study, plan: TestbedPlan, markers: dict[str, Any],
              run_dir: Path, wall_s: float | None) -> dict[str, Any]:
    """steady.json: the steady window and its statistics, slip measured, coefficients."""
    from regomech.experiments.wheel import inertial_number

    tb = study.testbed
    drive = ts[ts["phase"] == "drive"].reset_index(drop=True)
    if len(drive) < 2 * tb.n_blocks:
        raise EngineError(f"the testbed drive wrote {len(drive)} rows; at least {2 * tb.n_blocks} are needed "
                          f"(testbed.output_every_s too coarse for testbed.travel_m / carriage_speed_ms)")
    extra = (SPIN_CHANNEL,) if plan.spin_free else ()
    steady = steady_state(drive, tb.n_blocks, tb.min_steady_blocks, tb.drift_t, CHANNELS + extra, DRIFT_CHANNELS + extra)
    # measured slip: the mesh's travel and its own rotation over the drive
    drive_start = markers["drive_start"]
    done = markers.get("done") or {}
    t_drive = plan.drive_steps * plan.dt_s
    h, a = heading_axle(plan.slip_angle_rad)
    v_meas = (float(done.get("cx", drive["centre_x_m"].iloc[-1])) - float(drive_start["cx"])) / t_drive
    # the angle to unwrap the mesh's rotation near: commanded, or the free spin's integrated rate
    commanded_angle = float(drive["wheel_angle_rad"].iloc[-1]) if plan.spin_free else plan.spin_omega_rads * t_drive
    finals = sorted(run_dir.glob(FINAL_STL))
    angle, resid = float("nan"), float("nan")
    if finals:
        c0 = np.zeros(3)  # the run's wheel.stl is centred at the origin (the deck moves it to centre0)
        c1 = np.array([done.get("cx", np.nan), done.get("cy", np.nan), done.get("cz", np.nan)])
        angle, resid = measured_spin_angle(run_dir / WHEEL_STL, finals[-1], c0, c1, a, commanded_angle)
    omega_meas = angle / t_drive if np.isfinite(angle) else float("nan")
    W = plan.load_N
    ch = steady["channels"]
    dp, T = ch["drawbar_pull_N"]["mean"], ch["torque_Nm"]["mean"]
    v_head = v_meas * math.cos(plan.slip_angle_rad)
    power_in = T * omega_meas
    eff = dp * v_head / power_in if np.isfinite(power_in) and power_in > 0 and dp > 0 else None
    spin = free_spin_figures(ch, v_meas, plan) if plan.spin_free else {}
    settle = markers.get("settled") or markers.get("settle_failed") or {}
    settled_ok = markers.get("settled") is not None
    g = study.gravity_ms2
    grains = study.layer_grains()
    summary: dict[str, Any] = {
        **steady,
        "drive": tb.drive,
        "slip_commanded": None if plan.spin_free else tb.slip,
        **spin,
        "slip_angle_deg": tb.slip_angle_deg,
        "slip_radius": tb.slip_radius,
        "slip_radius_m": plan.slip_radius_m,
        "rim_radius_m": plan.rim_radius_m,
        "grouser_tip_radius_m": plan.outer_radius_m,
        "wheel_width_m": plan.width_m,
        "slip_measured": slip_from(v_meas, omega_meas, plan.slip_angle_rad, plan.slip_radius_m),
        "slip_measured_rim": slip_from(v_meas, omega_meas, plan.slip_angle_rad, plan.rim_radius_m),
        "slip_measured_grouser_tip": slip_from(v_meas, omega_meas, plan.slip_angle_rad, plan.outer_radius_m),
        "carriage_speed_measured_ms": v_meas,
        "spin_rate_commanded_rads": None if plan.spin_free else plan.spin_omega_rads,
        "spin_rate_measured_rads": omega_meas,
        "spin_fit_residual_m": resid,
        "load_N": W,
        "slide_mass_kg": plan.mass_kg,
        "drawbar_pull_coefficient": dp / W,
        "drawbar_pull_coefficient_se": ch["drawbar_pull_N"]["se"] / W,
        "torque_coefficient": T / (W * plan.slip_radius_m),
        "torque_coefficient_se": ch["torque_Nm"]["se"] / (W * plan.slip_radius_m),
        "tractive_efficiency": eff,
        "tractive_efficiency_note": "DP v cos(beta) / (T omega); null unless both DP and T omega are positive",
        "settled": settled_ok,
        "settle": {
            "time_s": float(settle.get("step", 0.0)) * plan.dt_s,
            "normal_load_mean_N": settle.get("fz_mean"),
            "load_rel_error": settle.get("rel_err"),
            "slide_speed_mean_ms": settle.get("v_mean"),
            "slide_speed_ms": settle.get("v_now"),
            "tolerance": tb.load_tolerance,
            "chunks": markers["settle_chunks"],
        },
        "drive_start_time_s": float(drive_start.get("step", 0.0)) * plan.dt_s,
        "static_sinkage_m": (float(ts.loc[ts["phase"] == "settle", "sinkage_m"].iloc[-1])
                             if (ts["phase"] == "settle").any() else float(drive["sinkage_m"].iloc[0])),
        "travel_m": float(drive["travel_m"].iloc[-1]),
        "inertial_number": inertial_number(
            spin.get("spin_rate_rads", plan.spin_omega_rads), plan.outer_radius_m, plan.width_m, plan.mass_kg, g,
            max(ch["sinkage_m"]["mean"], 0.0), 2 * grains[-1].mean_radius_m(), grains[-1].density_kgm3,
        ),
        "dt_s": plan.dt_s,
        "gravity_ms2": g,
        "n_rows": int(len(ts)),
    }
    for c in CHANNELS:  # flat figures for collect
        summary[c] = ch[c]["mean"]
        summary[c + "_se"] = ch[c]["se"]
    if wall_s is not None:
        summary["wall_s"] = wall_s
    return summary


def free_spin_figures(ch: dict[str, Any], v_meas: float, plan: TestbedPlan) -> dict[str, Any]:
    """Figures of a free spin (towed, torque) for steady.json: the steady spin rate and the slip
    it gives, i = 1 - v cos(beta) / (omega r), with se (1 - i) se_omega / omega by propagation."""
    w, w_se = ch[SPIN_CHANNEL]["mean"], ch[SPIN_CHANNEL]["se"]
    slip = slip_from(v_meas, w, plan.slip_angle_rad, plan.slip_radius_m)
    return {
        "drive_torque_Nm": plan.drive_torque_Nm,
        "wheel_inertia_kgm2": plan.inertia_kgm2,
        "spin_rate_start_rads": plan.spin_omega_rads,
        "spin_rate_rads": w,
        "spin_rate_rads_se": w_se,
        "slip_steady": slip,
        "slip_steady_se": abs((1.0 - slip) * w_se / w) if w else float("nan"),
        "slip_steady_rim": slip_from(v_meas, w, plan.slip_angle_rad, plan.rim_radius_m),
        "slip_steady_grouser_tip": slip_from(v_meas, w, plan.slip_angle_rad, plan.outer_radius_m),
        "torque_balance_Nm": ch["torque_Nm"]["mean"] - plan.drive_torque_Nm,
        "torque_balance_note": "steady mean of torque_Nm (minus the soil torque about the axle) less the drive "
                               "torque: zero within its se when the spin is in equilibrium",
    }


def plot_testbed(ts: pd.DataFrame, steady: dict[str, Any], path: Path) -> Path:
    """Drawbar pull, side force, torque, normal load and sinkage against travel; steady window shaded."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 8), tight_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(4, 1, sharex=True)
    drive = ts[ts["phase"] == "drive"]
    t0, t1 = steady["window_s"]
    x = drive["travel_m"] * 1000
    panels = [
        (("drawbar_pull_N", "side_force_N"), "force (N)"),
        (("normal_load_N",), "normal load (N)"),
        (("torque_Nm",), "torque (N m)"),
        (("sinkage_m",), "sinkage (m)"),
    ]
    for ax, (cols, label) in zip(axes, panels):
        for c in cols:
            ax.plot(x, drive[c], lw=0.8, label=c)
            ax.axhline(steady["channels"][c]["mean"], ls="--", lw=0.8, color="0.3")
        win = drive[(drive["time_s"] >= t0) & (drive["time_s"] <= t1)]
        if len(win):
            ax.axvspan(float(win["travel_m"].iloc[0]) * 1000, float(win["travel_m"].iloc[-1]) * 1000, color="C2", alpha=0.12)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if len(cols) > 1:
            ax.legend(fontsize=8)
    axes[-1].set_xlabel("travel (mm)")
    state = "steady" if steady["steady"] else "NOT steady"
    what = (f"slip {steady['slip_commanded']:g}" if steady["slip_commanded"] is not None else
            f"{steady['drive']} (T {steady['drive_torque_Nm']:g} N m), slip {steady['slip_steady']:.3g}")
    axes[0].set_title(f"{what}, beta {steady['slip_angle_deg']:g} deg ({state} window shaded)", fontsize=9)
    save_figure_atomic(fig, path, dpi=110)
    return path


def render_png(run_dir: Path, path: Path) -> Path:
    """Off-screen pyvista picture of the wheel in its rut (the wheel module's renderer)."""
    from regomech.experiments.wheel import render_scene

    return render_scene(run_dir / DUMP_NAME, sorted(run_dir.glob(FINAL_STL)), run_dir / WHEEL_STL, path,
                        azimuth=30, elevation=25, opacity=0.6)


def analyse(study: Study, plan: TestbedPlan, run_dir: Path, bed: dict[str, Any], wall_s: float | None,
            *, plots: bool = True) -> dict[str, Any]:
    """Time series, steady.json and plots from a finished run; raise after writing them if
    the slide never settled or grains were lost."""
    markers = parse_screen(run_dir / "screen.txt")
    raw = read_fix_print(run_dir / TIMESERIES_RAW, expect=TIMESERIES_COLUMNS)
    drive_step = int(markers["drive_start"]["step"])
    ts = testbed_timeseries(raw, plan, drive_step)
    summary = summarise(ts, study, plan, markers, run_dir, wall_s)
    n_end = (markers.get("done") or {}).get("grains")
    lost = int(bed.get("n_spheres", bed["n_grains"])) - int(n_end) if n_end is not None else None
    summary["n_grains"] = int(bed["n_grains"])
    summary["lost_grains"] = lost
    write_text_atomic(run_dir / "timeseries.csv", ts.to_csv(index=False, float_format="%.10g"))
    if plots:
        plot_testbed(ts, summary, run_dir / "testbed.png")
    if study.testbed.render and plots:
        try:
            render_png(run_dir, run_dir / "render.png")
        except Exception as err:  # a picture, not a result: keep the run
            summary["render_error"] = f"{type(err).__name__}: {err}"
            warnings.warn(f"render.png not written: {err}", stacklevel=2)
    write_json_atomic(run_dir / "steady.json", summary)
    if not summary["settled"]:
        s = summary["settle"]
        raise EngineError(
            f"the testbed slide did not settle within testbed.settle_max_s = {study.testbed.settle_max_s:g} s: "
            f"vertical force {s['normal_load_mean_N']} N against a load of {plan.load_N:.4g} N "
            f"(relative error {s['load_rel_error']}, tolerance {study.testbed.load_tolerance}), slide speed "
            f"{s['slide_speed_ms']} m/s (rest below {study.testbed.rest_speed_ms}); outputs in {run_dir}",
            run_dir=str(run_dir),
        )
    if lost:
        raise EngineError(f"the testbed run lost {lost} grains", run_dir=str(run_dir))
    if plan.spin_free and (markers.get("done") or {}).get("spin_proxy") != 1.0:
        raise EngineError("the testbed's spin proxy atom left the box: the wheel spun out (turned more than "
                          f"{0.5 * (study.bed.length_m) / SPIN_LEVER_M:.0f} rad); lower testbed.drive_torque_Nm",
                          run_dir=str(run_dir))
    return summary


def run(study: Study, out_dir: Path, engine: Engine, progress: ProgressCallback | None, bed_dir: Path,
        *, plots: bool = True) -> dict[str, Any]:
    """Settle the wheel under its load on the bed in ``bed_dir``, then drive it at the set slip
    (``plots``: False for the loop's cached runs)."""
    bed = load_bed(bed_dir)
    run_dir = Path(out_dir) / STEP_DIR
    plan = plan_testbed(study, bed, engine.ranks)
    deck = write_testbed_inputs(plan, study, run_dir, bed_dir)
    tb = study.testbed
    settle_steps = int(round(tb.settle_max_s / plan.dt_s))
    result: RunResult = engine.run(
        deck,
        total_steps=settle_steps + plan.drive_steps,
        progress=progress,
        inputs={"study": study.model_dump(mode="json"), "step": STEP_DIR, "bed_dir": str(bed_dir)},
    )
    return analyse(study, plan, run_dir, bed, result.wall_s, plots=plots)


