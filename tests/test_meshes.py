"""Tests for the parametric wheel mesh and the STL checks (coarse meshes keep them fast)."""
from __future__ import annotations

import math
import warnings
from pathlib import Path

import gmsh
import meshio
import numpy as np
import pytest
from pydantic import ValidationError

from regomech.errors import MeshError
from regomech.experiments.meshes import (
    MeshReport,
    MeshResolutionWarning,
    WheelGeometry,
    build_wheel_stl,
    check_mesh,
    load_user_stl,
    write_rectangle_stl,
)

COARSE = 0.03


@pytest.fixture(scope="module")
def mer_stl(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The default MER wheel at its default resolution, built once for the module."""
    return build_wheel_stl(WheelGeometry(), tmp_path_factory.mktemp("mer"))


@pytest.fixture(scope="module")
def coarse_stl(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A coarse MER wheel, cheap source of a valid closed mesh to damage."""
    return build_wheel_stl(WheelGeometry(mesh_size_m=COARSE), tmp_path_factory.mktemp("coarse"))


def _triangles(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(over="ignore"):  # meshio's binary-STL probe overflows on ASCII files
        mesh = meshio.read(path, file_format="stl")
    return np.asarray(mesh.points), np.asarray(mesh.get_cells_type("triangle"))


def _write(path: Path, points: np.ndarray, triangles: np.ndarray) -> Path:
    mesh = meshio.Mesh(points, [("triangle", triangles)])
    with np.errstate(invalid="ignore"):  # meshio normalises zero-area normals to NaN
        meshio.write(path, mesh, file_format="stl", binary=False)
    return path


def _check_quietly(path: Path) -> MeshReport:
    with warnings.catch_warnings():
        warnings.simplefilter("error", MeshResolutionWarning)
        return check_mesh(path)


def _expected_extent_tolerance(g: WheelGeometry) -> float:
    """Odd grouser counts put no grouser exactly on an axis: allow half a pitch of rotation."""
    outer = g.radius_m + g.grouser_height_m
    return 2.0 * outer * (1.0 - math.cos(math.pi / g.grouser_count)) + g.grouser_thickness_m + 1e-9


def test_default_mer_wheel_is_closed_and_consistent(mer_stl: Path) -> None:
    g = WheelGeometry()
    assert mer_stl.name == f"wheel_{g.param_hash()}.stl"
    assert mer_stl.read_text().startswith("solid")  # ASCII STL for LIGGGHTS
    report = _check_quietly(mer_stl)
    assert report.is_closed and report.consistent_orientation
    assert report.n_boundary_edges == report.n_nonmanifold_edges == report.n_degenerate == 0
    assert report.n_triangles > 1000
    # Outward normals: positive enclosed volume, close to rim cylinder plus grousers.
    expected = math.pi * g.radius_m**2 * g.width_m + (
        g.grouser_count * g.grouser_height_m * g.grouser_thickness_m * g.width_m
    )
    assert report.signed_volume_m3 == pytest.approx(expected, rel=0.02)
    assert report.edge_length_max <= 1.6 * g.mesh_size_m


def test_default_mer_wheel_bbox(mer_stl: Path) -> None:
    g = WheelGeometry()
    report = _check_quietly(mer_stl)
    size_x, size_y, size_z = report.bbox_size
    outer_diameter = g.diameter_m + 2.0 * g.grouser_height_m
    tol = _expected_extent_tolerance(g)
    assert size_y == pytest.approx(g.width_m, abs=1e-9)
    assert size_x == pytest.approx(outer_diameter, abs=tol)
    assert size_z == pytest.approx(outer_diameter, abs=tol)
    # Grouser 0 sits on +z, so the top of the bbox is exactly its tip.
    assert report.bbox_max[2] == pytest.approx(g.radius_m + g.grouser_height_m, abs=1e-9)
    assert np.allclose(np.add(report.bbox_min, report.bbox_max)[[0, 1]], 0.0, atol=1e-9)


@pytest.mark.parametrize(
    "params",
    [
        {"grouser_shape": "triangular"},
        {"grouser_shape": "triangular", "mesher": "gmsh"},
        {"rim_lip_height_m": 0.004, "mesher": "gmsh"},
        {"grouser_count": 0},
        {"grouser_count": 0, "mesher": "gmsh"},
        {"grouser_count": 8, "grouser_shape": "triangular"},
        {"grouser_count": 8, "grouser_shape": "triangular", "rim_lip_height_m": 0.012,
         "mesher": "gmsh"},
    ],
)
def test_variants_build_closed(tmp_path: Path, params: dict[str, object]) -> None:
    g = WheelGeometry(mesh_size_m=COARSE, **params)
    report = _check_quietly(build_wheel_stl(g, tmp_path))
    # check_mesh raises on an open, non-manifold or inward mesh: reaching here is the closure check;
    # the volume is the measurement (positive: outward normals)
    assert report.signed_volume_m3 is not None and report.signed_volume_m3 > 0
    assert report.bbox_max[2] == pytest.approx(g.outer_radius_m, abs=1e-9)


def test_gmsh_state_does_not_leak(tmp_path: Path) -> None:
    build_wheel_stl(WheelGeometry(mesh_size_m=COARSE, grouser_count=4, mesher="gmsh"), tmp_path)
    assert not gmsh.isInitialized()


def test_refuses_when_caller_holds_gmsh(tmp_path: Path) -> None:
    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        with pytest.raises(MeshError, match="already initialised"):
            build_wheel_stl(
                WheelGeometry(mesh_size_m=COARSE, grouser_count=5, mesher="gmsh"), tmp_path
            )
    finally:
        gmsh.finalize()


def test_cache_hit_returns_same_path_without_rebuild(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    g = WheelGeometry(mesh_size_m=COARSE, grouser_count=6, mesher="gmsh")
    first = build_wheel_stl(g, tmp_path)
    mtime = first.stat().st_mtime_ns

    def _no_gmsh(*args: object, **kwargs: object) -> None:
        raise AssertionError("gmsh was started on a cache hit")

    monkeypatch.setattr(gmsh, "initialize", _no_gmsh)
    second = build_wheel_stl(
        WheelGeometry(mesh_size_m=COARSE, grouser_count=6, mesher="gmsh"), tmp_path
    )
    assert second == first
    assert second.stat().st_mtime_ns == mtime
    assert sorted(p.name for p in tmp_path.iterdir()) == [first.name]  # no temp files left


@pytest.mark.parametrize("size", [0.01, 0.03])
def test_extruded_and_gmsh_meshes_share_the_envelope(tmp_path: Path, size: float) -> None:
    """The default extruded mesh is the same solid as gmsh's, in fewer triangles."""
    extruded = _check_quietly(build_wheel_stl(WheelGeometry(mesh_size_m=size), tmp_path))
    meshed = _check_quietly(
        build_wheel_stl(WheelGeometry(mesh_size_m=size, mesher="gmsh"), tmp_path)
    )
    assert extruded.n_triangles < 0.6 * meshed.n_triangles
    assert extruded.signed_volume_m3 == pytest.approx(meshed.signed_volume_m3, rel=0.005)
    assert np.allclose(extruded.bbox_min, meshed.bbox_min, atol=1e-6)
    assert np.allclose(extruded.bbox_max, meshed.bbox_max, atol=1e-6)
    assert extruded.edge_length_max <= 1.6 * size


def test_extruded_mesher_refuses_rim_lips() -> None:
    with pytest.raises(ValidationError) as err:
        WheelGeometry(rim_lip_height_m=0.004)
    assert "rim_lip_height_m = 0.004 m" in str(err.value) and "mesher = 'gmsh'" in str(err.value)


def test_param_hash_changes_with_parameters() -> None:
    base = WheelGeometry()
    assert base.param_hash() == WheelGeometry().param_hash()
    assert len(base.param_hash()) == 16
    assert all(c in "0123456789abcdef" for c in base.param_hash())
    changes = (
        {"grouser_height_m": 0.008}, {"grouser_shape": "triangular"}, {"mesh_size_m": 0.02},
        {"mesher": "gmsh"},
    )
    for change in changes:
        assert base.model_copy(update=change).param_hash() != base.param_hash()
        assert WheelGeometry(**change).param_hash() != base.param_hash()


def test_defaults_are_mer_and_documented() -> None:
    g = WheelGeometry()
    assert (g.diameter_m, g.width_m, g.grouser_count) == (0.26, 0.16, 31)
    for name, info in WheelGeometry.model_fields.items():
        text = (info.description or "").lower()
        assert text, name
        assert "assumption" in text or "et al." in text or "jpl" in text, name


def test_grouser_taller_than_radius_refused() -> None:
    with pytest.raises(ValidationError) as err:
        WheelGeometry(grouser_height_m=0.2)
    message = str(err.value)
    assert "grouser_height_m = 0.2 m is out of range" in message
    assert "(0, 0.13) m" in message and "radius" in message


@pytest.mark.parametrize("height", [0.0, -0.001])
def test_grouser_height_must_be_positive(height: float) -> None:
    with pytest.raises(ValidationError, match="grouser_height_m"):
        WheelGeometry(grouser_height_m=height)


def test_overlapping_grousers_refused() -> None:
    pitch = math.pi * 0.26 / 31
    with pytest.raises(ValidationError, match="grouser_thickness_m.*overlap"):
        WheelGeometry(grouser_thickness_m=1.01 * pitch)
    WheelGeometry(grouser_thickness_m=0.9 * pitch)  # just below the limit is fine


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"grouser_count": 201}, "grouser_count"),
        ({"grouser_count": -1}, "grouser_count"),
        ({"width_m": 2.5}, "width_m"),
        ({"width_m": 0.0}, "width_m"),
        ({"diameter_m": -0.1}, "diameter_m"),
        ({"rim_lip_height_m": 0.5}, "rim_lip_height_m"),
        ({"mesh_size_m": 1e-5}, "mesh_size_m"),
        ({"grouser_shape": "chevron"}, "grouser_shape"),
        ({"tread": 3}, "tread"),
    ],
)
def test_invalid_parameters_refused(params: dict[str, object], field: str) -> None:
    with pytest.raises(ValidationError, match=field):
        WheelGeometry(**params)


