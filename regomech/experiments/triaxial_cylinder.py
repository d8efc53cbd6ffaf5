"""The cylindrical triaxial cell (``triaxial.cell = "cylinder"``): stave geometry, its history,
the shear curve and the cell report.

Method
------
The specimen is a polygonal cylinder: ``N = triaxial.cylinder.staves`` planar staves around
the z axis, stave ``k`` in the plane ``n_k . x = r_k`` with the outward normal
``n_k = (cos t_k, sin t_k, 0)``, ``t_k = 2 pi k / N``, closed by two platens (as in the cube).
Each stave is one LIGGGHTS ``mesh/surface/stress/servo`` wall with ``axis n_k``: a servo moves
its mesh along that axis only, so ``r_k`` (its centre projected on ``n_k``) is the stave's
whole state. Each stave reaches ``R0 (tan(pi/N) + STAVE_CORNER_ALLOWANCE)`` either side of its
centre (``R0`` the initial apothem): neighbours cross each other outside the specimen (meshes
do not interact), so the membrane has no gap at the corners while the corner, where the two
planes meet, lies on both staves. The corner moves along a stave as the radii differ
(``s = (r_(k+1) - r_k cos a) / sin a`` from the stave's centre) and as the specimen drifts;
the smallest remaining overlap over the test is recorded and checked (``corner_margin_min_m``
must stay positive), and the final grains are checked to lie inside every stave's plane.
(The cube's 1.6 x the side was too narrow: 16 staves opened a corner gap during consolidation
and lost grains.)

Servo law: with ``F_k`` the grains' force on stave ``k`` along ``n_k`` and
``A_k = L_k H`` its face area in the current polygon, ``L_k = (r_(k+1) + r_(k-1) - 2 r_k cos a)
/ sin a`` (``a = 2 pi / N``, exact for any radii, the side between the two neighbours' planes)
and ``H`` the platen gap, the error ``e_k = sigma3 A_k - F_k`` drives the stave's outward speed
``v_k = -vel_max (kp e_k + ki int e_k dt) / (sigma3 A_k)`` (LIGGGHTS' PID branch, clipped to
``+-vel_max``, anti-windup), the target ``-sigma3 A_k`` re-evaluated every step: the cube's
law on each stave. Platens: the cube's law with ``A_z`` the polygon's area.

Measurements: radial stress ``sigma_r = sum F_k / sum A_k`` (the mean normal traction on the
membrane); volume ``= A_z H`` with ``A_z = sum r_k L_k / 2`` (the membrane polygon, not a
bounding box); radius = mean apothem ``R = mean r_k``; out-of-roundness = the spread
``(max - min) / R`` of the radii about the polygon's best-fit centre, ``r_k - (a cos t_k + b sin
t_k)`` with ``a, b = (2/N) sum r_k (cos t_k, sin t_k)`` (a rigid drift of the whole specimen
is reported as ``centre_offset_m``, not as out-of-roundness).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from regomech.study.models import Study
from regomech.experiments.triaxial_report import CURVE_COLUMNS, curve_columns, grain_counts, run_steps, shear_rows, shear_stats

if TYPE_CHECKING:  # the plan is made by regomech.experiments.triaxial, which imports this module
    from regomech.experiments.triaxial import CellPlan

#: Extra columns of ``curves.csv`` for the cylinder (``sigma_xx_Pa``/``sigma_yy_Pa`` are NaN there).
CYLINDER_COLUMNS = (
    "radius_m", "out_of_roundness", "centre_offset_m", "stave_stress_error_max_abs",
)

SERVO_LAW_CYLINDER = {
    "staves": (
        "N planar staves, stave k in the plane n_k.x = r_k, n_k = (cos t_k, sin t_k, 0), t_k = 2 pi k/N; "
        "LIGGGHTS mesh/surface/stress/servo, ctrlPV force, axis n_k, PID branch: e_k = sigma3*A_k(t) - F_k [N], "
        "F_k = grain force on stave k along n_k, A_k = L_k*H, L_k = (r_(k+1) + r_(k-1) - 2 r_k cos a)/sin a "
        "(a = 2 pi/N, the side of the current polygon), H = platen gap; outward stave velocity "
        "v_k = -vel_max*(kp*e_k + ki*integral(e_k dt))/(sigma3*A_k), clipped to |v_k| <= vel_max with "
        "anti-windup; target re-evaluated every step"
    ),
    "platens_consolidation": (
        "move/mesh linear/variable: inward speed = clip(gain*vel_max*e_z, -vel_max, vel_max), "
        "e_z = (sigma3*A_z - F_z)/(sigma3*A_z), A_z = polygon area sum(r_k L_k)/2, forces one step old"
    ),
    "platens_shear": "constant inward speed rate*H0/2 per platen (constant engineering axial strain rate)",
    "stress_measurement": (
        "sigma_r = sum_k F_k / sum_k A_k (sigma3_meas), sigma1 = mean platen force / A_z; volume = A_z*H "
        "(membrane polygon); recorded by fix print, which never prints on a run's setup step"
    ),
    "roundness": (
        "out_of_roundness = (max - min of r_k - a cos t_k - b sin t_k) / mean r_k, (a, b) = (2/N) sum r_k "
        "(cos t_k, sin t_k) the best-fit centre (its norm is centre_offset_m)"
    ),
}


#: Tangential reach of a stave beyond the regular polygon's half side, in initial apothems.
STAVE_CORNER_ALLOWANCE = 0.5


def stave_half_width(radius_m: float, n: int) -> float:
    """Half width of each stave rectangle (tangential reach from its centre)."""
    return radius_m * (math.tan(math.pi / n) + STAVE_CORNER_ALLOWANCE)


def stave_names(n: int) -> list[str]:
    return [f"w{k}" for k in range(n)]


def stave_angles(n: int) -> np.ndarray:
    return 2.0 * math.pi * np.arange(n) / n


def history_columns(n: int) -> tuple[str, ...]:
    names = stave_names(n)
    return ("step", "phase", *(f"R{s}" for s in names), *(f"F{s}" for s in names), "Zp", "Zm", "Fzp", "Fzm", "n", "ke")


def polygon_area(radius_m: float, n: int) -> float:
    """Area of the regular N-gon of apothem ``radius_m`` (the specimen's cross-section at the start)."""
    return n * radius_m**2 * math.tan(math.pi / n)


def stave_rectangles(radius_m: float, height_m: float, n: int, oversize: float) -> dict[str, dict[str, Any]]:
    """Corners, normal hint (towards the specimen), outward axis and centre of the N staves."""
    half_w = stave_half_width(radius_m, n)
    half_h = oversize * 0.5 * height_m
    out: dict[str, dict[str, Any]] = {}
    for name, t in zip(stave_names(n), stave_angles(n)):
        nrm = np.array([math.cos(t), math.sin(t), 0.0])
        tan = np.array([-math.sin(t), math.cos(t), 0.0])
        c = radius_m * nrm
        ez = np.array([0.0, 0.0, 1.0])
        corners = np.array([c + sa * half_w * tan + sb * half_h * ez for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        out[name] = {"corners": corners, "hint": -nrm, "axis": nrm, "centre": c}
    return out


def polygon_sides(r: np.ndarray) -> np.ndarray:
    """Sides L_k of the polygon of stave radii ``r`` (rows x N), between the neighbours' planes."""
    n = r.shape[-1]
    a = 2.0 * math.pi / n
    return (np.roll(r, -1, axis=-1) + np.roll(r, 1, axis=-1) - 2.0 * r * math.cos(a)) / math.sin(a)


def corner_margin(r: np.ndarray, half_width_m: float) -> np.ndarray:
    """Smallest overlap left at any corner of each row of radii ``r``: the stave half width minus
    the farthest corner's distance from a stave's centre (negative: a gap at that corner)."""
    n = r.shape[-1]
    a = 2.0 * math.pi / n
    s_plus = (np.roll(r, -1, axis=-1) - r * math.cos(a)) / math.sin(a)
    s_minus = (r * math.cos(a) - np.roll(r, 1, axis=-1)) / math.sin(a)
    reach = np.maximum(np.abs(s_plus), np.abs(s_minus)).max(axis=-1)
    return np.asarray(half_width_m - reach)


def grains_outside(xyz: np.ndarray, r_final: np.ndarray) -> int:
    """Grains whose centre lies outside any stave's plane ``n_k . x = r_k`` (leaked past the membrane)."""
    t = stave_angles(r_final.shape[-1])
    proj = xyz[:, 0:1] * np.cos(t) + xyz[:, 1:2] * np.sin(t)
    return int(np.count_nonzero((proj > r_final).any(axis=1)))


def roundness(r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean radius, out-of-roundness, centre offset) of each row of stave radii ``r``."""
    n = r.shape[-1]
    t = stave_angles(n)
    a = 2.0 / n * (r * np.cos(t)).sum(axis=-1)
    b = 2.0 / n * (r * np.sin(t)).sum(axis=-1)
    rho = r - a[:, None] * np.cos(t) - b[:, None] * np.sin(t)
    mean = r.mean(axis=-1)
    return mean, (rho.max(axis=-1) - rho.min(axis=-1)) / mean, np.hypot(a, b)


def cylinder_curve(hist: pd.DataFrame, plan: "CellPlan", study: Study, solid_volume_m3: float) -> pd.DataFrame:
    """Shear curve of one cylinder test (the cube's columns plus :data:`CYLINDER_COLUMNS`)."""
    s3 = plan.sigma3_Pa
    h = shear_rows(hist, plan)
    names = stave_names(plan.staves)
    r = h[[f"R{s}" for s in names]].to_numpy()
    f = h[[f"F{s}" for s in names]].to_numpy()
    sides = polygon_sides(r)
    lz = (h["Zp"] - h["Zm"]).to_numpy()
    area = 0.5 * (r * sides).sum(axis=1)
    srr = f.sum(axis=1) / (sides.sum(axis=1) * lz)
    stave_err = np.abs(f / (sides * lz[:, None]) / s3 - 1.0).max(axis=1)
    szz = 0.5 * (h["Fzp"] + h["Fzm"]).to_numpy() / area
    mean_r, oor, offset = roundness(r)
    cols = curve_columns(h, plan, study, solid_volume_m3, lz, area * lz, szz, srr)
    cols.update(radius_m=mean_r, out_of_roundness=oor, centre_offset_m=offset, stave_stress_error_max_abs=stave_err)
    return pd.DataFrame(cols, columns=[*CURVE_COLUMNS, *CYLINDER_COLUMNS])


def cylinder_report(
    plan: "CellPlan", study: Study, hist: pd.DataFrame, curve: pd.DataFrame, screen: dict[str, Any],
    solid_volume: float, wall_s: float, run_dir: Path,
) -> dict[str, Any]:
    """The cylinder's per-test record: the cube's fields plus the radial-stress and roundness checks."""
    tri = study.triaxial
    cyl = tri.cylinder
    worst_band, tol = cyl.radial_stress_worst_band, cyl.roundness_tolerance
    cons = screen["consolidated"]
    v0 = float(curve["volume_m3"].iloc[0])
    shear = shear_stats(study, curve)
    worst = shear["lateral_stress_error_max_abs"]
    oor = curve["out_of_roundness"].to_numpy()
    oor_max = float(np.max(oor))
    # roundness over the whole test (consolidation included) from every history row
    r_all = hist[[f"R{s}" for s in stave_names(plan.staves)]].to_numpy()
    _, oor_all, _ = roundness(r_all)
    margin = corner_margin(r_all, stave_half_width(plan.radius_m, plan.staves))
    return {
        "tag": plan.tag,
        "cell": "cylinder",
        "staves": plan.staves,
        "sigma3_Pa": plan.sigma3_Pa,
        "run_dir": str(run_dir),
        **grain_counts(plan, screen, hist),
        "inserted_solid_fraction": solid_volume / (polygon_area(plan.radius_m, plan.staves) * plan.height_m),
        "consolidated": {
            "solid_fraction": solid_volume / v0,
            "void_ratio": v0 / solid_volume - 1.0,
            "height_m": float(curve["height_m"].iloc[0]),
            "radius_m": float(curve["radius_m"].iloc[0]),
            "volume_m3": v0,
            "volume_from": "membrane polygon area x platen gap",
            "sigma_r_Pa": cons["sigma_r_Pa"],
            "sigma_zz_Pa": cons["sigma_zz_Pa"],
            "out_of_roundness": float(oor[0]),
        },
        "shear": {
            **shear,
            "radial_stress_worst_band": worst_band,
            "worst_within_band": bool(worst <= worst_band),
            "stave_stress_error_max_abs": float(np.max(curve["stave_stress_error_max_abs"].to_numpy()[1:])),
            "stave_stress_error_mean_abs": float(np.mean(curve["stave_stress_error_max_abs"].to_numpy()[1:])),
            "out_of_roundness_max": oor_max,
            "out_of_roundness_mean": float(np.mean(oor)),
            "out_of_roundness_max_whole_test": float(np.max(oor_all)),
            "out_of_roundness_growth": oor_max - float(oor[0]),
            "roundness_tolerance": tol,
            "round_within_tolerance": bool(oor_max <= tol),
            "centre_offset_max_m": float(np.max(curve["centre_offset_m"].to_numpy())),
            "stave_half_width_m": stave_half_width(plan.radius_m, plan.staves),
            "corner_margin_min_m": float(np.min(margin)),
            "corners_closed": bool(np.min(margin) > 0.0),
            "radius_change": float(curve["radius_m"].iloc[-1] / curve["radius_m"].iloc[0] - 1.0),
            "final_axial_strain": float(curve["axial_strain"].iloc[-1]),
        },
        **run_steps(plan, wall_s),
    }
