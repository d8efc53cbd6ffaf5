"""Servo-controlled triaxial cell: grain parameters in, Mohr-Coulomb strength out.

A DEM "geotechnical triaxial strength cell" in the sense of Knuth et al. (2012, J.
Terramechanics 49): for each confining pressure sigma3 of ``study.triaxial`` a prism of
the study's grains is poured into a box of six planar mesh walls, consolidated
isotropically to sigma3, then sheared at a constant axial strain rate while the four
lateral walls keep sigma3. The curves of all tests go to ``mohr_coulomb`` for c and phi.

The specimen is poured in its own cell (the fill's bed is not used): one soil atom type
from ``study.grains`` / ``study.contact`` (bed layers are ignored) and one wall type. With
``triaxial.specimen = "core"`` (cylinder cell only) it is instead a cylinder of grains cut out of
the study's filled bed, positions kept (:mod:`regomech.experiments.triaxial_core`).

``triaxial.cell = "cylinder"`` replaces the four lateral walls by the servo staves of a
polygonal cylinder (``triaxial_cylinder.in.j2``, law and measurements in
:mod:`regomech.experiments.triaxial_cylinder`); the platens, phases and checks are the cube's,
plus the cylinder's worst radial-stress band and out-of-roundness tolerance.

The servo law, its constants and its checks are in :mod:`regomech.experiments.triaxial_servo`.

Walls are frictionless (sliding and rolling friction 0 against grains, whatever
``contact.wall_friction`` says; that value is for the bed box and the wheel): wall
tractions are then principal stresses, and platen friction would restrain the sample's
ends and raise the measured peak strength (end restraint, barrelling).
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from regomech.study.models import Study
from regomech.study.soil import ClumpShape
from regomech.experiments.decks import common_context
from regomech.engine.liggghts import Engine, ProgressCallback
from regomech.errors import ConfigError, EngineError, ParseError
from regomech.experiments.fill import _grain_count, _templates_for_layer
from regomech.io.avetime import read_fix_print
from regomech.io.dump import read_dump
from regomech.experiments.materials import processor_grid, seed_primes
from regomech.experiments.meshes import write_rectangle_stl
from regomech.study.timestep import record_and_check_overlap
from regomech.analysis.mohr_coulomb import (
    extract_states,
    fit_states,
    plot_mohr_circles,
    plot_stress_strain,
    strength_summary,
)
from regomech.engine.markers import MARKERS
from regomech.engine.render import RenderedDeck, render_template
from regomech.util import write_json_atomic, write_text_atomic
from regomech.experiments.triaxial_report import cell_report, shear_curve
from regomech.experiments import triaxial_cylinder as cyl
from regomech.experiments import triaxial_core as core_mod
from regomech.experiments.triaxial_servo import (
    CELL_WALL_FRICTION,
    PLATEN_GAIN,
    SERVO_LAW,
    WALL_OVERSIZE,
    cell_materials,
    cell_study,
    check_servo,
    servo_record,
)


__all__ = [
    "CellPlan",
    "SERVO_LAW",
    "cell_materials",
    "cell_study",
    "check_servo",
    "plan_cell",
    "plan_triaxial",
    "render",
    "run",
    "shear_curve",
    "servo_record",
]

STEP_DIR = "triaxial"
DECK_NAME = "triaxial.in"
HISTORY_FILE = "history.txt"
DUMP_FILE = "final.dump"
# Cylinder: each stave at least this many of the largest grain diameters wide at the start.
STAVE_MIN_GRAINS = 2.0
#: A poured cell that places fewer of its planned grains than this warns (long clumps pack
#: badly into the loose cloud: aspect 2.0 placed 55 %, aspect 1.5 89 %, spheres 99.7 %).
MIN_INSERTED_FRACTION = 0.8
# Rest at sigma3 after consolidation (friction restored), as a fraction of consolidation_s.
REST_FRACTION = 0.25
# Insertion region inset from the walls, in smallest-grain radii.
INSERT_GAP_RADII = 0.05
LATERAL_WALLS = (("xp", 0, 1.0), ("xm", 0, -1.0), ("yp", 1, 1.0), ("ym", 1, -1.0))
PLATENS = (("zp", 2, 1.0), ("zm", 2, -1.0))
HISTORY_COLUMNS = (
    "step", "phase", "Xp", "Xm", "Yp", "Ym", "Zp", "Zm",
    "Fxp", "Fxm", "Fyp", "Fym", "Fzp", "Fzm", "n", "ke",
)


@dataclass(frozen=True)
class CellPlan:
    """One triaxial test, known before it runs: deck, wall files, step counts."""

    index: int
    sigma3_Pa: float
    tag: str
    deck: RenderedDeck
    walls: dict[str, tuple[np.ndarray, np.ndarray]]  # file name -> (corners, normal hint)
    width_m: float
    height_m: float
    dt_s: float
    print_every: int
    consolidation_steps: int
    rest_steps: int
    shear_steps: int
    expected_grains: int
    cell: str = "cube"
    staves: int = 0  # cylinder: number of staves
    radius_m: float = 0.0  # cylinder: initial apothem of the stave polygon
    spheres_per_grain: int = 1  # multisphere clumps: the deck's count(all) counts spheres
    domain: tuple[float, ...] = ()  # the simulation box (xlo xhi ylo yhi zlo zhi)
    specimen: str = "poured"
    atom_types: int = 2  # grain and wall types of the deck (a core's data file declares them)

    @property
    def history_columns(self) -> tuple[str, ...]:
        return cyl.history_columns(self.staves) if self.cell == "cylinder" else HISTORY_COLUMNS

    @property
    def total_steps(self) -> int:
        return self.consolidation_steps + self.rest_steps + self.shear_steps

    @property
    def shear_start_step(self) -> int:
        return self.consolidation_steps + self.rest_steps



# ---------------------------------------------------------------- study pieces
def _ceil_to(n: float, k: int) -> int:
    return max(k, int(math.ceil(n / k - 1e-9)) * k)


def cell_tag(index: int, sigma3_Pa: float) -> str:
    """Directory name of one test: ``s<k>_<sigma3 in Pa>`` (k from 1)."""
    return f"s{index}_{int(round(sigma3_Pa))}"


def _wall_rectangles(width: float, height: float) -> dict[str, dict[str, Any]]:
    """Corners, normal hint (towards the sample) and centre of the six wall rectangles."""
    half = np.array([0.5 * width, 0.5 * width, 0.5 * height])
    ext = WALL_OVERSIZE * half
    out: dict[str, dict[str, Any]] = {}
    for name, axis, sign in LATERAL_WALLS + PLATENS:
        a, b = [k for k in range(3) if k != axis]
        corners = np.zeros((4, 3))
        for c, (sa, sb) in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
            corners[c, axis] = sign * half[axis]
            corners[c, a] = sa * ext[a]
            corners[c, b] = sb * ext[b]
        normal = np.zeros(3)
        normal[axis] = sign
        centre = np.zeros(3)
        centre[axis] = sign * half[axis]
        out[name] = {"corners": corners, "hint": -normal, "axis": normal, "centre": centre}
    return out


def plan_cell(study: Study, index: int, sigma3_Pa: float, ranks: int = 1) -> CellPlan:
    """Render the deck of test ``index`` (from 1) at ``sigma3_Pa``; raises ConfigError first."""
    limits = check_servo(study)
    tri = study.triaxial
    cs = cell_study(study)
    grains = cs.grains
    dt = limits["dt_s"]
    width = tri.sample_width_m
    height = tri.height_to_width * width
    cored = tri.specimen == "core"
    if cored and grains.shape.kind != "sphere":
        raise ConfigError(
            "triaxial.specimen = \"core\" with grains.shape multisphere: a core of clumps is not supported (the "
            "bed's dump does not say which spheres share a clump, so a core would cut clumps apart); use a "
            "poured specimen (specimen = \"poured\") for clumps"
        )
    if cored:  # the cell starts around the core's grains: apothem R + r_max, platens +-(H/2 + r_max)
        r_start, height = core_mod.cell_envelope(study)
        width = 2.0 * r_start
    rmin, rmax = grains.min_radius_m(), grains.max_radius_m()
    if tri.sample_width_m < 4 * 2 * rmax:
        raise ConfigError(
            f"triaxial.sample_width_m = {tri.sample_width_m:.4g} m holds fewer than 4 of the largest grains "
            f"(diameter {2 * rmax:.4g} m); use at least {8 * rmax:.4g} m"
        )
    if tri.cell == "cylinder":
        n_st, r0 = tri.cylinder.staves, 0.5 * width
        side = 2.0 * r0 * math.tan(math.pi / n_st)
        if side < STAVE_MIN_GRAINS * 2 * rmax:
            n_ok = int(math.pi / math.atan(STAVE_MIN_GRAINS * rmax / r0))
            raise ConfigError(
                f"triaxial.cylinder.staves = {n_st}: each stave is {side:.4g} m wide at the start (sample_width_m = "
                f"{width:.4g} m), under {STAVE_MIN_GRAINS:g} of the largest grains ({2 * rmax:.4g} m); narrower staves "
                f"press in between grains (16 staves 1.7 grains wide left the specimen 15 % out of round); allowed "
                f"range 6 to {n_ok} staves here, or a wider sample"
            )
    rate = tri.axial_strain_rate_per_s
    print_every = max(1, int(round(tri.output_every_strain / (rate * dt))))
    shear_steps = _ceil_to(tri.max_axial_strain / (rate * dt), print_every)
    consolidation_steps = max(2, _ceil_to(tri.consolidation_s / dt, print_every))
    rest_steps = _ceil_to(REST_FRACTION * tri.consolidation_s / dt, print_every)

    cylinder = tri.cell == "cylinder"
    n_staves = tri.cylinder.staves if cylinder else 0
    radius = 0.5 * width
    gap = INSERT_GAP_RADII * rmin
    ext_z = WALL_OVERSIZE * 0.5 * height
    margin = 0.05 * max(width, height) + 2.0 * rmax
    if cylinder:
        # staves around the axis (apothem = width/2); square platens cover the polygon's corners
        staves = cyl.stave_rectangles(radius, height, n_staves, WALL_OVERSIZE)
        platen = WALL_OVERSIZE * radius / math.cos(math.pi / n_staves)
        walls = {**staves, **{n: w for n, w in _wall_rectangles(2.0 * platen / WALL_OVERSIZE, height).items() if n in ("zp", "zm")}}
        ext_xy = max(platen, math.hypot(radius, cyl.stave_half_width(radius, n_staves)))
        v_cell = cyl.polygon_area(radius, n_staves) * height
        v_ins = math.pi * (radius - gap) ** 2 * (height - 2 * gap)
        ins = [-radius + gap, radius - gap] * 2 + [-0.5 * height + gap, 0.5 * height - gap]
    else:
        walls = _wall_rectangles(width, height)
        ext_xy = WALL_OVERSIZE * 0.5 * width
        ins = [-0.5 * width + gap, 0.5 * width - gap] * 2 + [-0.5 * height + gap, 0.5 * height - gap]
        v_cell = width * width * height
        v_ins = (width - 2 * gap) ** 2 * (height - 2 * gap)
    domain = [-ext_xy - margin, ext_xy + margin, -ext_xy - margin, ext_xy + margin, -ext_z - margin, ext_z + margin]
    phi0 = tri.initial_solid_fraction
    mass = phi0 * v_cell * grains.density_kgm3
    if cored:  # an estimate until the core is cut (its record has the count); bed solid fraction ~0.6
        mass = core_mod.EXPECTED_SOLID_FRACTION * math.pi * (0.5 * tri.sample_width_m) ** 2 * (
            tri.height_to_width * tri.sample_width_m) * grains.density_kgm3
    expected = int(round(_grain_count(grains, mass)))
    # the same seeds at every sigma3: each test starts from the same grain cloud, so the
    # tests differ by their confining pressure only (less scatter in the fit)
    seeds = seed_primes(study.bed.seed, 3 + len(grains.bins()))

    ctx = common_context(cs, ranks, "triaxial")
    mat = cell_materials(study)
    cons_mu = tri.consolidation_friction
    ctx.update(
        {
            "mat": mat,
            "proc_grid": processor_grid(ranks, domain[1] - domain[0], domain[3] - domain[2]),
            "sigma3_Pa": float(sigma3_Pa),
            "width_m": width,
            "height_m": height,
            "wall_oversize": WALL_OVERSIZE,
            "kp": tri.servo.kp,
            "ki": tri.servo.ki,
            "vel_max_ms": tri.servo.vel_max_ms,
            "vel_limit_ms": limits["vel_limit_ms"],
            "platen_gain": PLATEN_GAIN,
            "strain_rate_per_s": rate,
            "domain": domain,
            "gravity": tri.gravity,
            "shape": {"kind": grains.shape.kind},
            "lateral_walls": [
                {"id": n, "file": f"{n}.stl", "centre": walls[n]["centre"].tolist(), "axis": walls[n]["axis"].tolist()}
                for n, _, _ in LATERAL_WALLS
                if not cylinder
            ],
            "platens": [{"id": n, "file": f"{n}.stl", "centre": walls[n]["centre"].tolist()} for n, _, _ in PLATENS],
            "grain_layer": {
                "type": 1,
                "density_kgm3": grains.density_kgm3,
                "templates": _templates_for_layer(grains, 1, seeds[2:], "soil"),
                "dist_id": "pdd_soil",
                "dist_seed": seeds[0],
            },
            "ins_seed": seeds[1],
            "ins": ins,
            "initial_solid_fraction": phi0,
            "ins_volume_fraction": phi0 * v_cell / v_ins,
            "consolidation_friction": cons_mu,
            "consolidation_mat": None if cons_mu is None else cell_materials(study, cons_mu),
            "print_every": print_every,
            "consolidation_steps": consolidation_steps,
            "rest_steps": rest_steps,
            "shear_steps": shear_steps,
            "history_file": HISTORY_FILE,
            "history_columns": list(cyl.history_columns(n_staves) if cylinder else HISTORY_COLUMNS),
            "dump_file": DUMP_FILE,
            "core": None if not cored else {
                "data_file": core_mod.CORE_DATA, "bed": "fill/bed.json",
            },
        }
    )
    if cylinder:
        names = cyl.stave_names(n_staves)
        a = 2.0 * math.pi / n_staves
        ctx.update(
            {
                "radius_m": radius,
                "cos_a": math.cos(a),
                "sin_a": math.sin(a),
                "staves": [
                    {
                        "id": n, "file": f"{n}.stl", "centre": walls[n]["centre"].tolist(), "axis": walls[n]["axis"].tolist(),
                        "next": names[(k + 1) % n_staves], "prev": names[k - 1],
                        "index": k + 1, "next_index": (k + 1) % n_staves + 1, "prev_index": (k - 1) % n_staves + 1,
                    }
                    for k, n in enumerate(names)
                ],
                "ins_radius_m": radius - gap,
                "ins_z": [-0.5 * height + gap, 0.5 * height - gap],
            }
        )
    template = "triaxial_cylinder.in.j2" if cylinder else "triaxial.in.j2"
    deck = render_template(template, ctx, deck_name=DECK_NAME)
    return CellPlan(
        index=index,
        sigma3_Pa=float(sigma3_Pa),
        tag=cell_tag(index, sigma3_Pa),
        deck=deck,
        walls={f"{n}.stl": (w["corners"], w["hint"]) for n, w in walls.items()},
        width_m=width,
        height_m=height,
        dt_s=dt,
        print_every=print_every,
        consolidation_steps=consolidation_steps,
        rest_steps=rest_steps,
        shear_steps=shear_steps,
        expected_grains=expected,
        cell=tri.cell,
        staves=n_staves,
        radius_m=radius if cylinder else 0.0,
        spheres_per_grain=grains.shape.n_spheres if isinstance(grains.shape, ClumpShape) else 1,
        domain=tuple(domain),
        specimen=tri.specimen,
        atom_types=mat.n_types,
    )


def plan_triaxial(study: Study, ranks: int = 1) -> list[CellPlan]:
    """One plan per confining pressure, in increasing order."""
    return [plan_cell(study, k + 1, s3, ranks) for k, s3 in enumerate(study.triaxial.confining_pressures_Pa)]


def _write_cell(plan: CellPlan, run_dir: Path, core: core_mod.Core | None = None) -> list[Path]:
    run_dir.mkdir(parents=True, exist_ok=True)
    written = [plan.deck.write(run_dir)]
    for name, (corners, hint) in plan.walls.items():
        written.append(write_rectangle_stl(run_dir / name, corners, hint))
    if core is not None:
        written.append(core_mod.write_core_data(core, plan, run_dir / core_mod.CORE_DATA, plan.atom_types))
    return written


def _take_core(study: Study, bed_dir: Path | None) -> core_mod.Core | None:
    """The core of a ``specimen = "core"`` study (None for a poured one)."""
    if study.triaxial.specimen != "core":
        return None
    if bed_dir is None or not (Path(bed_dir) / "bed.json").is_file():
        raise EngineError(f"triaxial.specimen = 'core' needs the study's filled bed; none in {bed_dir}")
    return core_mod.take_core(study, Path(bed_dir))


# ---------------------------------------------------------------- registry API
def render(study: Study, out_dir: Path, ranks: int, bed_dir: Path | None = None) -> list[Path]:
    """Write the deck and wall STLs of every confining pressure into ``out_dir/triaxial/<tag>/``.

    A poured cell does not use ``bed_dir``; a core (``specimen = "core"``) is cut from it and
    written as ``core.data`` when the bed has been filled (else the decks only).
    """
    base = Path(out_dir) / STEP_DIR
    plans = plan_triaxial(study, ranks)
    filled = bed_dir is not None and (Path(bed_dir) / "bed.json").is_file()
    core = _take_core(study, bed_dir) if filled else None
    written: list[Path] = []
    for plan in plans:
        written.extend(_write_cell(plan, base / plan.tag, core))
    written.append(write_json_atomic(base / "servo.json", servo_record(study, plans)))
    return written


def _parse_screen(screen: Path, cell: str = "cube", spheres_per_grain: int = 1) -> dict[str, Any]:
    """The deck's marker lines; grain counts in grains (a clump of n spheres is one grain: the
    deck's count(all) counts spheres, and a partly counted clump counts as lost)."""
    out: dict[str, Any] = {}
    lines = screen.read_text(errors="replace").splitlines()
    if found := MARKERS["cell_inserted"].find_all(lines):
        out["inserted"] = int(found[-1]["grains"])
        out["mass_kg"] = float(found[-1]["mass_kg"])
    if cell == "cylinder":
        if found := MARKERS["cylinder_consolidated"].find_all(lines):
            c = found[-1]
            out["consolidated"] = {
                "step": int(c["step"]), "height_m": float(c["H0"]), "volume_m3": float(c["V0"]),
                "radius_m": float(c["R0"]), "sigma_r_Pa": float(c["srr"]), "sigma_zz_Pa": float(c["szz"]),
                "n": int(c["grains"]),
            }
    elif found := MARKERS["consolidated"].find_all(lines):
        c = found[-1]
        out["consolidated"] = {
            "step": int(c["step"]), "height_m": float(c["H0"]), "volume_m3": float(c["V0"]),
            "sigma_xx_Pa": float(c["sxx"]), "sigma_yy_Pa": float(c["syy"]),
            "sigma_zz_Pa": float(c["szz"]), "n": int(c["grains"]),
        }
    if found := MARKERS["shear_done"].find_all(lines):
        out["final_n"] = int(found[-1]["grains"])
    for key in ("inserted", "consolidated", "final_n"):
        if key not in out:
            raise ParseError(f"{screen}: the deck's {key.upper()} line is missing (run incomplete?)")
    if spheres_per_grain > 1:
        out["inserted_spheres"] = out["inserted"]
        out["inserted"] //= spheres_per_grain
        out["consolidated"]["n"] //= spheres_per_grain
        out["final_n"] //= spheres_per_grain
    return out


