"""Bed fill: pour the layers, settle, compact, write the restart other steps reuse.

write_fill_deck -> Engine.run -> analyse_bed, each a small step. The bed's
bulk density and porosity are measured by sampling points on a regular grid in
a central region away from the walls and testing whether each lies inside a
grain (k-d tree), so they are volume averages, not centre counts.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from regomech.study.soil import ClumpShape, Grains, clump_sphere_offsets
from regomech.study.models import Study
from regomech.experiments.decks import bed_box, common_context
from regomech.engine.liggghts import Engine, ProgressCallback, RunResult
from regomech.errors import ConfigError, EngineError
from regomech.io.dump import read_dump
from regomech.study.identity import (  # noqa: F401  (re-exported: regomech.experiments.fill.fill_key)
    fill_inputs,
    fill_key,
)
from regomech.study.timestep import record_and_check_overlap
from regomech.experiments.materials import grain_mass_kg, material_tables, seed_primes
from regomech.engine.markers import MARKERS
from regomech.engine.render import RenderedDeck, render_template
from regomech.util import write_json_atomic

POUR_SOLID_FRACTION = {"sphere": 0.58, "multisphere": 0.55}  # a first guess, corrected by measurement
INSERT_VOLUME_FRACTION = 0.3  # insert/pack reaches about this in a random loose cloud
POUR_VELOCITY_MS = -0.5
RESTART_NAME = "bed.restart"
DUMP_NAME = "bed_final.dump"


@dataclass(frozen=True)
class FillPlan:
    """What the fill deck will do, known before it runs (used for progress and checks)."""

    deck: RenderedDeck
    expected_grains: int
    total_steps_estimate: int
    settle_ke_J: float
    layer_names: list[str]
    layer_targets_kgm3: list[float | None]


def _templates_for_layer(grains: Grains, type_id: int, seeds: list[int], prefix: str) -> list[dict[str, Any]]:
    out = []
    for k, (r_eq, frac) in enumerate(grains.bins()):
        t: dict[str, Any] = {"id": f"{prefix}_t{k + 1}", "seed": seeds[k], "radius_m": r_eq, "fraction": frac}
        if isinstance(grains.shape, ClumpShape):
            rs = grains.sphere_radius_m(r_eq)
            t["spheres"] = [[o * rs, 0.0, 0.0, rs] for o in clump_sphere_offsets(grains.shape)]
            t["ms_type"] = (type_id - 1) * 20 + k + 1
        out.append(t)
    return out


def _grain_count(grains: Grains, mass_kg: float) -> float:
    """Expected number of grains (or clumps) in ``mass_kg``; radii are volume-equivalent."""
    return sum(frac * mass_kg / grain_mass_kg(r_eq, grains.density_kgm3) for r_eq, frac in grains.bins())


def plan_fill(study: Study, ranks: int = 1, pour_friction: dict[str, float] | None = None) -> FillPlan:
    """Render the fill deck for ``study``; raises ConfigError if the box cannot hold the pour.

    ``pour_friction`` sets the pouring friction of named layers (the calibration of
    target densities uses it); other layers use their ``fill_friction`` if any.
    """
    pour_friction = pour_friction or {}
    ctx = common_context(study, ranks, "fill")
    box = bed_box(study)
    area = (box.xhi - box.xlo) * (box.yhi - box.ylo)
    ins_area = (box.ins_xhi - box.ins_xlo) * (box.ins_yhi - box.ins_ylo)
    if box.ins_xhi - box.ins_xlo < 2 * box.margin_m or box.ins_yhi - box.ins_ylo < 2 * box.margin_m:
        need = 4 * box.margin_m
        raise ConfigError(
            f"bed.length_m and bed.width_m must both exceed {need:.4g} m (about four of the largest "
            f"grains' radii plus wall margins); got {box.xhi - box.xlo:.4g} x {box.yhi - box.ylo:.4g} m"
        )
    bed = study.bed
    grains_per_layer = study.layer_grains()
    contacts = study.layer_contacts()
    if bed.layers:
        thick = [layer.thickness_m for layer in bed.layers]
        names = [layer.name for layer in bed.layers]
        targets = [layer.target_bulk_density_kgm3 for layer in bed.layers]
        fill_mu = [pour_friction.get(layer.name, layer.fill_friction) for layer in bed.layers]
    else:
        thick = [bed.fill_height_m]
        names = ["soil"]
        t = bed.target_bulk_density_kgm3
        if t is None and bed.target_porosity is not None:
            t = (1.0 - bed.target_porosity) * study.grains.density_kgm3
        targets = [t]
        fill_mu = [pour_friction.get("soil", bed.fill_friction)]
    for g, t, name in zip(grains_per_layer, targets, names):
        if t is not None and t >= g.density_kgm3 * 0.74:
            raise ConfigError(
                f"bed: target bulk density {t:.6g} kg/m3 of layer {name!r} is above the densest packing "
                f"(0.74 x particle density = {0.74 * g.density_kgm3:.6g} kg/m3)"
            )
    seeds = seed_primes(bed.seed, 3 + 22 * len(thick))
    layers = []
    dt = study.dt_s("fill")
    g_acc = study.gravity_ms2
    expected = 0.0
    ke_scale = 0.0
    z_nominal = 0.0
    ins_top_needed = 0.0
    any_fill_mu = False
    for i, (grains, h, name, target, mu_fill) in enumerate(zip(grains_per_layer, thick, names, targets, fill_mu)):
        kind = grains.shape.kind
        rho_b = target if target is not None else POUR_SOLID_FRACTION[kind] * grains.density_kgm3
        mass = h * area * rho_b
        n = _grain_count(grains, mass)
        expected += n
        r_mean = grains.mean_radius_m()
        ke_scale += n * grain_mass_kg(r_mean, grains.density_kgm3) * g_acc * 2 * r_mean
        ins_h = mass / (ins_area * grains.density_kgm3 * INSERT_VOLUME_FRACTION)
        margin = 1.05 * grains.max_radius_m()
        z_nominal += h
        ins_top_needed = max(ins_top_needed, z_nominal - h + 2 * margin + ins_h + grains.max_radius_m())
        type_id = i + 1
        sseed = seeds[3 + 22 * i: 3 + 22 * (i + 1)]
        fill_mat = None
        if mu_fill is not None:
            any_fill_mu = True
            mu = [c.friction for c in contacts]
            mu[i] = mu_fill
            fill_mat = material_tables(study, friction_override=mu)
        layers.append(
            {
                "tag": name,
                "type": type_id,
                "density_kgm3": grains.density_kgm3,
                "templates": _templates_for_layer(grains, type_id, sseed[2:], f"{name}"),
                "dist_id": f"pdd_{name}",
                "dist_seed": sseed[0],
                "ins_seed": sseed[1],
                "mass_kg": mass,
                "margin_m": margin,
                "ins_height_m": ins_h,
                "fill_friction": mu_fill,
                "fill_mat": fill_mat,
            }
        )
    if ins_top_needed > box.ztop:
        raise ConfigError(
            f"bed.box_height_m: the pour needs a domain at least {ins_top_needed:.4g} m high but it is "
            f"{box.ztop:.4g} m; set bed.box_height_m >= {ins_top_needed:.4g}"
        )
    settle_ke = study.bed.settle_ke_ratio * ke_scale
    t_settle_chunk = 0.05
    chunk_steps = max(10, int(round(t_settle_chunk / dt)))
    chunks = max(1, int(math.ceil(study.bed.settle_max_s / t_settle_chunk)))
    ctx.update(
        {
            "layers": layers,
            "shape": {"kind": study.grains.shape.kind},
            "box_area_m2": area,
            "pour_velocity_ms": POUR_VELOCITY_MS,
            "settle_chunks": chunks,
            "settle_chunk_steps": chunk_steps,
            "settle_ke_J": settle_ke,
            "restart_file": RESTART_NAME,
            "dump_file": DUMP_NAME,
        }
    )
    deck = render_template("fill.in.j2", ctx, deck_name="fill.in")
    # estimate: fall from the insertion cloud plus about 0.3 s of settling per layer
    fall = math.sqrt(2 * max(ins_top_needed, 1e-3) / g_acc)
    steps = int((len(layers) * (fall + 0.3) + (any_fill_mu * 0.3)) / dt)
    return FillPlan(deck, int(round(expected)), steps, settle_ke, names, targets)


def write_fill_inputs(plan: FillPlan, study: Study, run_dir: Path) -> Path:
    """Write the deck and the resolved study into ``run_dir``."""
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run_dir / "study.json", study.model_dump(mode="json"))
    return plan.deck.write(run_dir)


# ---------------------------------------------------------------- analysis
def parse_fill_screen(screen: Path) -> dict[str, Any]:
    """Grains inserted and settled kinetic energy per layer, from the deck's markers."""
    lines = screen.read_text(errors="replace").splitlines()
    inserted = {m["layer"]: int(m["grains"]) for m in MARKERS["inserted"].find_all(lines)}
    settled = {m["layer"]: float(m["ke"]) for m in MARKERS["settled"].find_all(lines)}
    return {"inserted": inserted, "settled_ke_J": settled}


