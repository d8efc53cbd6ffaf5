"""Contact physics of Hertz grains: time scales, overlaps and the inertial number (formulas only).

Grains of radius r, density rho, Young's modulus E, Poisson ratio nu; two equal smallest grains in
contact: R* = r/2, m* = m/2, E* = E / (2 (1 - nu^2)). The formulas, and why they set the time step,
are in :mod:`regomech.study.timestep`.
"""
from __future__ import annotations

import math
from typing import Any

#: Solid fraction x coordination number of a loaded granular packing (0.6 x 6).
PHI_Z = 3.6


def rayleigh_time_s(radius_m: float, density_kgm3: float, youngs_Pa: float, poisson: float) -> float:
    """Rayleigh-wave time of a sphere: pi r sqrt(rho/G) / (0.1631 nu + 0.8766)."""
    shear = youngs_Pa / (2.0 * (1.0 + poisson))
    return math.pi * radius_m * math.sqrt(density_kgm3 / shear) / (0.1631 * poisson + 0.8766)


def inertial_number(shear_rate_per_s: Any, grain_diameter_m: float, density_kgm3: float, pressure_Pa: Any) -> Any:
    """The inertial number I = gamma_dot d sqrt(rho_p / p) (quasi-static below ~1e-3), one formula for
    every experiment; works on floats and numpy arrays (p > 0)."""
    return shear_rate_per_s * grain_diameter_m * (density_kgm3 / pressure_Pa) ** 0.5


def effective_modulus_Pa(youngs_Pa: float, poisson: float) -> float:
    """E* of two grains of the same material."""
    return youngs_Pa / (2.0 * (1.0 - poisson**2))


def overlap_ratio(stress_Pa: float, youngs_Pa: float, poisson: float, cohesion_Jm3: float = 0.0) -> float:
    """Hertz overlap / grain radius of the mean contact force of a packing under ``stress_Pa``.

    With SJKR cohesion k the contact also pulls with k times its lens area (pi r delta for two
    equal spheres), so the overlap x = delta / r solves
    (4/3) E* x^(3/2) / sqrt(2) = 4 pi sigma / (phi Z) + pi k x.
    """
    e_star = effective_modulus_Pa(youngs_Pa, poisson)
    c1 = 4.0 / 3.0 * e_star / math.sqrt(2.0)
    c2 = math.pi * max(cohesion_Jm3, 0.0)
    c3 = 4.0 * math.pi * max(stress_Pa, 0.0) / PHI_Z
    if c2 == 0.0:
        return (c3 / c1) ** (2.0 / 3.0) if c3 > 0.0 else 0.0
    lo, hi = 0.0, max((c2 / c1) ** 2, (c3 / c1) ** (2.0 / 3.0)) * 4.0 + 1e-12
    for _ in range(200):  # f(x) = c1 x^1.5 - c2 x - c3 has one positive root, f(0) <= 0
        mid = 0.5 * (lo + hi)
        if c1 * mid**1.5 - c2 * mid - c3 > 0.0:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def youngs_for_overlap_Pa(stress_Pa: float, ratio: float, poisson: float, cohesion_Jm3: float = 0.0) -> float:
    """The Young's modulus at which the mean overlap under ``stress_Pa`` is ``ratio`` radii."""
    force = 4.0 * math.pi * stress_Pa / PHI_Z + math.pi * cohesion_Jm3 * ratio
    e_star = force * math.sqrt(2.0) * 3.0 / (4.0 * ratio**1.5)
    return e_star * 2.0 * (1.0 - poisson**2)


def hertz_collision_time_s(
    radius_m: float, density_kgm3: float, youngs_Pa: float, poisson: float, overlap_m: float
) -> float:
    """Duration of a Hertz collision of two equal spheres whose largest overlap is ``overlap_m``."""
    mass = density_kgm3 * 4.0 / 3.0 * math.pi * radius_m**3
    m_star, r_star = 0.5 * mass, 0.5 * radius_m
    e_star = effective_modulus_Pa(youngs_Pa, poisson)
    if overlap_m <= 0.0:
        return math.inf
    return 2.87 * math.sqrt(m_star / (e_star * math.sqrt(r_star * overlap_m)))


def measured_overlaps(atoms: Any, max_types: int | None = None) -> dict[str, float]:
    """Grain-grain overlap / radius of every contact in one dumped frame (mean, p99, max).

    ``atoms`` is a frame with x_m, y_m, z_m, radius_m (and type_ for ``max_types``). The
    overlap is r_i + r_j - |x_i - x_j| relative to 2 R* = 2 r_i r_j / (r_i + r_j).
    """
    import numpy as np
    from scipy.spatial import cKDTree

    df = atoms
    if max_types is not None and "type" in df.columns:
        df = df[df["type"] <= max_types]
    xyz = df[["x_m", "y_m", "z_m"]].to_numpy(dtype=float)
    r = df["radius_m"].to_numpy(dtype=float)
    if len(r) < 2:
        return {"mean_overlap_ratio": 0.0, "p99_overlap_ratio": 0.0, "max_overlap_ratio": 0.0, "contacts": 0}
    pairs = cKDTree(xyz).query_pairs(2.0 * float(r.max()), output_type="ndarray")
    if len(pairs) == 0:
        return {"mean_overlap_ratio": 0.0, "p99_overlap_ratio": 0.0, "max_overlap_ratio": 0.0, "contacts": 0}
    ri, rj = r[pairs[:, 0]], r[pairs[:, 1]]
    dist = np.linalg.norm(xyz[pairs[:, 0]] - xyz[pairs[:, 1]], axis=1)
    rel = (ri + rj - dist) / (2.0 * ri * rj / (ri + rj))
    rel = rel[rel > 0.0]
    if len(rel) == 0:
        return {"mean_overlap_ratio": 0.0, "p99_overlap_ratio": 0.0, "max_overlap_ratio": 0.0, "contacts": 0}
    return {
        "mean_overlap_ratio": float(rel.mean()),
        "p99_overlap_ratio": float(np.quantile(rel, 0.99)),
        "max_overlap_ratio": float(rel.max()),
        "contacts": int(len(rel)),
    }
