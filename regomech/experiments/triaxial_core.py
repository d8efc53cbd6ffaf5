"""A triaxial core taken from the study's filled bed (``triaxial.specimen = "core"``).

As Knuth et al. (2012) cored their model regolith, the specimen is a vertical cylinder of grains
cut out of the bed the ``fill`` step made (after its calibrated compaction, if the bed has a
target density), so it has the bed's fabric and density instead of a poured cell's.

Method
------
- **Where**: the core's axis is at ``(triaxial.core.centre_x_m, centre_y_m)`` in the bed, its
  bottom ``base_height_m`` above the floor (default: the clearance), its diameter
  ``triaxial.sample_width_m`` and its height ``height_to_width`` x that. It must stay
  ``clearance_grains`` largest-grain diameters from the side walls, the floor and the surface:
  checked against ``bed.fill_height_m`` when the study is validated
  (:func:`regomech.study.rigs.core_fit_problems`, each message names the field and its allowed
  range) and against the measured surface (``fill/bed.json``) before the cell runs.
- **Which grains (boundary rule)**: a grain is in the core when its *centre* lies inside the
  core cylinder. Grains cut by the boundary are thus kept whole or left out whole; in a
  homogeneous packing the centres inside a volume count its grains without bias (the parts of
  kept grains that stick out balance the parts of left-out grains that reach in), so the core's
  bulk density, grain mass / core volume (``pi R^2 H``), estimates the bed's with a scatter set by
  the boundary grains. ``core.json`` records both sides of the cut (grains kept that stick out,
  grains left out that reach in) and the bed's density in the same cylinder by grid sampling
  (the volume average of :func:`regomech.experiments.fill.solid_fraction_field`, cut grains
  counted by their part inside): the difference between the two is the centre rule's effect.
- **Into the cell**: the chosen grains keep their positions and radii (their velocities are
  dropped: the bed was settled), shifted so the core's axis is the cell's z axis and its
  mid-height is z = 0, and are read by ``read_data`` from ``core.data``. The staves start at the
  apothem ``R + r_max`` and the platens at ``+-(H/2 + r_max)`` (``r_max`` the largest grain radius,
  plus a gap of :data:`START_GAP_RADII` smallest radii): every grain whose centre is inside the
  core lies inside the membrane, none overlaps a wall. The cell then consolidates to sigma3 and
  shears as the poured cylinder does (same servo law, phases and checks).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from regomech.errors import ConfigError, EngineError
from regomech.experiments.fill import DUMP_NAME, load_bed, solid_fraction_field
from regomech.io.dump import read_dump
from regomech.study.models import Study
from regomech.study.rigs import core_fit_problems, core_placement
from regomech.util import write_text_atomic

if TYPE_CHECKING:
    from regomech.experiments.triaxial import CellPlan

CORE_DATA = "core.data"
CORE_RECORD = "core.json"
#: Gap between the outermost possible grain and the membrane / platens at the start, in smallest radii.
START_GAP_RADII = 0.05
#: Solid fraction assumed for a core's expected grain count before it is cut (a poured bed's ~0.58-0.62).
EXPECTED_SOLID_FRACTION = 0.6
#: Grid spacing of the bed's density sampled in the core cylinder, in smallest radii.
GRID_SPACING_RADII = 0.4
BOUNDARY_RULE = (
    "centre inside: a grain is in the core when its centre lies inside the core cylinder (r_xy <= R and "
    "z_base <= z <= z_base + H); grains cut by the boundary are kept or left out whole"
)


@dataclass(frozen=True)
class Core:
    """The grains of one core (cell coordinates) and its record (``core.json``)."""

    atoms: pd.DataFrame  # x_m, y_m, z_m, radius_m, mass_kg; the core's axis is the z axis, mid-height z = 0
    record: dict[str, Any]


def cell_envelope(study: Study) -> tuple[float, float]:
    """(initial stave apothem, initial platen gap) of a core's cell: ``R + r_max`` and ``H + 2 r_max``,
    plus the start gap, so no grain whose centre is inside the core touches a wall."""
    tri = study.triaxial
    reach = study.grains.max_radius_m() + START_GAP_RADII * study.grains.min_radius_m()
    _, height, _ = core_placement(study)
    return 0.5 * tri.sample_width_m + reach, height + 2.0 * reach


def _bed_density_in_cylinder(
    soil: pd.DataFrame, density: float, centre: np.ndarray, radius: float, z0: float, z1: float, spacing: float
) -> tuple[float, int]:
    """Volume-averaged bulk density of the bed inside the cylinder (grid sampling), and the samples used."""
    lo = np.array([centre[0] - radius, centre[1] - radius, z0])
    hi = np.array([centre[0] + radius, centre[1] + radius, z1])
    pts, owner = solid_fraction_field(soil, lo, hi, spacing)
    inside = np.hypot(pts[:, 0] - centre[0], pts[:, 1] - centre[1]) <= radius
    if not inside.any():
        return float("nan"), 0
    return float((owner[inside] >= 0).mean() * density), int(inside.sum())


def take_core(study: Study, bed_dir: Path) -> Core:
    """Cut the core of ``study`` out of the finished fill in ``bed_dir``.

    Raises EngineError when there is no finished fill, ConfigError (naming the field) when the core
    does not fit below the bed's measured surface or holds fewer grains than a specimen needs.
    """
    bed_dir = Path(bed_dir)
    bed = load_bed(bed_dir)
    problems = core_fit_problems(study, surface_height_m=float(bed["surface_height_m"]))
    if problems:
        raise ConfigError("; ".join(problems))
    tri = study.triaxial
    radius = 0.5 * tri.sample_width_m
    base, height, clearance = core_placement(study)
    centre = np.array([tri.core.centre_x_m, tri.core.centre_y_m])
    atoms = read_dump(bed_dir / DUMP_NAME)
    atoms = atoms[atoms["step"] == atoms["step"].max()]
    soil = atoms[atoms["type"] == 1].reset_index(drop=True)
    xyz = soil[["x_m", "y_m", "z_m"]].to_numpy()
    rad = soil["radius_m"].to_numpy()
    r_xy = np.hypot(xyz[:, 0] - centre[0], xyz[:, 1] - centre[1])
    z0, z1 = base, base + height
    keep = (r_xy <= radius) & (xyz[:, 2] >= z0) & (xyz[:, 2] <= z1)
    # grains cut by the boundary: kept ones that stick out, left-out ones that reach in
    sticks_out = keep & ((r_xy + rad > radius) | (xyz[:, 2] - rad < z0) | (xyz[:, 2] + rad > z1))
    d_side = np.maximum(r_xy - radius, 0.0)
    d_end = np.maximum(np.maximum(z0 - xyz[:, 2], xyz[:, 2] - z1), 0.0)
    reaches_in = ~keep & (np.hypot(d_side, d_end) < rad)
    n = int(keep.sum())
    if n < 50:
        raise ConfigError(
            f"triaxial.sample_width_m = {tri.sample_width_m:.4g} m: the core holds only {n} grains (at least 50 "
            "are needed for a specimen); take a wider core"
        )
    core = soil.loc[keep, ["x_m", "y_m", "z_m", "radius_m", "mass_kg"]].reset_index(drop=True)
    core["x_m"] -= centre[0]
    core["y_m"] -= centre[1]
    core["z_m"] -= 0.5 * (z0 + z1)
    rho_p = study.grains.density_kgm3
    mass = float((rho_p * 4.0 / 3.0 * math.pi * rad[keep] ** 3).sum())
    volume = math.pi * radius**2 * height
    rho_core = mass / volume
    rho_bed = float(bed["bulk_density_kgm3"])
    rho_local, n_samples = _bed_density_in_cylinder(
        soil, rho_p, centre, radius, z0, z1, GRID_SPACING_RADII * study.grains.min_radius_m()
    )
    r0, h0 = cell_envelope(study)
    layers = bed.get("layers") or [{}]
    record = {
        "specimen": "core",
        "bed": str(bed_dir),
        "bed_fill_key": bed.get("fill_key"),
        "boundary_rule": BOUNDARY_RULE,
        "centre_xy_m": centre.tolist(),
        "z_range_m": [z0, z1],
        "radius_m": radius,
        "height_m": height,
        "clearance_m": clearance,
        "bed_surface_height_m": float(bed["surface_height_m"]),
        "n_grains": n,
        "mass_kg": mass,
        "core_volume_m3": volume,
        "core_bulk_density_kgm3": rho_core,
        "core_bulk_density_definition": "grain mass (centre-inside grains) / core cylinder volume pi R^2 H",
        "bed_bulk_density_kgm3": rho_bed,
        "bed_bulk_density_from": "fill/bed.json bulk_density_kgm3 (grid sampling of the bed's central region)",
        "bed_target_bulk_density_kgm3": layers[0].get("target_bulk_density_kgm3"),
        "density_ratio_core_to_bed": rho_core / rho_bed,
        "bed_bulk_density_in_core_kgm3": rho_local,
        "bed_bulk_density_in_core_from": f"grid sampling inside the core cylinder ({n_samples} points), cut grains by their part inside",
        "centre_rule_effect": rho_core / rho_local - 1.0,
        "grains_cut_kept": int(sticks_out.sum()),
        "grains_cut_left_out": int(reaches_in.sum()),
        "solid_fraction": rho_core / rho_p,
        "particle_density_kgm3": rho_p,
        "cell_start": {
            "stave_apothem_m": r0,
            "platen_gap_m": h0,
            "rule": "staves at R + r_max and platens at +-(H/2 + r_max) (+ a gap of "
                    f"{START_GAP_RADII:g} smallest radii): no cored grain touches a wall",
            "bulk_density_kgm3": mass / (study.triaxial.cylinder.staves * r0**2 * math.tan(math.pi / study.triaxial.cylinder.staves) * h0),
        },
    }
    return Core(atoms=core, record=record)


def write_core_data(core: Core, plan: "CellPlan", path: Path, n_types: int) -> Path:
    """The core's grains as a LIGGGHTS data file (atom_style granular: ``id type diameter density x y z``),
    in the box of ``plan``; refuses a grain outside the cell's start envelope."""
    a = core.atoms
    reach_xy = np.hypot(a["x_m"], a["y_m"]) + a["radius_m"]
    reach_z = np.abs(a["z_m"]) + a["radius_m"]
    if reach_xy.max() > plan.radius_m or reach_z.max() > 0.5 * plan.height_m:
        raise EngineError(f"core grains reach outside the cell's start envelope (apothem {plan.radius_m:.4g} m)")
    lo, hi = plan.domain[0::2], plan.domain[1::2]
    rho = float(core.record["particle_density_kgm3"])
    lines = [
        f"LIGGGHTS data file: core of {len(a)} grains from {core.record['bed']} (regomech.experiments.triaxial_core)",
        "",
        f"{len(a)} atoms",
        f"{n_types} atom types",
        "",
        f"{lo[0]!r} {hi[0]!r} xlo xhi",
        f"{lo[1]!r} {hi[1]!r} ylo yhi",
        f"{lo[2]!r} {hi[2]!r} zlo zhi",
        "",
        "Atoms",
        "",
    ]
    for k, (x, y, z, r) in enumerate(zip(a["x_m"], a["y_m"], a["z_m"], a["radius_m"]), start=1):
        lines.append(f"{k} 1 {2.0 * float(r)!r} {rho!r} {float(x)!r} {float(y)!r} {float(z)!r}")
    return write_text_atomic(Path(path), "\n".join(lines) + "\n")