def solid_fraction_field(
    atoms: pd.DataFrame, lo: np.ndarray, hi: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sample points on a grid in the box [lo, hi]; return points and, per point, the
    index of the grain containing it (-1 for pore space)."""
    axes = [np.arange(lo[k] + spacing / 2, hi[k], spacing) for k in range(3)]
    if any(len(a) == 0 for a in axes):
        return np.empty((0, 3)), np.empty(0, dtype=np.int64)
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    xyz = atoms[["x_m", "y_m", "z_m"]].to_numpy()
    rad = atoms["radius_m"].to_numpy()
    from scipy.spatial import cKDTree  # here, not at the top: a case process that only reads its bed skips scipy

    tree = cKDTree(xyz)
    k = min(8, len(xyz))
    d, idx = tree.query(pts, k=k, distance_upper_bound=float(rad.max()))
    if k == 1:
        d, idx = d[:, None], idx[:, None]
    valid = idx < len(xyz)
    inside = np.zeros_like(valid)
    inside[valid] = d[valid] < rad[idx[valid]]
    owner = np.where(inside.any(axis=1), idx[np.arange(len(pts)), inside.argmax(axis=1)], -1)
    return pts, owner


def _density_in(atoms: pd.DataFrame, density: np.ndarray, lo: np.ndarray, hi: np.ndarray, spacing: float) -> dict[str, float]:
    pts, owner = solid_fraction_field(atoms, lo, hi, spacing)
    if len(pts) == 0:
        return {"bulk_density_kgm3": float("nan"), "porosity": float("nan"), "solid_fraction": float("nan"), "n_samples": 0}
    solid = owner >= 0
    phi = float(solid.mean())
    rho_b = float(np.where(solid, density[np.clip(owner, 0, None)], 0.0).mean())
    return {"bulk_density_kgm3": rho_b, "porosity": 1.0 - phi, "solid_fraction": phi, "n_samples": int(len(pts))}


def analyse_bed(study: Study, plan: FillPlan, run_dir: Path, result: RunResult | None = None) -> dict[str, Any]:
    """Measure the filled bed from its final dump and the deck's prints."""
    atoms = read_dump(run_dir / DUMP_NAME)
    atoms = atoms[atoms["step"] == atoms["step"].max()]
    soil = atoms[atoms["type"] < len(plan.layer_names) + 1].reset_index(drop=True)
    screen = parse_fill_screen(run_dir / "screen.txt")
    box = bed_box(study)
    grains_per_layer = study.layer_grains()
    rmin = min(g.min_radius_m() for g in grains_per_layer)
    dmax = 2 * max(g.max_radius_m() for g in grains_per_layer)
    # particle density per layer type from the study (a clump's spheres overlap, so a
    # sphere's dumped mass over its own volume is not the material density)
    type_density = np.array([0.0] + [g.density_kgm3 for g in grains_per_layer])
    density = type_density[soil["type"].to_numpy().astype(int)]
    spacing = rmin / 2.5
    lx, ly = box.xhi - box.xlo, box.yhi - box.ylo
    mx = min(3 * dmax, 0.25 * lx)
    my = min(3 * dmax, 0.25 * ly)
    xy_lo = np.array([box.xlo + mx, box.ylo + my])
    xy_hi = np.array([box.xhi - mx, box.yhi - my])
    # surface: highest level at which a slice is at least half as solid as the bed's middle
    zmax = float((soil["z_m"] + soil["radius_m"]).max()) if len(soil) else 0.0
    pts, owner = solid_fraction_field(
        soil, np.array([*xy_lo, 0.0]), np.array([*xy_hi, zmax]), spacing
    )
    zs = np.unique(pts[:, 2])
    phi_z = np.array([(owner[pts[:, 2] == z] >= 0).mean() for z in zs]) if len(zs) else np.array([])
    mid = (zs > dmax) & (zs < 0.6 * zmax)
    phi_ref = float(phi_z[mid].mean()) if mid.any() else float(phi_z.max(initial=0.0))
    above = np.nonzero(phi_z >= 0.5 * phi_ref)[0]
    surface = float(zs[above[-1]]) if len(above) else 0.0
    # layer boundaries from the grains' types
    bounds = [0.0]
    n_layers = len(plan.layer_names)
    for i in range(1, n_layers):
        below = soil.loc[soil["type"] == i, "z_m"]
        upper = soil.loc[soil["type"] == i + 1, "z_m"]
        if len(below) and len(upper):
            bounds.append(0.5 * (float(below.quantile(0.98)) + float(upper.quantile(0.02))))
        else:
            bounds.append(float("nan"))
    bounds.append(surface)
    central = _density_in(soil, density, np.array([*xy_lo, dmax]), np.array([*xy_hi, surface - dmax]), spacing)
    per_grain = study.grains.shape.n_spheres if isinstance(study.grains.shape, ClumpShape) else 1
    layers_out = []
    for i, name in enumerate(plan.layer_names):
        lo_z, hi_z = bounds[i] + dmax, bounds[i + 1] - dmax
        meas = _density_in(soil, density, np.array([*xy_lo, lo_z]), np.array([*xy_hi, hi_z]), spacing)
        layers_out.append(
            {
                "name": name,
                "atom_type": i + 1,
                "n_grains": int((soil["type"] == i + 1).sum()) // per_grain,
                "z_bottom_m": bounds[i],
                "z_top_m": bounds[i + 1],
                "target_bulk_density_kgm3": plan.layer_targets_kgm3[i],
                **meas,
            }
        )
    inserted = sum(screen["inserted"].values())
    settled_ke = list(screen["settled_ke_J"].values())
    final_ke = settled_ke[-1] if settled_ke else float("nan")
    n_now = int(len(soil))
    report = {
        "n_grains": n_now // per_grain,
        "n_spheres": n_now,
        "inserted_grains": int(inserted) // per_grain,
        "expected_grains": plan.expected_grains,
        "lost_grains": int(inserted - n_now) // per_grain,
        "bulk_density_kgm3": central["bulk_density_kgm3"],
        "porosity": central["porosity"],
        "solid_fraction": central["solid_fraction"],
        "surface_height_m": surface,
        "kinetic_energy_J": final_ke,
        "settle_threshold_J": plan.settle_ke_J,
        "settled": bool(math.isfinite(final_ke) and final_ke < plan.settle_ke_J),
        "total_mass_kg": float(soil["mass_kg"].sum()),
        "measurement_region_m": {
            "x": [float(xy_lo[0]), float(xy_hi[0])],
            "y": [float(xy_lo[1]), float(xy_hi[1])],
            "z": [dmax, surface - dmax],
            "grid_spacing_m": spacing,
            "method": "grid sampling: fraction of points inside grains, away from walls by 3 grain diameters",
        },
        "layers": layers_out,
        "dt_s": study.dt_s("fill"),
        "rayleigh_time_s": study.rayleigh_time_s(),
        "restart": RESTART_NAME,
        "dump": DUMP_NAME,
    }
    if result is not None:
        report["wall_s"] = result.wall_s
        report["liggghts_version"] = result.version
        report["deck_sha256"] = result.deck_sha256
    if report["lost_grains"] != 0:
        warnings.warn(f"fill in {run_dir}: {report['lost_grains']} grains were lost", stacklevel=2)
    report["overlap"] = record_and_check_overlap(study, "fill", soil, run_dir, None)
    report["timestep"] = "timestep.json"
    return report


def link_bed_restart(run_dir: Path, bed_dir: Path) -> Path:
    """Link ``run_dir/bed.restart`` to the bed's restart, relatively, so a study directory
    (beds/ and cases/ side by side) can be moved; an older link is replaced."""
    link = Path(run_dir) / RESTART_NAME
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(os.path.relpath((Path(bed_dir) / RESTART_NAME).resolve(), Path(run_dir).resolve()))
    return link


def load_bed(bed_dir: Path) -> dict[str, Any]:
    """Read a finished fill's ``bed.json`` (and check its restart is there)."""
    bed_json = Path(bed_dir) / "bed.json"
    if not bed_json.is_file() or not (Path(bed_dir) / RESTART_NAME).is_file():
        raise EngineError(f"no finished fill in {bed_dir} (bed.json and {RESTART_NAME} are needed)")
    return json.loads(bed_json.read_text())


def _fill_once(
    study: Study,
    run_dir: Path,
    engine: Engine,
    pour_friction: dict[str, float],
    progress: ProgressCallback | None,
) -> tuple[FillPlan, dict[str, Any]]:
    plan = plan_fill(study, engine.ranks, pour_friction)
    deck = write_fill_inputs(plan, study, run_dir)
    result = engine.run(
        deck,
        total_steps=plan.total_steps_estimate,
        progress=progress,
        inputs={"study": study.model_dump(mode="json"), "step": "fill", "pour_friction": pour_friction},
    )
    report = analyse_bed(study, plan, run_dir, result)
    if report["lost_grains"] > 0:
        raise EngineError(
            f"fill lost {report['lost_grains']} of {report['inserted_grains']} grains", run_dir=str(run_dir)
        )
    return plan, report


def _targets(study: Study) -> list[tuple[str, float, float]]:
    """(layer name, target bulk density, default pouring friction) of each layer with a target."""
    bed = study.bed
    if bed.layers:
        return [
            (layer.name, layer.target_bulk_density_kgm3, c.friction)
            for layer, c in zip(bed.layers, study.layer_contacts())
            if layer.target_bulk_density_kgm3 is not None
        ]
    t = bed.target_bulk_density_kgm3
    if t is None and bed.target_porosity is not None:
        t = (1.0 - bed.target_porosity) * study.grains.density_kgm3
    return [] if t is None else [("soil", t, study.contact.friction)]


def _last_trial_if_best(run_dir: Path, history: list[dict[str, Any]], pour: dict[str, float]) -> Path | None:
    """The last calibration fill's directory when it used the chosen pouring friction of its
    layer (then it is the final bed: layers below were already at their chosen values when
    it ran), else None."""
    if not history:
        return None
    last = history[-1]
    if last["pour_friction"] != pour[last["layer"]]:
        return None
    trial = run_dir / "calibration" / f"{last['layer']}_{last['fill']}"
    return trial if (trial / RESTART_NAME).is_file() else None


def _trial_run_info(run_dir: Path) -> dict[str, Any]:
    prov = json.loads((run_dir / "provenance.json").read_text())
    return {"wall_s": prov["wall_s"], "liggghts_version": prov["liggghts_version"], "deck_sha256": prov["deck_sha256"]}


def run_fill(
    study: Study, out_dir: Path, engine: Engine, progress: ProgressCallback | None = None
) -> dict[str, Any]:
    """Fill the bed of ``study`` in ``out_dir/fill``; write and return ``bed.json``.

    Layers with a target density are calibrated by re-pouring (see ``Compaction``); every
    trial fill is kept under ``fill/calibration/`` and listed in ``bed.json``.
    """
    run_dir = Path(out_dir) / "fill"
    comp = study.bed.compaction
    pour: dict[str, float] = {}
    history: list[dict[str, Any]] = []
    for name, target, mu0 in _targets(study):
        lo: tuple[float, float] | None = None  # (friction, density) with density > target
        hi: tuple[float, float] | None = None  # (friction, density) with density < target
        mu = min(max(mu0, comp.friction_min), comp.friction_max)
        best: tuple[float, float] | None = None
        for k in range(comp.max_fills):
            pour[name] = mu
            trial = run_dir / "calibration" / f"{name}_{k + 1}"
            _, rep = _fill_once(study, trial, engine, pour, progress)
            rho = next(lay["bulk_density_kgm3"] for lay in rep["layers"] if lay["name"] == name)
            history.append({"layer": name, "fill": k + 1, "pour_friction": mu, "bulk_density_kgm3": rho, "target_kgm3": target})
            if best is None or abs(rho - target) < abs(best[1] - target):
                best = (mu, rho)
            if abs(rho - target) <= comp.tolerance * target:
                break
            if rho > target:
                lo = (mu, rho)
            else:
                hi = (mu, rho)
            if lo is not None and hi is not None:  # secant inside the bracket
                mu = lo[0] + (target - lo[1]) * (hi[0] - lo[0]) / (hi[1] - lo[1])
            elif lo is not None:  # too dense: more friction
                if lo[0] >= comp.friction_max:
                    break
                mu = min(comp.friction_max, 2.0 * lo[0] + 0.2)
            else:
                assert hi is not None
                if hi[0] <= comp.friction_min:
                    break
                mu = max(comp.friction_min, 0.5 * hi[0] - 0.1)
        assert best is not None
        pour[name] = best[0]
        if abs(best[1] - target) > comp.tolerance * target:
            raise EngineError(
                f"bed: layer {name!r} could not be poured to {target:.6g} kg/m3 within "
                f"{comp.tolerance:.1%}: the closest was {best[1]:.6g} kg/m3 at pouring friction {best[0]:.4g} "
                f"(range {comp.friction_min}-{comp.friction_max}); calibration fills in {run_dir / 'calibration'}",
                run_dir=str(run_dir),
            )
    best_trial = _last_trial_if_best(run_dir, history, pour)
    if best_trial is not None:
        # fills are deterministic: the last calibration fill is the bed; keep it, do not refill
        for item in best_trial.iterdir():
            if item.is_file():
                shutil.copy2(item, run_dir / item.name)
        plan = plan_fill(study, engine.ranks, pour)
        report = analyse_bed(study, plan, run_dir)
        report.update({k: v for k, v in _trial_run_info(run_dir).items()})
    else:
        _, report = _fill_once(study, run_dir, engine, pour, progress)
    report["compaction"] = {
        "method": "calibrated pouring friction (bracketed secant search)" if history else "none (as poured)",
        "pour_friction": pour,
        "tolerance": comp.tolerance,
        "calibration_fills": history,
    }
    report["fill_key"] = fill_key(study)
    problems = bed_physics_problems(report)
    if problems:
        # kept for diagnosis under another name: a bed.json would mark the fill finished
        (run_dir / "bed.json").unlink(missing_ok=True)
        write_json_atomic(run_dir / REJECTED_BED_JSON, report)
        raise EngineError(
            f"fill in {run_dir} is not a usable bed: " + "; ".join(problems) + f" (measurements in {REJECTED_BED_JSON})",
            run_dir=str(run_dir),
        )
    write_json_atomic(run_dir / "bed.json", report)
    return report


#: Densest packing of equal spheres (pi / sqrt(18)); a bed above it has grains pulled into each other.
MAX_SOLID_FRACTION = 0.74
REJECTED_BED_JSON = "bed_rejected.json"


def bed_physics_problems(report: dict[str, Any]) -> list[str]:
    """Why a final bed's physics went wrong (empty when it is fine): unsettled, denser than the
    densest sphere packing, or grains lost. A calibration trial may be unsettled; the bed the
    other steps start from may not, or they would measure a bed still moving."""
    problems = []
    if not report.get("settled", False):
        problems.append(
            f"not settled: kinetic energy {report.get('kinetic_energy_J', float('nan')):.4g} J is above the threshold "
            f"{report.get('settle_threshold_J', float('nan')):.4g} J after bed.settle_max_s (raise bed.settle_max_s, "
            "or check cohesion and stiffness)"
        )
    phi = report.get("solid_fraction")
    if isinstance(phi, float) and math.isfinite(phi) and phi > MAX_SOLID_FRACTION:
        problems.append(
            f"solid fraction {phi:.3f} is above {MAX_SOLID_FRACTION} (the densest sphere packing): grains overlap "
            "deeply (cohesion too strong for the stiffness, or too soft grains)"
        )
    if report.get("lost_grains", 0):
        problems.append(f"{report['lost_grains']} of {report.get('inserted_grains')} grains were lost")
    return problems
