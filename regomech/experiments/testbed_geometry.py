"""Geometry of the testbed: the yaw of a wheel at slip angle beta, its heading and axle, slip and
spin rate, and the yawed STL."""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from regomech.io.stl import read_stl
from regomech.util import write_text_atomic


# ---------------------------------------------------------------- geometry
def yaw_matrix(beta_rad: float) -> np.ndarray:
    c, s = math.cos(beta_rad), math.sin(beta_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def heading_axle(beta_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit heading h and axle a of a wheel yawed by beta about +z."""
    return np.array([math.cos(beta_rad), math.sin(beta_rad), 0.0]), np.array([-math.sin(beta_rad), math.cos(beta_rad), 0.0])


def spin_rate_for_slip(slip: float, speed_ms: float, beta_rad: float, radius_m: float) -> float:
    """omega = v cos(beta) / (r (1 - i)): the spin that gives slip i at carriage speed v."""
    return speed_ms * math.cos(beta_rad) / (radius_m * (1.0 - slip))


def slip_from(speed_ms: float, omega_rads: float, beta_rad: float, radius_m: float) -> float:
    """i = 1 - v cos(beta) / (omega r)."""
    return 1.0 - speed_ms * math.cos(beta_rad) / (omega_rads * radius_m) if omega_rads else float("nan")


def stl_points(path: Path) -> np.ndarray:
    return np.asarray(read_stl(path).points, dtype=np.float64)


def write_yawed_stl(src: Path, dst: Path, beta_rad: float) -> Path:
    """The wheel STL rotated by beta about +z (its centre at the origin)."""
    import meshio

    mesh = read_stl(src)
    pts = np.asarray(mesh.points, dtype=np.float64) @ yaw_matrix(beta_rad).T
    tri = mesh.cells_dict["triangle"]
    dst.parent.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    meshio.write(buf, meshio.Mesh(points=pts, cells=[("triangle", tri)]), file_format="stl", binary=False)
    write_text_atomic(dst, buf.getvalue())
    return dst