def read_history(plan: CellPlan, run_dir: Path) -> pd.DataFrame:
    """The deck's wall history, one row per print.

    Mesh stress totals are doubled on the setup step of every ``run``. The history comes
    from ``fix print``, which prints at the end of a step and never on a setup step
    (checked on LIGGGHTS 3.8: no row at a run's first step is repeated or doubled), so the
    row at a run boundary is the previous run's last step and is valid; only the thermo
    log (not used here) carries the doubled setup rows. A repeated step would be such a
    setup row and is dropped.
    """
    hist = read_fix_print(run_dir / HISTORY_FILE, expect=plan.history_columns)
    return hist.drop_duplicates("step", keep="first").reset_index(drop=True)


def _run_cell(
    plan: CellPlan, study: Study, run_dir: Path, engine: Engine,
    progress: ProgressCallback | None, offset: int, grand_total: int, core: core_mod.Core | None = None,
) -> tuple[pd.DataFrame, dict[str, Any]]:
    deck = _write_cell(plan, run_dir, core)[0]

    def report(done: int, total: int) -> None:
        if progress is not None:
            progress(offset + min(done, plan.total_steps), grand_total)

    result = engine.run(
        deck,
        total_steps=plan.total_steps,
        progress=report if progress is not None else None,
        inputs={"study": study.model_dump(mode="json"), "step": "triaxial", "sigma3_Pa": plan.sigma3_Pa},
    )
    screen = _parse_screen(result.screen, plan.cell, plan.spheres_per_grain)
    solid_volume = screen["mass_kg"] / study.grains.density_kgm3
    hist = read_history(plan, run_dir)
    hist.assign(time_s=hist["step"] * plan.dt_s).to_csv(run_dir / "history.csv", index=False, float_format="%.15g")
    if plan.cell == "cylinder":
        curve = cyl.cylinder_curve(hist, plan, study, solid_volume)
        rep = cyl.cylinder_report(plan, study, hist, curve, screen, solid_volume, result.wall_s, run_dir)
    else:
        curve = shear_curve(hist, plan, study, solid_volume)
        rep = cell_report(plan, study, hist, curve, screen, solid_volume, result.wall_s, run_dir)
    final = read_dump(run_dir / DUMP_FILE)
    if plan.cell == "cylinder":
        last = final[final["step"] == final["step"].max()]
        r_end = hist[[f"R{s}" for s in cyl.stave_names(plan.staves)]].to_numpy()[-1]
        rep["grains_outside_membrane"] = cyl.grains_outside(last[["x_m", "y_m", "z_m"]].to_numpy(), r_end)
    rep["inserted_fraction_of_planned"] = screen["inserted"] / plan.expected_grains if plan.expected_grains else None
    if plan.specimen == "poured" and rep["inserted_fraction_of_planned"] is not None \
            and rep["inserted_fraction_of_planned"] < MIN_INSERTED_FRACTION:
        warnings.warn(f"triaxial {plan.tag}: the loose pour placed {screen['inserted']} of {plan.expected_grains} planned "
                      f"grains ({rep['inserted_fraction_of_planned']:.0%}): the specimen is smaller than planned (lower "
                      "triaxial.initial_solid_fraction, or a wider sample, for elongated clumps)", stacklevel=2)
    rep["overlap"] = record_and_check_overlap(
        cell_study(study), "triaxial", final[final["step"] == final["step"].max()], run_dir, max_types=1
    )
    if core is not None:
        rep["expected_grains"] = core.record["n_grains"]
        rep["specimen"] = "core"
    write_json_atomic(run_dir / "cell.json", rep)
    return curve, rep


