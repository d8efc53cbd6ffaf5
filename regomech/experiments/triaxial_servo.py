"""The triaxial cell's servo law, its constants, and the checks of a study against them.

Split from :mod:`regomech.experiments.triaxial` (module size); that module re-exports every
name here. ``servo.json`` logs :func:`servo_record`.

Servo law
---------
Lateral walls (``mesh/surface/stress/servo``, ``ctrlPV force``, LIGGGHTS' PID branch): with
``F_n`` the grains' force on a wall along its outward normal and ``A(t)`` the face area
from the current wall positions, the error ``e = sigma3 A - F_n`` (N) drives the wall's
outward velocity ``v_n = -vel_max (kp e + ki int e dt) / (sigma3 A)``, clipped to
``|v_n| <= vel_max``, with anti-windup (the integral is reset to the saturated output
when clipped). The target ``-sigma3 A`` is an equal-style variable re-evaluated every step
so the walls hold a stress, not a force, while the sample deforms. A proportional-only
servo would leave a steady error during shear (the walls must keep moving, which needs
an error); the integral term removes it.

Platens (``mesh/surface/stress`` + ``move/mesh linear/variable``; a servo mesh cannot be
driven at a constant rate): during consolidation and rest each platen moves inward at
``clip(g vel_max e_z, +-vel_max)`` with ``e_z = (sigma3 A_z - F_z) / (sigma3 A_z)``; a
velocity proportional to the error is an integrating controller of the position, so it
settles with no steady error on a sample at rest. During shear each platen moves inward
at ``rate H0 / 2`` (``rate = axial_strain_rate_per_s``, ``H0`` the height at the start of
shear), i.e. a constant engineering axial strain rate.

Every wall speed must stay below ``skin / (2 dt)`` (LIGGGHTS' neighbour-list limit for
moving meshes); :func:`check_servo` refuses a study that breaks it before anything runs.
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

from regomech.errors import ConfigError
from regomech.experiments import triaxial_cylinder as cyl
from regomech.experiments.decks import neighbor_skin_m
from regomech.experiments.materials import MaterialTables, material_tables
from regomech.study.models import Study

if TYPE_CHECKING:
    from regomech.experiments.triaxial import CellPlan

__all__ = ["CELL_WALL_FRICTION", "PLATEN_GAIN", "SERVO_LAW", "WALL_OVERSIZE", "cell_materials", "cell_study",
           "check_servo", "servo_record"]

# Wall friction of the cell (sliding and rolling): frictionless, see the module docstring.
CELL_WALL_FRICTION = 0.0
# Each wall rectangle spans this multiple of the initial sample face, so walls overlap at the
# box edges at every strain (lateral walls move out by a few % at most, platens only move in).
WALL_OVERSIZE = 1.6
# Platen servo gain: fraction of vel_max per 100 % stress error (consolidation and rest).
PLATEN_GAIN = 1.0

SERVO_LAW = {
    "lateral_walls": (
        "LIGGGHTS mesh/surface/stress/servo, ctrlPV force, PID branch: e = sigma3*A(t) - F_n [N], "
        "F_n = grain force on the wall along its outward normal, A(t) = current face area from the "
        "wall positions; outward wall velocity v_n = -vel_max*(kp*e + ki*integral(e dt))/(sigma3*A), "
        "clipped to |v_n| <= vel_max with anti-windup; target re-evaluated every step"
    ),
    "platens_consolidation": (
        "move/mesh linear/variable: inward speed = clip(gain*vel_max*e_z, -vel_max, vel_max), "
        "e_z = (sigma3*A_z - F_z)/(sigma3*A_z), forces one step old"
    ),
    "platens_shear": "constant inward speed rate*H0/2 per platen (constant engineering axial strain rate)",
    "stress_measurement": (
        "sigma_ii = mean of the two opposite walls' normal forces / current face area; "
        "sigma3_meas = (sigma_xx + sigma_yy)/2, sigma1 = sigma_zz; recorded by fix print, which "
        "never prints on a run's setup step (where mesh stress totals are doubled)"
    ),
}


def cell_study(study: Study) -> Study:
    """The study as the cell sees it: layers dropped (one soil type), frictionless walls."""
    return study.model_copy(
        update={
            "bed": study.bed.model_copy(update={"layers": ()}),
            "contact": study.contact.model_copy(update={"wall_friction": CELL_WALL_FRICTION}),
        }
    )


def _smooth_walls(mat: MaterialTables) -> MaterialTables:
    """Zero sliding and rolling friction of every grain-wall pair (the cell's walls are smooth)."""
    n, w = mat.n_types, mat.wall_type - 1
    fric = list(mat.friction)
    roll = list(mat.rolling_friction)
    for i in range(n):
        for j in range(n):
            if i == w or j == w:
                fric[i * n + j] = CELL_WALL_FRICTION
                roll[i * n + j] = CELL_WALL_FRICTION
    return dataclasses.replace(mat, friction=fric, rolling_friction=roll)


def cell_materials(study: Study, friction: float | None = None) -> MaterialTables:
    """Material table of the cell: type 1 soil, type 2 walls; ``friction`` overrides soil-soil."""
    cs = cell_study(study)
    return _smooth_walls(material_tables(cs, friction_override=None if friction is None else [friction]))


def check_servo(study: Study) -> dict[str, float]:
    """Refuse wall speeds the engine's neighbour lists cannot follow: every wall must move less
    than half the skin per step (vel < skin / (2 dt)). Returns dt, skin and the limit."""
    cs = cell_study(study)
    dt = cs.dt_s("triaxial")
    skin = neighbor_skin_m(cs)
    limit = skin / (2.0 * dt)
    tri = study.triaxial
    vmax = tri.servo.vel_max_ms
    if not vmax < limit:
        raise ConfigError(
            f"triaxial.servo.vel_max_ms = {vmax:.6g} m/s must be below skin/(2 dt) = {limit:.6g} m/s "
            f"(skin {skin:.4g} m, dt {dt:.4g} s): walls moving faster outrun the neighbour lists; "
            f"allowed range (0, {limit:.6g}) m/s"
        )
    height = tri.height_to_width * tri.sample_width_m
    v_platen = 0.5 * tri.axial_strain_rate_per_s * height
    if not v_platen < limit:
        raise ConfigError(
            f"triaxial.axial_strain_rate_per_s = {tri.axial_strain_rate_per_s:.6g} 1/s moves each platen at "
            f"{v_platen:.6g} m/s, not below skin/(2 dt) = {limit:.6g} m/s; allowed range "
            f"(0, {2 * limit / height:.6g}) 1/s"
        )
    if len(tri.confining_pressures_Pa) < 2:
        raise ConfigError(
            "triaxial.confining_pressures_Pa: a Mohr-Coulomb fit needs at least two confining "
            f"pressures, got {list(tri.confining_pressures_Pa)}"
        )
    return {"dt_s": dt, "skin_m": skin, "vel_limit_ms": limit}


def servo_record(study: Study, plans: list[CellPlan]) -> dict[str, Any]:
    """What ``servo.json`` logs: the control law, its gains and the limits they were checked against."""
    tri = study.triaxial
    limits = check_servo(study)
    dt = limits["dt_s"]
    out: dict[str, Any] = {
        "cell": tri.cell,
        "law": SERVO_LAW if tri.cell == "cube" else cyl.SERVO_LAW_CYLINDER,
        "lateral": {
            "kp": tri.servo.kp,
            "ki_per_s": tri.servo.ki,
            "kd": 0.0,
            "vel_max_ms": tri.servo.vel_max_ms,
            "target": "-sigma3 * A(t), A from current wall positions",
        },
        "platens": {
            "gain": PLATEN_GAIN,
            "vel_max_ms": tri.servo.vel_max_ms,
            "shear_speed_nominal_ms": 0.5 * tri.axial_strain_rate_per_s * tri.height_to_width * tri.sample_width_m,
        },
        "axial_strain_rate_per_s": tri.axial_strain_rate_per_s,
        "dt_s": dt,
        "skin_m": limits["skin_m"],
        "vel_limit_ms": limits["vel_limit_ms"],
        "wall_friction": CELL_WALL_FRICTION,
        "wall_rolling_friction": CELL_WALL_FRICTION,
        "consolidation_friction": tri.consolidation_friction,
        "phases_s": {
            "consolidation": plans[0].consolidation_steps * dt if plans else None,
            "rest": plans[0].rest_steps * dt if plans else None,
            "shear": plans[0].shear_steps * dt if plans else None,
        },
        "print_every_steps": plans[0].print_every if plans else None,
        "tests": [{"tag": p.tag, "sigma3_Pa": p.sigma3_Pa} for p in plans],
    }
    if tri.cell == "cylinder":
        out["cylinder"] = {
            "staves": tri.cylinder.staves,
            "radius_m": 0.5 * tri.sample_width_m,
            "stave_width_factor": WALL_OVERSIZE,
            "roundness_tolerance": tri.cylinder.roundness_tolerance,
            "radial_stress_worst_band": tri.cylinder.radial_stress_worst_band,
        }
    return out
