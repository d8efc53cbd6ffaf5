"""Checks of a wheel mesh before it meets the grains: closed, consistently oriented, and resolved for the grain size."""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from regomech.errors import MeshError
from regomech.io.stl import read_stl


# Coincident-vertex merge tolerance, relative to the bounding-box diagonal: far below any
# real feature (0.4 um on a 0.37 m wheel) yet far above the float noise of an ASCII STL.
MERGE_REL_TOL = 1e-6
# Median edge length / grain radius outside [fine, coarse] triggers MeshResolutionWarning.
_FINE_RATIO = 0.5
_COARSE_RATIO = 20.0
class MeshResolutionWarning(UserWarning):
    """The mesh edge length is badly matched to the grain size (wasteful or too crude)."""


@dataclass(frozen=True)
class MeshReport:
    """What check_mesh found; every refused property is zero/True in a returned report."""

    path: Path
    n_triangles: int
    n_vertices: int
    bbox_min: tuple[float, float, float]
    bbox_max: tuple[float, float, float]
    edge_length_min: float
    edge_length_median: float
    edge_length_max: float
    is_closed: bool
    n_boundary_edges: int
    n_nonmanifold_edges: int
    n_degenerate: int
    consistent_orientation: bool
    n_inconsistent_edges: int
    signed_volume_m3: float | None
    warnings: list[str] = field(default_factory=list)

    @property
    def bbox_size(self) -> tuple[float, float, float]:
        """Extent along x, y, z, handy for placing the mesh in a domain."""
        return (
            self.bbox_max[0] - self.bbox_min[0],
            self.bbox_max[1] - self.bbox_min[1],
            self.bbox_max[2] - self.bbox_min[2],
        )


@dataclass(frozen=True)
class _Topology:
    """Numbers computed from a merged triangle soup; shared by the builder and the checker."""

    n_vertices: int
    n_degenerate: int
    edge_lengths: NDArray[np.float64]
    n_boundary_edges: int
    n_nonmanifold_edges: int
    n_inconsistent_edges: int
    signed_volume_m3: float


