"""Parametric rover-wheel meshes and the checks every wall mesh must pass before LIGGGHTS sees it.

LIGGGHTS reads wall geometry as triangulated STL (``fix mesh/surface``).  A wheel mesh with
holes, non-manifold edges or flipped triangles leaks grains or produces spurious contact
forces, and a mesh far finer or coarser than the grains wastes time or misrepresents the
shape; so the wheel is built from a validated parameter set, checked, and cached by the hash
of its parameters, and user-supplied STLs pass the same checks.

Coordinate convention of the wheel: centred at the origin, spin axis along ``y``, the rim
surface at radius ``diameter_m / 2`` in the ``x``-``z`` plane, grouser 0 centred on ``+z``.
"""
from __future__ import annotations

import io
import math
import os
from pathlib import Path

import meshio
import numpy as np
from numpy.typing import ArrayLike, NDArray

from regomech.errors import MeshError
from regomech.util import write_text_atomic
from regomech.study.wheel_geometry import WheelGeometry
from regomech.experiments.mesh_checks import (
    MeshReport,
    MeshResolutionWarning,
    MERGE_REL_TOL,
    analyse_topology,
    check_mesh,
    load_user_stl,
)


__all__ = [
    "MeshReport",
    "MeshResolutionWarning",
    "WheelGeometry",
    "build_wheel_stl",
    "check_mesh",
    "load_user_stl",
    "write_rectangle_stl",
]


def _write_stl_atomic(
    path: Path, points: NDArray[np.float64], triangles: NDArray[np.int64]
) -> None:
    """Write an ASCII STL through the one atomic writer (temporary file, fsync, rename), so readers
    never see half a file: meshio writes to memory first."""
    buf = io.StringIO()
    meshio.write(buf, meshio.Mesh(points=points, cells=[("triangle", triangles)]), file_format="stl", binary=False)
    write_text_atomic(path, buf.getvalue())


def _grouser_profile(geometry: WheelGeometry) -> list[tuple[float, float]]:
    """Grouser cross-section (tangential x, radial z) for the grouser centred on +z.

    The profile starts below the rim surface so the fuse overlaps the body robustly (no
    coincident faces); the buried corners are kept strictly inside the rim cylinder.
    """
    r = geometry.radius_m
    h = geometry.grouser_height_m
    half = 0.5 * geometry.grouser_thickness_m
    depth = min(0.5 * r, max(2.0 * half, h))
    base = r - depth
    if geometry.grouser_shape == "rectangular":
        return [(-half, base), (half, base), (half, r + h), (-half, r + h)]
    # Shoulders just inside the rim: the flanks cross the rim surface at (almost) full width.
    shoulder = math.sqrt(r * r - half * half) - 0.01 * h
    return [(-half, base), (half, base), (half, shoulder), (0.0, r + h), (-half, shoulder)]


def _build_solid(geometry: WheelGeometry) -> int:
    """Create the wheel solid in the current gmsh model and return its volume tag."""
    import gmsh

    occ = gmsh.model.occ
    r, w = geometry.radius_m, geometry.width_m
    body = occ.addCylinder(0.0, -0.5 * w, 0.0, 0.0, w, 0.0, r)
    tools: list[tuple[int, int]] = []
    profile = _grouser_profile(geometry)
    for i in range(geometry.grouser_count):
        tags = [occ.addPoint(x, -0.5 * w, z) for x, z in profile]
        lines = [occ.addLine(tags[k], tags[(k + 1) % len(tags)]) for k in range(len(tags))]
        surface = occ.addPlaneSurface([occ.addCurveLoop(lines)])
        volumes = [dt for dt in occ.extrude([(2, surface)], 0.0, w, 0.0) if dt[0] == 3]
        angle = 2.0 * math.pi * i / geometry.grouser_count
        occ.rotate(volumes, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, angle)
        tools.extend(volumes)
    if geometry.rim_lip_height_m > 0.0:
        t = geometry.grouser_thickness_m
        for y0 in (-0.5 * w, 0.5 * w - t):
            lip = occ.addCylinder(0.0, y0, 0.0, 0.0, t, 0.0, r + geometry.rim_lip_height_m)
            tools.append((3, lip))
    if tools:
        result, _ = occ.fuse([(3, body)], tools)
    else:
        result = [(3, body)]
    occ.synchronize()
    volumes = [dt for dt in result if dt[0] == 3]
    if len(volumes) != 1:
        raise MeshError(
            f"wheel geometry fused into {len(volumes)} solids instead of one; "
            "check grouser and lip dimensions"
        )
    return volumes[0][1]