def run(
    study: Study,
    out_dir: Path,
    engine: Engine,
    progress: ProgressCallback | None = None,
    bed_dir: Path | None = None,
    *,
    plots: bool = True,
) -> dict[str, Any]:
    """Run every confining pressure (sequentially), then write curves, strength and (unless
    ``plots`` is False: the loop's cached runs) the plots.

    Raises EngineError naming sigma3 when grains are lost or the mean lateral stress during
    shear leaves ``sigma3 (1 +- lateral_stress_band)``; ``curves.csv`` is written first.
    """
    t0 = time.monotonic()
    base = Path(out_dir) / STEP_DIR
    if engine.ranks > 1:
        # a ~1k-grain cell gains little from MPI, and on 2 ranks the reference study's cell lost
        # grains through a servo wall (multi-rank servo walls are unverified): run it on 1 rank
        engine = dataclasses.replace(engine, ranks=1)
    plans = plan_triaxial(study, engine.ranks)
    base.mkdir(parents=True, exist_ok=True)
    core = _take_core(study, bed_dir)
    if core is not None:
        write_json_atomic(base / core_mod.CORE_RECORD, core.record)
    write_json_atomic(base / "servo.json", servo_record(study, plans))
    grand_total = sum(p.total_steps for p in plans)
    curves: list[pd.DataFrame] = []
    reports: list[dict[str, Any]] = []
    offset = 0
    for plan in plans:
        curve, rep = _run_cell(plan, study, base / plan.tag, engine, progress, offset, grand_total, core)
        offset += plan.total_steps
        curves.append(curve)
        reports.append(rep)
    all_curves = pd.concat(curves, ignore_index=True)
    write_text_atomic(base / "curves.csv", all_curves.to_csv(index=False, float_format="%.15g"))
    if plots:
        plot_stress_strain(all_curves, base / "stress_strain.png")

    problems = []
    for rep in reports:
        if rep["lost_grains"] != 0:
            problems.append(f"sigma3 = {rep['sigma3_Pa']:g} Pa: {rep['lost_grains']} of {rep['inserted_grains']} grains lost")
        sh = rep["shear"]
        if not sh["within_band"]:
            problems.append(
                f"sigma3 = {rep['sigma3_Pa']:g} Pa: mean lateral stress during shear is "
                f"{(1 + sh['lateral_stress_error_mean']) * rep['sigma3_Pa']:.6g} Pa "
                f"({sh['lateral_stress_error_mean']:+.2%}), outside the band sigma3 x (1 +- "
                f"{sh['lateral_stress_band']:g}) (triaxial.lateral_stress_band); tune triaxial.servo"
            )
        if rep.get("cell") == "cylinder":
            if not sh["worst_within_band"]:
                problems.append(
                    f"sigma3 = {rep['sigma3_Pa']:g} Pa: worst radial stress error during shear is "
                    f"{sh['lateral_stress_error_max_abs']:.2%}, outside +-{sh['radial_stress_worst_band']:g} "
                    f"(triaxial.cylinder.radial_stress_worst_band); tune triaxial.servo"
                )
            if rep["grains_outside_membrane"] != 0 or not sh["corners_closed"]:
                problems.append(
                    f"sigma3 = {rep['sigma3_Pa']:g} Pa: the membrane opened: {rep['grains_outside_membrane']} grains "
                    f"outside the staves at the end, smallest corner overlap {sh['corner_margin_min_m']:.3g} m "
                    f"(stave half width {sh['stave_half_width_m']:.3g} m); try fewer triaxial.cylinder.staves"
                )
            if not sh["round_within_tolerance"]:
                problems.append(
                    f"sigma3 = {rep['sigma3_Pa']:g} Pa: out-of-roundness during shear reached "
                    f"{sh['out_of_roundness_max']:.2%}, above triaxial.cylinder.roundness_tolerance = "
                    f"{sh['roundness_tolerance']:g}"
                )
    if problems:
        raise EngineError(
            "triaxial tests failed their checks (curves in " + str(base / "curves.csv") + "):\n  " + "\n  ".join(problems),
            run_dir=str(base),
        )

    cohesion = study.triaxial.cohesion
    summary = strength_summary(all_curves, cohesion=cohesion)
    states = extract_states(all_curves)
    if plots:
        plot_mohr_circles(states, fit_states(states, "peak", cohesion), base / "mohr_coulomb.png")
    out: dict[str, Any] = {
        "friction_angle_peak_deg": summary["peak"]["friction_angle_deg"],
        "cohesion_peak_Pa": summary["peak"]["cohesion_Pa"],
        "friction_angle_critical_deg": summary["critical"]["friction_angle_deg"],
        "cohesion_critical_Pa": summary["critical"]["cohesion_Pa"],
        "n_grains_mean": float(np.mean([r["n_grains"] for r in reports])),
        "wall_s": time.monotonic() - t0,
        **summary,
        "tests": reports,
        "cell": {
            "kind": study.triaxial.cell,
            "specimen": study.triaxial.specimen,
            **({"staves": study.triaxial.cylinder.staves} if study.triaxial.cell == "cylinder" else {}),
            "sample_width_m": study.triaxial.sample_width_m,
            "sample_height_m": study.triaxial.sample_width_m * study.triaxial.height_to_width,
            "wall_friction": CELL_WALL_FRICTION,
            "gravity": study.triaxial.gravity,
            "d_mean_m": 2.0 * study.grains.mean_radius_m(),
        },
        "servo": "servo.json",
        "curves": "curves.csv",
        **({"core": core.record, "core_record": core_mod.CORE_RECORD} if core is not None else {}),
    }
    write_json_atomic(base / "strength.json", out)
    return json.loads((base / "strength.json").read_text())