def _merge_vertices(
    corners: NDArray[np.float64], tol: float
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Merge the per-triangle vertex copies an STL stores, so that topology can be read."""
    flat = corners.reshape(-1, 3)
    lo = flat.min(axis=0)
    keys = np.round((flat - lo) / tol).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    return flat[first], inverse.reshape(-1, 3).astype(np.int64)


def analyse_topology(points: NDArray[np.float64], triangles: NDArray[np.int64], tol: float) -> _Topology:
    """Edge topology with vectorised numpy: boundary, non-manifold, winding, degenerate."""
    p0, p1, p2 = (points[triangles[:, k]] for k in range(3))
    cross = np.cross(p1 - p0, p2 - p0)
    double_area = np.linalg.norm(cross, axis=1)
    longest = np.max(
        np.stack(
            [np.linalg.norm(p1 - p0, axis=1), np.linalg.norm(p2 - p1, axis=1),
             np.linalg.norm(p0 - p2, axis=1)]
        ),
        axis=0,
    )
    collapsed = (
        (triangles[:, 0] == triangles[:, 1])
        | (triangles[:, 1] == triangles[:, 2])
        | (triangles[:, 2] == triangles[:, 0])
    )
    # Zero area up to the merge tolerance: height below tol over the longest edge.
    degenerate = collapsed | (double_area <= longest * tol)

    good = triangles[~collapsed]
    directed = np.concatenate([good[:, [0, 1]], good[:, [1, 2]], good[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    # Encode vertex pairs as one int64 each: 1-D np.unique is much faster than axis=0.
    n = np.int64(points.shape[0])
    edge_keys, counts = np.unique(undirected[:, 0] * n + undirected[:, 1], return_counts=True)
    unique_edges = np.stack([edge_keys // n, edge_keys % n], axis=1)
    # A consistently wound manifold uses each edge once in each direction; a directed edge
    # seen twice means two neighbours disagree on the winding.
    _, directed_counts = np.unique(directed[:, 0] * n + directed[:, 1], return_counts=True)
    edge_lengths = np.linalg.norm(points[unique_edges[:, 0]] - points[unique_edges[:, 1]], axis=1)
    signed_volume = float(np.einsum("ij,ij->i", p0, np.cross(p1, p2)).sum() / 6.0)
    return _Topology(
        n_vertices=int(points.shape[0]),
        n_degenerate=int(degenerate.sum()),
        edge_lengths=edge_lengths,
        n_boundary_edges=int((counts == 1).sum()),
        n_nonmanifold_edges=int((counts > 2).sum()),
        n_inconsistent_edges=int((directed_counts > 1).sum()),
        signed_volume_m3=signed_volume,
    )


def _read_stl_corners(path: Path) -> NDArray[np.float64]:
    """Triangle corners (n, 3, 3) of an STL file, with read failures turned into MeshError."""
    if not path.is_file():
        raise MeshError(f"mesh file {path} does not exist or is not a file")
    try:
        mesh = read_stl(path)
    except Exception as exc:  # meshio raises assorted types on corrupt input
        raise MeshError(f"mesh file {path} could not be read as STL: {exc}") from exc
    triangles = [block.data for block in mesh.cells if block.type == "triangle"]
    if not triangles or sum(len(t) for t in triangles) == 0:
        raise MeshError(f"mesh file {path} contains no triangles")
    tris = np.concatenate(triangles).astype(np.int64)
    points = np.asarray(mesh.points, dtype=np.float64)
    if points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise MeshError(f"mesh file {path} has non-finite or non-3D vertex coordinates")
    return points[tris]


def _resolution_warnings(median_edge: float, grain_radius_m: float | None) -> list[str]:
    """Messages for a median edge length badly matched to the grains (empty when fine)."""
    if grain_radius_m is None:
        return []
    ratio = median_edge / grain_radius_m
    if ratio < _FINE_RATIO:
        return [
            f"median edge length {median_edge:.4g} m is {ratio:.3g} x the grain radius "
            f"{grain_radius_m:.4g} m (< {_FINE_RATIO}): the mesh is much finer than the grains "
            "and only slows contact detection; coarsen it"
        ]
    if ratio > _COARSE_RATIO:
        return [
            f"median edge length {median_edge:.4g} m is {ratio:.3g} x the grain radius "
            f"{grain_radius_m:.4g} m (> {_COARSE_RATIO}): the mesh is much coarser than the "
            "grains and may misrepresent curved surfaces; refine it"
        ]
    return []


def check_mesh(path: Path, grain_radius_m: float | None = None) -> MeshReport:
    """Check that an STL is a closed, manifold, consistently wound surface fit for LIGGGHTS.

    Raises MeshError naming the file and every defect found (boundary edges, non-manifold
    edges, zero-area triangles, inconsistent winding).  Emits MeshResolutionWarning (also
    recorded in ``MeshReport.warnings``) when the median edge length is below 0.5 or above 20
    grain radii.
    """
    path = Path(path)
    if grain_radius_m is not None and not (math.isfinite(grain_radius_m) and grain_radius_m > 0):
        raise ValueError(f"grain_radius_m = {grain_radius_m!r} must be a positive finite number")
    corners = _read_stl_corners(path)
    flat = corners.reshape(-1, 3)
    bbox_min, bbox_max = flat.min(axis=0), flat.max(axis=0)
    diagonal = float(np.linalg.norm(bbox_max - bbox_min))
    if diagonal == 0.0:
        raise MeshError(f"mesh file {path} is degenerate: all vertices coincide")
    tol = MERGE_REL_TOL * diagonal
    points, triangles = _merge_vertices(corners, tol)
    topo = analyse_topology(points, triangles, tol)

    problems: list[str] = []
    if topo.n_degenerate:
        problems.append(f"{topo.n_degenerate} degenerate (zero-area) triangle(s)")
    if topo.n_boundary_edges:
        problems.append(
            f"{topo.n_boundary_edges} boundary edge(s): the surface is open (has holes)"
        )
    if topo.n_nonmanifold_edges:
        problems.append(
            f"{topo.n_nonmanifold_edges} non-manifold edge(s) shared by more than two triangles"
        )
    if topo.n_inconsistent_edges:
        problems.append(
            f"inconsistent winding: {topo.n_inconsistent_edges} edge(s) traversed in the same "
            "direction by both neighbouring triangles"
        )
    if problems:
        raise MeshError(f"mesh file {path} is unusable: " + "; ".join(problems))

    lengths = topo.edge_lengths
    median = float(np.median(lengths))
    messages = _resolution_warnings(median, grain_radius_m)
    for message in messages:
        warnings.warn(f"{path}: {message}", MeshResolutionWarning, stacklevel=2)
    return MeshReport(
        path=path,
        n_triangles=int(corners.shape[0]),
        n_vertices=topo.n_vertices,
        bbox_min=(float(bbox_min[0]), float(bbox_min[1]), float(bbox_min[2])),
        bbox_max=(float(bbox_max[0]), float(bbox_max[1]), float(bbox_max[2])),
        edge_length_min=float(lengths.min()),
        edge_length_median=median,
        edge_length_max=float(lengths.max()),
        is_closed=True,
        n_boundary_edges=0,
        n_nonmanifold_edges=0,
        n_degenerate=0,
        consistent_orientation=True,
        n_inconsistent_edges=0,
        signed_volume_m3=topo.signed_volume_m3,
        warnings=messages,
    )


def load_user_stl(path: Path, grain_radius_m: float | None = None) -> Path:
    """Accept a user-supplied closed STL (e.g. a CAD wheel) after the same checks as ours."""
    path = Path(path)
    if path.suffix.lower() != ".stl":
        raise MeshError(f"mesh file {path} must be an .stl file (LIGGGHTS reads STL walls)")
    check_mesh(path, grain_radius_m)
    return path.resolve()