def test_geometry_is_frozen() -> None:
    with pytest.raises(ValidationError):
        WheelGeometry().diameter_m = 0.3  # type: ignore[misc]


def test_open_mesh_refused(coarse_stl: Path, tmp_path: Path) -> None:
    points, tris = _triangles(coarse_stl)
    broken = _write(tmp_path / "open.stl", points, tris[1:])
    with pytest.raises(MeshError, match=r"open\.stl.*3 boundary edge"):
        check_mesh(broken)
    with pytest.raises(MeshError, match="boundary"):
        load_user_stl(broken, 0.001)


def test_inconsistent_winding_refused(coarse_stl: Path, tmp_path: Path) -> None:
    points, tris = _triangles(coarse_stl)
    tris = tris.copy()
    tris[0] = tris[0, [0, 2, 1]]
    with pytest.raises(MeshError, match="inconsistent winding"):
        check_mesh(_write(tmp_path / "flipped.stl", points, tris))


def test_nonmanifold_edge_refused(coarse_stl: Path, tmp_path: Path) -> None:
    points, tris = _triangles(coarse_stl)
    a, b = tris[0, 0], tris[0, 1]
    far = np.argmax(np.linalg.norm(points - points[a], axis=1))
    fin = np.vstack([tris, [[a, b, far], [b, a, far]]])  # a closed two-sided fin on one edge
    with pytest.raises(MeshError, match="non-manifold"):
        check_mesh(_write(tmp_path / "fin.stl", points, fin))


