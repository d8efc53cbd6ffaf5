"""Geometry checked before the fill (issue 13 item 5): a user STL and the wheel's fit in the bed.

The wheel and testbed planners (regomech.experiments.wheel.plan_wheel, regomech.experiments.testbed.plan_testbed)
place the wheel on the settled bed surface, which is known only after the fill. Everything
that can be judged from the study alone is judged here, at the nominal fill height, so a bad
STL or a wheel too large for the bed is a ConfigError (exit 2) before any engine runs
instead of a failure after minutes of filling. The planners keep their own checks on the
real surface.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from regomech.study.models import Study
from regomech.errors import ConfigError, MeshError

#: Steps that put the digging wheel (study.wheel) into the bed.
WHEEL_STEPS = frozenset({"wheel", "time_scaling"})
#: A wheel wider than this many metres is not a rover wheel: STL coordinates are metres.
MAX_WHEEL_EXTENT_M = 5.0
#: The bounding-box centre may sit off the axle by this fraction of the half-extent
#: (an odd grouser count makes the box slightly asymmetric; a shifted mesh is far off).
CENTRE_TOLERANCE = 0.05


@dataclass(frozen=True)
class WheelShape:
    """What placement needs of a wheel: outer radius in the x-z plane and width along y."""

    outer_radius_m: float
    width_m: float
    source: str  # the field that set it, for messages


def user_stl_shape(stl_file: str, field: str, grain_radius_m: float) -> WheelShape:
    """Check a user STL (readable, closed, manifold, wound consistently, finite, metres,
    centred on the axle at the origin) and return its shape; ConfigError naming ``field``."""
    from regomech.experiments.meshes import check_mesh, load_user_stl

    try:
        path = load_user_stl(Path(stl_file), grain_radius_m)
        report = check_mesh(path, None)
    except MeshError as err:
        raise ConfigError(f"{field}: {err}") from None
    size = report.bbox_size
    extent = max(size)
    if extent > MAX_WHEEL_EXTENT_M:
        raise ConfigError(
            f"{field}: {stl_file} is {extent:.4g} units across: STL coordinates are metres, and a wheel is at most "
            f"{MAX_WHEEL_EXTENT_M:g} m; it looks like millimetres (that would be {extent / 1000:.4g} m): scale it by 0.001"
        )
    if report.signed_volume_m3 is not None and report.signed_volume_m3 < 0:
        raise ConfigError(
            f"{field}: {stl_file} is wound inside out (negative enclosed volume {report.signed_volume_m3:.4g} m3): "
            "its normals must point out of the wheel; flip every triangle"
        )
    for axis, lo, hi in zip("xyz", report.bbox_min, report.bbox_max):
        centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        if abs(centre) > CENTRE_TOLERANCE * half:
            raise ConfigError(
                f"{field}: {stl_file} is not centred on the axle: its bounding box spans {lo:.4g} to {hi:.4g} m along "
                f"{axis} (centre {centre:.4g} m); the wheel must be centred at the origin with its axle along y: "
                f"translate it by {-centre:.4g} m along {axis}"
            )
    return WheelShape(0.5 * max(size[0], size[2]), size[1], field)


def _rmax(study: Study) -> float:
    return max(g.max_radius_m() for g in study.layer_grains())


def min_bed_length_m(study: Study, outer_radius_m: float) -> float:
    """The length a dig bed must exceed for a wheel of this outer radius: the wheel plus four of the
    largest grain radii each side."""
    return 2.0 * (outer_radius_m + 4 * _rmax(study))


def check_wheel_fits(study: Study, shape: WheelShape) -> None:
    """The dig wheel (study.wheel) fits the bed and domain, as plan_wheel will require on the
    settled surface, here at the nominal bed.fill_height_m."""
    rmax = _rmax(study)
    bed = study.bed
    outer, width = shape.outer_radius_m, shape.width_m
    need_length = min_bed_length_m(study, outer)
    if need_length >= bed.length_m:
        raise ConfigError(
            f"{shape.source}: the wheel (outer diameter {2 * outer:.4g} m) is too large for bed.length_m = "
            f"{bed.length_m:.4g} m: the bed must be longer than {need_length:.4g} m (wheel plus four grain "
            "radii each side), or the wheel smaller"
        )
    if width + 4 * rmax > bed.width_m:
        raise ConfigError(
            f"{shape.source}: the wheel ({width:.4g} m wide) is too wide for bed.width_m = {bed.width_m:.4g} m: "
            f"the bed must be at least {width + 4 * rmax:.4g} m wide"
        )
    need_top = bed.fill_height_m + rmax + study.wheel.start_gap_m + 2.0 * outer + 4 * rmax
    if need_top > bed.domain_height_m:
        raise ConfigError(
            f"{shape.source}: the wheel (outer radius {outer:.4g} m) above a bed filled to bed.fill_height_m = "
            f"{bed.fill_height_m:.4g} m needs a domain at least {need_top:.4g} m high; bed.box_height_m is "
            f"{bed.domain_height_m:.4g} m"
        )


def check_testbed_wheel_fits(study: Study, shape: WheelShape) -> None:
    """The testbed wheel (yawed) fits the travel, the width and the domain, as plan_testbed
    will require on the settled surface, here at the nominal bed.fill_height_m."""
    tb = study.testbed
    rmax = _rmax(study)
    bed = study.bed
    margin = tb.wall_margin_diameters * 2.0 * rmax
    ex, ey = tb.footprint_half_extents_m(shape.outer_radius_m, shape.width_m)
    need_len = 2.0 * (ex + margin) + tb.travel_m
    if need_len > bed.length_m * (1.0 + 1e-12):
        raise ConfigError(
            f"{shape.source}: testbed.travel_m = {tb.travel_m:.4g} m with a wheel of half-length {ex:.4g} m and "
            f"wall margins of {margin:.4g} m needs bed.length_m >= {need_len:.4g} m; it is {bed.length_m:.4g} m"
        )
    if 2.0 * (ey + margin) > bed.width_m * (1.0 + 1e-12):
        raise ConfigError(
            f"{shape.source}: the testbed wheel (half-width {ey:.4g} m + margin {margin:.4g} m each side) needs "
            f"bed.width_m >= {2 * (ey + margin):.4g} m; it is {bed.width_m:.4g} m"
        )
    need_top = bed.fill_height_m + rmax + tb.start_gap_m + 2.0 * shape.outer_radius_m + 4.0 * rmax
    if need_top > bed.domain_height_m:
        raise ConfigError(
            f"{shape.source}: the testbed wheel (outer radius {shape.outer_radius_m:.4g} m) above a bed filled to "
            f"bed.fill_height_m = {bed.fill_height_m:.4g} m needs a domain at least {need_top:.4g} m high; "
            f"bed.box_height_m is {bed.domain_height_m:.4g} m"
        )


def check_study_geometry(study: Study) -> None:
    """Refuse, before any engine run, a user STL that is unusable and a wheel that cannot fit
    the bed or the domain (ConfigError naming the field)."""
    grain_r = min(g.min_radius_m() for g in study.layer_grains())
    if WHEEL_STEPS.intersection(study.steps):
        wc = study.wheel
        if wc.stl_file is not None:
            shape = user_stl_shape(wc.stl_file, "wheel.stl_file", grain_r)
        else:
            shape = WheelShape(wc.geometry.outer_radius_m, wc.geometry.width_m, "wheel.geometry")
        check_wheel_fits(study, shape)
    if "testbed" in study.steps:
        tb = study.testbed
        if tb.stl_file is not None:
            shape = user_stl_shape(tb.stl_file, "testbed.stl_file", grain_r)
        else:
            shape = WheelShape(tb.geometry.outer_radius_m, tb.geometry.width_m, "testbed.geometry")
        check_testbed_wheel_fits(study, shape)