def _mesh_outward(
    geometry: WheelGeometry, volume: int
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Mesh the solid's boundary and return points and triangles wound with outward normals.

    gmsh orients each surface mesh by that face's own parametrisation, not by the solid, so
    each face is tested once: a point just off its largest triangle must lie outside.
    """
    import gmsh

    gmsh.option.setNumber("Mesh.MeshSizeMax", geometry.mesh_size_m)
    gmsh.option.setNumber("Mesh.MeshSizeMin", 0.0)
    gmsh.model.mesh.generate(2)
    node_tags, coords, _ = gmsh.model.mesh.getNodes()
    points = np.asarray(coords, dtype=np.float64).reshape(-1, 3)
    index = np.full(int(node_tags.max()) + 1, -1, dtype=np.int64)
    index[node_tags.astype(np.int64)] = np.arange(node_tags.size)

    features = [geometry.grouser_thickness_m, geometry.mesh_size_m, geometry.radius_m]
    if geometry.grouser_count > 0:
        features.append(geometry.grouser_height_m)
    if geometry.rim_lip_height_m > 0.0:
        features.append(geometry.rim_lip_height_m)
    # Well above OCC's 1e-7 m tolerance, well below the thinnest wall of the solid.
    offset = 1e-2 * min(features)
    blocks: list[NDArray[np.int64]] = []
    for _, tag in gmsh.model.getBoundary([(3, volume)], oriented=False, recursive=False):
        _, face_nodes = gmsh.model.mesh.getElementsByType(2, abs(tag))
        tris = index[np.asarray(face_nodes, dtype=np.int64)].reshape(-1, 3)
        if tris.size == 0:
            continue
        p0, p1, p2 = (points[tris[:, k]] for k in range(3))
        normals = np.cross(p1 - p0, p2 - p0)
        k = int(np.argmax(np.linalg.norm(normals, axis=1)))
        # A flat triangle's centroid sits off a curved face by its sagitta, so probe from
        # the closest point on the true face.
        centroid = (p0[k] + p1[k] + p2[k]) / 3.0
        on_face = np.asarray(gmsh.model.getClosestPoint(2, abs(tag), centroid.tolist())[0])
        probe = on_face + offset * normals[k] / np.linalg.norm(normals[k])
        if gmsh.model.isInside(3, volume, probe.tolist()) > 0:
            tris = tris[:, [0, 2, 1]]
        blocks.append(tris)
    if not blocks:
        raise MeshError("gmsh produced no surface triangles for the wheel")
    triangles = np.concatenate(blocks)
    used = np.unique(triangles)
    remap = np.full(points.shape[0], -1, dtype=np.int64)
    remap[used] = np.arange(used.size)
    return points[used], remap[triangles]


def _loop_zipper(
    outer: NDArray[np.int64], outer_angle: NDArray[np.float64],
    inner: NDArray[np.int64], inner_angle: NDArray[np.float64],
) -> list[tuple[int, int, int]]:
    """Triangulate the band between two closed loops of a flat disc, both sorted by angle.

    Walks both loops together, always advancing the one whose next point comes first in
    angle, so every triangle joins neighbours of similar angle (no slivers across the band).
    """
    tris: list[tuple[int, int, int]] = []
    n_out, n_in = len(outer), len(inner)
    i = j = 0
    while i < n_out or j < n_in:
        a_next = outer_angle[(i + 1) % n_out] + (2.0 * math.pi if i + 1 >= n_out else 0.0)
        b_next = inner_angle[(j + 1) % n_in] + (2.0 * math.pi if j + 1 >= n_in else 0.0)
        if j >= n_in or (i < n_out and a_next <= b_next):
            tris.append((int(outer[i % n_out]), int(outer[(i + 1) % n_out]), int(inner[j % n_in])))
            i += 1
        else:
            tris.append((int(outer[i % n_out]), int(inner[(j + 1) % n_in]), int(inner[j % n_in])))
            j += 1
    return tris


def _extruded_wheel(geometry: WheelGeometry) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Closed wheel surface as an extrusion of its grousered profile: few, well-shaped triangles.

    The profile (x-z plane: rim arcs cut into chords of at most ``mesh_size_m`` between the
    grousers, each grouser a rectangle or triangle standing on the rim) is extruded along the
    axle in rows of at most ``mesh_size_m``; each side disc is filled with concentric rings
    at most ``mesh_size_m`` apart, zipped together, and a fan to the axle. The wheel deck's cost grows
    with the triangle count (bench/engine_overhead.py), and only the tread needs resolution.
    Windings are made outward from the enclosed volume's sign.
    """
    g = geometry
    r, w, n, s = g.radius_m, g.width_m, g.grouser_count, g.mesh_size_m
    h, half = g.grouser_height_m, 0.5 * g.grouser_thickness_m
    profile: list[tuple[float, float]] = []  # (x, z), angle increasing from +z towards +x
    on_rim: list[int] = []  # profile points on the rim circle, i.e. on the side discs' edge
    grouser_faces: list[list[int]] = []  # each grouser's end-face polygon (profile indices)

    def point(angle: float, radius: float) -> tuple[float, float]:
        return (radius * math.sin(angle), radius * math.cos(angle))

    if n == 0:
        count = max(12, math.ceil(2.0 * math.pi * r / s))
        for k in range(count):
            on_rim.append(len(profile))
            profile.append(point(2.0 * math.pi * k / count, r))
    else:
        half_angle = math.asin(half / r)
        base = math.sqrt(r * r - half * half)
        gap = 2.0 * math.pi / n - 2.0 * half_angle
        arc_segments = max(1, math.ceil(gap * r / s))
        for k in range(n):
            phi = 2.0 * math.pi * k / n
            radial = np.array([math.sin(phi), math.cos(phi)])
            tangent = np.array([math.cos(phi), -math.sin(phi)])
            corners = [base * radial - half * tangent]
            if g.grouser_shape == "rectangular":
                corners += [(r + h) * radial - half * tangent, (r + h) * radial + half * tangent]
            else:
                corners += [(r + h) * radial]
            corners += [base * radial + half * tangent]
            first = len(profile)
            profile += [(float(c[0]), float(c[1])) for c in corners]
            grouser_faces.append(list(range(first, len(profile))))
            on_rim += [first, len(profile) - 1]
            for j in range(1, arc_segments):
                on_rim.append(len(profile))
                profile.append(point(phi + half_angle + gap * j / arc_segments, r))
    prof = np.asarray(profile, dtype=np.float64)
    m = len(prof)
    rows = max(1, math.ceil(w / s))
    ys = np.linspace(-0.5 * w, 0.5 * w, rows + 1)
    points: list[NDArray[np.float64]] = [
        np.column_stack([prof[:, 0], np.full(m, y), prof[:, 1]]) for y in ys
    ]
    tris: list[tuple[int, int, int]] = []
    for row in range(rows):
        o0, o1 = row * m, (row + 1) * m
        for i in range(m):
            j = (i + 1) % m
            tris += [(o0 + i, o0 + j, o1 + j), (o0 + i, o1 + j, o1 + i)]
    n_points = (rows + 1) * m
    rim = np.asarray(on_rim, dtype=np.int64)
    rim_angle = np.mod(np.arctan2(prof[rim, 0], prof[rim, 1]), 2.0 * math.pi)
    if rim_angle[0] > math.pi:  # grouser 0 straddles angle 0: its first corner sits below it
        rim_angle[0] -= 2.0 * math.pi
    n_bands = max(1, math.ceil(r / s))  # rings evenly spaced, at most mesh_size_m apart
    radii = [r * (1.0 - k / n_bands) for k in range(1, n_bands)]
    for side, y in ((0, float(ys[0])), (1, float(ys[-1]))):
        offset = 0 if side == 0 else rows * m
        side_tris: list[tuple[int, int, int]] = []
        for face in grouser_faces:
            side_tris += [(offset + face[0], offset + face[k], offset + face[k + 1])
                          for k in range(1, len(face) - 1)]
        loop, loop_angle = rim + offset, rim_angle
        for radius in radii:
            count = max(6, math.ceil(2.0 * math.pi * radius / s))
            angle = (np.arange(count) + 0.5) * 2.0 * math.pi / count
            ring = np.arange(n_points, n_points + count, dtype=np.int64)
            points.append(np.column_stack(
                [radius * np.sin(angle), np.full(count, y), radius * np.cos(angle)]))
            n_points += count
            side_tris += _loop_zipper(loop, loop_angle, ring, angle)
            loop, loop_angle = ring, angle
        points.append(np.array([[0.0, y, 0.0]]))
        centre = n_points
        n_points += 1
        side_tris += [(int(loop[k]), int(loop[(k + 1) % len(loop)]), centre)
                      for k in range(len(loop))]
        if side == 0:
            side_tris = [(a, c, b) for a, b, c in side_tris]
        tris += side_tris
    all_points = np.concatenate(points)
    triangles = np.asarray(tris, dtype=np.int64)
    p0, p1, p2 = (all_points[triangles[:, k]] for k in range(3))
    if float(np.einsum("ij,ij->i", p0, np.cross(p1, p2)).sum()) < 0.0:
        triangles = triangles[:, [0, 2, 1]]
    return all_points, triangles


def mesh_cache_dir() -> Path:
    """Where generated wheel meshes are cached: ``REGOMECH_MESH_DIR`` if set, else the user's
    cache directory (``$XDG_CACHE_HOME/regomech/meshes``, default ``~/.cache/regomech/meshes``);
    never inside the installed package."""

    explicit = os.environ.get("REGOMECH_MESH_DIR")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "regomech" / "meshes"


def build_wheel_stl(geometry: WheelGeometry, out_dir: Path) -> Path:
    """Build (or reuse) the closed wheel surface as ``out_dir/wheel_<hash>.stl``.

    The file name carries the parameter hash, so an existing file is the same wheel and is
    returned untouched.  ``geometry.mesher`` picks the triangulation; with 'gmsh', gmsh is
    initialised and finalised here, so no gmsh state survives the call, and it must not
    already be initialised by the caller (its state is global).  Either mesh is checked
    (closed, manifold, outward, no slivers) before it is written.
    """
    out_dir = Path(out_dir)
    target = out_dir / f"wheel_{geometry.param_hash()}.stl"
    if target.is_file():
        return target
    if geometry.mesher == "extruded":
        points, triangles = _extruded_wheel(geometry)
    else:
        points, triangles = _gmsh_wheel(geometry)
    _check_built(geometry, points, triangles)
    _write_stl_atomic(target, points, triangles)
    return target


def _gmsh_wheel(geometry: WheelGeometry) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """OpenCASCADE solid meshed by gmsh, in a gmsh session of its own (its state is global)."""
    import gmsh

    if gmsh.isInitialized():
        raise MeshError(
            "gmsh is already initialised in this process; build_wheel_stl needs its own "
            "gmsh session and would otherwise clobber the caller's model and options"
        )
    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add(f"wheel_{geometry.param_hash()}")
        volume = _build_solid(geometry)
        points, triangles = _mesh_outward(geometry, volume)
    except MeshError:
        raise
    except Exception as exc:  # gmsh raises plain Exception with its own message
        raise MeshError(f"gmsh failed to build the wheel {geometry!r}: {exc}") from exc
    finally:
        gmsh.finalize()
    return points, triangles


def _check_built(
    geometry: WheelGeometry, points: NDArray[np.float64], triangles: NDArray[np.int64]
) -> None:
    """Refuse a generated mesh that is not a closed, outward, consistently wound surface."""
    diagonal = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    tol = MERGE_REL_TOL * diagonal
    topo = analyse_topology(points, triangles, tol)
    if (
        topo.n_boundary_edges
        or topo.n_nonmanifold_edges
        or topo.n_inconsistent_edges
        or topo.n_degenerate
        or topo.signed_volume_m3 <= 0.0
    ):
        raise MeshError(
            f"the generated wheel mesh for {geometry!r} is unusable: "
            f"{topo.n_boundary_edges} boundary, {topo.n_nonmanifold_edges} non-manifold, "
            f"{topo.n_inconsistent_edges} inconsistently wound edges, {topo.n_degenerate} "
            f"degenerate triangles, signed volume {topo.signed_volume_m3:.4g} m^3"
        )


def write_rectangle_stl(path: Path, corners: ArrayLike, normal_hint: ArrayLike) -> Path:
    """Write a planar rectangle as two triangles whose normal points along ``normal_hint``.

    Used for planar walls (e.g. triaxial platens), which are open by nature, so no
    closed-surface check applies.  ``corners`` are the 4 corners in cyclic order (either
    sense); the winding is chosen from the hint so contact normals face the grains.
    """
    path = Path(path)
    c = np.asarray(corners, dtype=np.float64)
    hint = np.asarray(normal_hint, dtype=np.float64)
    if c.shape != (4, 3) or not np.all(np.isfinite(c)):
        raise MeshError(
            f"rectangle for {path}: corners must be a finite 4x3 array, got shape {c.shape}"
        )
    if hint.shape != (3,) or not np.all(np.isfinite(hint)) or np.linalg.norm(hint) == 0.0:
        raise MeshError(f"rectangle for {path}: normal_hint must be a finite non-zero 3-vector")
    a, b = c[1] - c[0], c[3] - c[0]
    scale = max(float(np.linalg.norm(a)), float(np.linalg.norm(b)))
    tol = 1e-9 * max(scale, 1e-300)
    if min(np.linalg.norm(a), np.linalg.norm(b)) <= tol:
        raise MeshError(f"rectangle for {path}: corners are degenerate (zero-length side)")
    not_parallelogram = np.linalg.norm(c[0] + c[2] - c[1] - c[3]) > 1e-6 * scale
    if not_parallelogram or abs(np.dot(a, b)) > 1e-6 * scale**2:
        raise MeshError(
            f"rectangle for {path}: corners are not a rectangle in cyclic order: {c.tolist()}"
        )
    normal = np.cross(a, b)
    normal /= np.linalg.norm(normal)
    alignment = float(np.dot(normal, hint / np.linalg.norm(hint)))
    if abs(alignment) < 1e-6:
        raise MeshError(
            f"rectangle for {path}: normal_hint {hint.tolist()} lies in the rectangle's plane"
        )
    order = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)
    if alignment < 0.0:
        order = order[:, [0, 2, 1]]
    _write_stl_atomic(path, c, order)
    return path
