"""A triaxial cell's results: the shear curve (stresses from the wall forces, strains from the wall
positions) and the cell report (servo error, inertial number, grains)."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from regomech.study.models import Study
from regomech.errors import ParseError
from regomech.analysis.contact import inertial_number

if TYPE_CHECKING:  # the cell's plan is made by regomech.experiments.triaxial, which imports this module
    from regomech.experiments.triaxial import CellPlan


#: Columns of ``curves.csv``, one row per history sample of each cell.
CURVE_COLUMNS = (
    "sigma3_Pa", "time_s", "axial_strain", "volumetric_strain", "sigma1_Pa", "sigma3_meas_Pa",
    "deviator_stress_Pa", "mean_stress_Pa", "void_ratio", "inertial_number",
    "lateral_stress_error", "sigma_xx_Pa", "sigma_yy_Pa", "height_m", "volume_m3",
)


def shear_curve(
    hist: pd.DataFrame, plan: CellPlan, study: Study, solid_volume_m3: float
) -> pd.DataFrame:
    """Curves of one test from its wall history (shear rows), in the ``mohr_coulomb`` convention.

    Strains are engineering strains from the consolidated state at the start of shear
    (compression and contraction positive); stresses are wall forces over current face
    areas, opposite walls averaged; ``time_s`` is time since the start of the test.
    """
    h = shear_rows(hist, plan)
    lx = (h["Xp"] - h["Xm"]).to_numpy()
    ly = (h["Yp"] - h["Ym"]).to_numpy()
    lz = (h["Zp"] - h["Zm"]).to_numpy()
    ax, ay, az = ly * lz, lx * lz, lx * ly
    sxx = 0.5 * (h["Fxp"] + h["Fxm"]).to_numpy() / ax
    syy = 0.5 * (h["Fyp"] + h["Fym"]).to_numpy() / ay
    szz = 0.5 * (h["Fzp"] + h["Fzm"]).to_numpy() / az
    cols = curve_columns(h, plan, study, solid_volume_m3, lz, lx * ly * lz, szz, 0.5 * (sxx + syy))
    cols.update(sigma_xx_Pa=sxx, sigma_yy_Pa=syy)
    return pd.DataFrame(cols, columns=list(CURVE_COLUMNS))


def shear_rows(hist: pd.DataFrame, plan: CellPlan) -> pd.DataFrame:
    """The history rows from the start of shear on (ParseError if that row is missing)."""
    h = hist[hist["step"] >= plan.shear_start_step].reset_index(drop=True)
    if len(h) < 3 or int(h["step"].iloc[0]) != plan.shear_start_step:
        raise ParseError(
            f"history of test sigma3={plan.sigma3_Pa:g} Pa has no row at the start of shear (step {plan.shear_start_step})"
        )
    return h


def curve_columns(
    h: pd.DataFrame, plan: CellPlan, study: Study, solid_volume_m3: float,
    height_m: np.ndarray, volume_m3: np.ndarray, sigma1_Pa: np.ndarray, sigma3_meas_Pa: np.ndarray,
) -> dict[str, Any]:
    """The :data:`CURVE_COLUMNS` of a cell of any shape from its height, volume and the two
    measured principal stresses (``sigma_xx_Pa``, ``sigma_yy_Pa`` NaN: a cube sets them)."""
    s3 = plan.sigma3_Pa
    p = (sigma1_Pa + 2.0 * sigma3_meas_Pa) / 3.0
    d_mean = 2.0 * study.grains.mean_radius_m()
    rho = study.grains.density_kgm3
    with np.errstate(divide="ignore", invalid="ignore"):
        inertial = np.where(p > 0, inertial_number(study.triaxial.axial_strain_rate_per_s, d_mean, rho,
                                                   np.where(p > 0, p, 1.0)), np.nan)
    return {
        "sigma3_Pa": s3,
        "time_s": h["step"].to_numpy() * plan.dt_s,
        "axial_strain": 1.0 - height_m / height_m[0],
        "volumetric_strain": 1.0 - volume_m3 / volume_m3[0],
        "sigma1_Pa": sigma1_Pa,
        "sigma3_meas_Pa": sigma3_meas_Pa,
        "deviator_stress_Pa": sigma1_Pa - sigma3_meas_Pa,
        "mean_stress_Pa": p,
        "void_ratio": volume_m3 / solid_volume_m3 - 1.0,
        "inertial_number": inertial,
        "lateral_stress_error": sigma3_meas_Pa / s3 - 1.0,
        "sigma_xx_Pa": np.nan,
        "sigma_yy_Pa": np.nan,
        "height_m": height_m,
        "volume_m3": volume_m3,
    }


def grain_counts(plan: CellPlan, screen: dict[str, Any], hist: pd.DataFrame) -> dict[str, int]:
    """The test's grain counts; a grain is lost if it left the cell at any history row."""
    n_lost = int(screen["inserted"] - screen["final_n"])
    return {
        "n_grains": int(screen["final_n"]),
        "inserted_grains": int(screen["inserted"]),
        "expected_grains": plan.expected_grains,
        "lost_grains": max(n_lost, int(screen["inserted"]) - int(hist["n"].min())),
    }