def test_degenerate_triangle_refused(tmp_path: Path) -> None:
    # A tetrahedron plus a zero-area sliver with a vertex on the midpoint of an edge.
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.5, 0, 0]], dtype=float)
    tris = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2], [0, 4, 1]])
    with pytest.raises(MeshError, match="degenerate"):
        check_mesh(_write(tmp_path / "sliver.stl", points, tris))


def test_missing_or_bad_file_refused(tmp_path: Path) -> None:
    with pytest.raises(MeshError, match="does not exist"):
        check_mesh(tmp_path / "nope.stl")
    junk = tmp_path / "junk.stl"
    junk.write_text("this is not an stl\n")
    with pytest.raises(MeshError, match="junk.stl"):
        check_mesh(junk)
    with pytest.raises(MeshError, match=r"\.stl"):
        load_user_stl(tmp_path / "wheel.obj")


def test_resolution_warnings(coarse_stl: Path) -> None:
    median = _check_quietly(coarse_stl).edge_length_median
    with pytest.warns(MeshResolutionWarning, match="coarser"):
        report = check_mesh(coarse_stl, grain_radius_m=median / 40.0)
    assert len(report.warnings) == 1 and "coarser" in report.warnings[0]
    with pytest.warns(MeshResolutionWarning, match="finer"):
        report = check_mesh(coarse_stl, grain_radius_m=median / 0.2)
    assert "finer" in report.warnings[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", MeshResolutionWarning)
        assert check_mesh(coarse_stl, grain_radius_m=median / 5.0).warnings == []
    with pytest.raises(ValueError, match="grain_radius_m"):
        check_mesh(coarse_stl, grain_radius_m=0.0)


def test_load_user_stl_accepts_closed_mesh(coarse_stl: Path) -> None:
    assert load_user_stl(coarse_stl) == coarse_stl.resolve()


@pytest.mark.parametrize("hint", [(0.0, 0.0, 1.0), (0.0, 0.0, -1.0), (0.2, -0.1, 3.0)])
def test_write_rectangle_stl(tmp_path: Path, hint: tuple[float, float, float]) -> None:
    corners = np.array([[0, 0, 0.5], [0.2, 0, 0.5], [0.2, 0.1, 0.5], [0, 0.1, 0.5]])
    path = write_rectangle_stl(tmp_path / "wall.stl", corners, hint)
    points, tris = _triangles(path)
    assert tris.shape == (2, 3)
    p = points[tris]
    normals = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    areas = 0.5 * np.linalg.norm(normals, axis=1)
    assert areas.sum() == pytest.approx(0.02)
    expected = np.array([0.0, 0.0, math.copysign(1.0, hint[2])])
    assert np.allclose(normals / (2.0 * areas[:, None]), expected)
    text = path.read_text()
    assert text.count("facet normal") == 2
    assert f"facet normal 0.0 0.0 {expected[2]}" in text
    # A planar wall is open by nature, which is why it is never closed-checked.
    with pytest.raises(MeshError, match="boundary"):
        check_mesh(path)


def test_write_rectangle_stl_rejects_bad_input(tmp_path: Path) -> None:
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    with pytest.raises(MeshError, match="4x3"):
        write_rectangle_stl(tmp_path / "a.stl", square[:3], (0, 0, 1))
    with pytest.raises(MeshError, match="plane"):
        write_rectangle_stl(tmp_path / "b.stl", square, (1, 0, 0))
    with pytest.raises(MeshError, match="not a rectangle"):
        write_rectangle_stl(tmp_path / "c.stl", square[[0, 2, 1, 3]], (0, 0, 1))
    assert not list(tmp_path.iterdir())