def shear_stats(study: Study, curve: pd.DataFrame) -> dict[str, Any]:
    """Shear-phase rate, inertial number and lateral (radial) stress error against the band; the
    first curve row is the rest state and is left out."""
    tri = study.triaxial
    err = curve["lateral_stress_error"].to_numpy()[1:]
    mean_err = float(np.mean(err))
    return {
        "strain_rate_per_s": tri.axial_strain_rate_per_s,
        "platen_speed_ms": 0.5 * tri.axial_strain_rate_per_s * float(curve["height_m"].iloc[0]),
        "inertial_number_mean": float(inertial_number(
            tri.axial_strain_rate_per_s, 2.0 * study.grains.mean_radius_m(),
            study.grains.density_kgm3, float(curve["mean_stress_Pa"].iloc[1:].mean()),
        )),
        "inertial_number_max": float(np.nanmax(curve["inertial_number"].to_numpy()[1:])),
        "inertial_number_definition": "I = rate * d_mean * sqrt(rho_p / p), p = mean stress (mean over shear for _mean)",
        "lateral_stress_error_mean": mean_err,
        "lateral_stress_error_mean_abs": float(np.mean(np.abs(err))),
        "lateral_stress_error_max_abs": float(np.max(np.abs(err))),
        "lateral_stress_error_std": float(np.std(err)),
        "lateral_stress_band": tri.lateral_stress_band,
        "within_band": bool(abs(mean_err) <= tri.lateral_stress_band),
    }


def run_steps(plan: CellPlan, wall_s: float) -> dict[str, Any]:
    """The test's time step, phase step counts and wall time."""
    return {
        "dt_s": plan.dt_s,
        "steps": {
            "consolidation": plan.consolidation_steps,
            "rest": plan.rest_steps,
            "shear": plan.shear_steps,
            "print_every": plan.print_every,
        },
        "wall_s": wall_s,
    }


def cell_report(
    plan: CellPlan, study: Study, hist: pd.DataFrame, curve: pd.DataFrame, screen: dict[str, Any],
    solid_volume: float, wall_s: float, run_dir: Path,
) -> dict[str, Any]:
    cons = screen["consolidated"]
    v0 = float(curve["volume_m3"].iloc[0])
    return {
        "tag": plan.tag,
        "sigma3_Pa": plan.sigma3_Pa,
        "run_dir": str(run_dir),
        **grain_counts(plan, screen, hist),
        "inserted_solid_fraction": solid_volume / (plan.width_m**2 * plan.height_m),
        "consolidated": {
            "solid_fraction": solid_volume / v0,
            "void_ratio": v0 / solid_volume - 1.0,
            "height_m": float(curve["height_m"].iloc[0]),
            "volume_m3": v0,
            "sigma_xx_Pa": cons["sigma_xx_Pa"],
            "sigma_yy_Pa": cons["sigma_yy_Pa"],
            "sigma_zz_Pa": cons["sigma_zz_Pa"],
        },
        "shear": {
            **shear_stats(study, curve),
            "final_axial_strain": float(curve["axial_strain"].iloc[-1]),
        },
        **run_steps(plan, wall_s),
    }


