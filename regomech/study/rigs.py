"""The test rigs of a study: the wheel on its arm, time scaling, the single-wheel testbed and the triaxial cell."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import (
    Field,
    SerializerFunctionWrapHandler,
    field_validator,
    model_serializer,
    model_validator,
)

from regomech.study.strict import Int, Num
from regomech.study.wheel_geometry import WheelGeometry

from regomech.study.base import FrozenModel

if TYPE_CHECKING:  # the Study holds these tables; a check reads a Study
    from regomech.study.models import Study


# ---------------------------------------------------------------- wheel
class WheelConfig(FrozenModel):
    """A wheel on a pivoting arm digging into the filled bed (Knuth et al. 2012 rig).

    The arm pivots freely in the x-z plane about a pivot at the wheel-centre height, the
    effective mass hangs at the wheel, and the wheel spins about its axle (y). Sinkage is an
    outcome of the moment balance about the pivot, never prescribed.
    """

    geometry: WheelGeometry = WheelGeometry()
    stl_file: str | None = Field(
        None, pattern=r"^[A-Za-z0-9_./+-]+\.stl$", description="a user STL instead of the generated wheel"
    )
    arm_length_m: Num = Field(0.947, gt=0.05, le=10.0, description="pivot to wheel centre (Knuth et al. 2012)")
    effective_mass_kg: Num = Field(11.0, gt=0.01, le=2000.0, description="mass carried at the wheel (Knuth et al. 2012)")
    spin_rate_rads: Num = Field(0.3, ge=0.0, le=50.0, description="wheel angular speed (Knuth et al. 2012: 0.3 rad/s)")
    spin_direction: Literal[1, -1] = Field(
        1, description="+1 spins so the bottom of the wheel moves toward the pivot (-x): the soil's reaction pushes the wheel away"
    )
    arm_model: Literal["dynamic", "quasi_static"] = "dynamic"
    arm_damping_Nsm: Num = Field(0.0, ge=0.0, le=1e5, description="viscous damping on the arm (dynamic model)")
    quasi_static_gain_radsNm: Num = Field(
        1e-3, gt=0.0, le=10.0, description="arm rate per unit net moment (quasi-static model); converges in a "
        "time ~1/(gain L^2 k_soil) and chatters when too high (a 10 kg/8 cm wheel test: 1.5e-2 converged in 0.3 s, 5e-2 chattered)"
    )
    max_arm_rate_rads: Num = Field(0.1, gt=0.0, le=10.0, description="clamp on the arm angular speed")
    start_gap_m: Num = Field(0.002, ge=0.0, le=0.5, description="gap between the lowest grouser and the bed surface at the start")
    settle_s: Num = Field(0.3, ge=0.0, le=100.0, description="static-arm time before the spin starts (wheel comes to rest on the soil)")
    dig_s: Num = Field(3.0, gt=0.0, le=10000.0, description="spinning time")
    carriage_speed_ms: Num = Field(
        0.0, ge=-10.0, le=10.0, description="pivot translation speed along x (0 = digging in place, slip 1)"
    )
    output_every_s: Num = Field(0.005, gt=0.0, le=10.0, description="time between time-series rows")
    steady_window_fraction: Num = Field(
        0.5, gt=0.0, le=1.0, description="steady-state statistics over this last fraction of the dig"
    )
    render: bool = Field(True, description="write render.png (pyvista, off-screen)")


class TimeScalingConfig(FrozenModel):
    """The same dig at 1x and k x the spin rate (and the arm's carriage speed), each for the
    same number of revolutions, to show whether a DEM speed-up changes torque and sinkage."""

    factors: tuple[Annotated[Num, Field(gt=0.0, le=1000.0)], ...] = Field((1.0, 4.0), min_length=2, max_length=8)
    torque_tolerance: Num = Field(0.05, gt=0.0, le=1.0, description="torque change per wheel angle deemed safe "
                                  "(mean |T_k - T_1| over the angle bins / mean T_1)")
    sinkage_tolerance: Num = Field(0.10, gt=0.0, le=1.0, description="sinkage change per wheel angle deemed safe")
    angle_bins: int = Field(8, ge=2, le=200, description="wheel-angle bins over which the runs are compared")
    twins: int = Field(1, ge=0, le=4, description="extra k = 1 runs on the same bed with the spin rate perturbed "
                       "by 1e-6 x j: their per-angle change from k = 1 is the noise floor of the comparison")

    @field_validator("factors")
    @classmethod
    def _has_one(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if 1.0 not in v:
            raise ValueError("factors must include 1 (the reference rate)")
        if len(set(v)) != len(v):
            raise ValueError("factors must be distinct")
        return tuple(sorted(v))


# ---------------------------------------------------------------- single-wheel testbed
DEFAULT_TESTBED_LOAD_N = 25.0
#: Largest |drive_torque_Nm| / (W r_tip) accepted: a loose soil resists a torque coefficient of
#: well under 1 (0.69 at slip 0.75 in the reference study); beyond this the wheel spins out.
MAX_TORQUE_COEFFICIENT = 1.5


def _testbed_wheel() -> WheelGeometry:
    """The reference testbed wheel: a small grousered wheel (58 mm rim radius, 50 mm wide)."""
    return WheelGeometry(
        diameter_m=0.116, width_m=0.05, grouser_count=12, grouser_height_m=0.006,
        grouser_thickness_m=0.003, mesh_size_m=0.01,
    )


class TestbedConfig(FrozenModel):
    """A single-wheel testbed: the wheel on a free vertical slide (no arm) carries a constant
    load, a carriage drives it along +x at ``carriage_speed_ms`` while it spins about its
    (yawed) axle at the rate that gives the requested ``slip``.

    Slip i = 1 - v_x / (omega r), with v_x = v cos(beta) the carriage speed along the wheel's
    heading and r the radius named by ``slip_radius``; i < 0 is a braked wheel. The vertical
    degree of freedom follows Newton's law (soil force + load), so sinkage is an outcome.
    ``drive`` = "towed" or "torque" frees the spin instead: I domega/dt = T_drive + T_soil about
    the axle (T_drive = 0 towed, ``drive_torque_Nm`` with "torque"), and the slip is measured.
    Protocol: settle under the load with carriage and spin off until the slide carries the
    load within ``load_tolerance`` at rest, then spin and drive. Validation refuses a travel
    that does not fit before the far wall (check_testbed_fits, called by Study validation).
    """

    __test__ = False  # not a pytest test class despite its name

    geometry: WheelGeometry = Field(default_factory=_testbed_wheel)
    stl_file: str | None = Field(
        None, pattern=r"^[A-Za-z0-9_./+-]+\.stl$", description="a user STL (axle along y, centred) instead of the generated wheel"
    )
    normal_load_N: Num | None = Field(
        None, gt=0.0, le=1e5, description="vertical load carried by the slide; its mass is normal_load_N / g "
        "(default 25 N when neither this nor effective_mass_kg is given)"
    )
    effective_mass_kg: Num | None = Field(
        None, gt=0.0, le=1e4, description="instead of normal_load_N: the slide's mass (load = m g)"
    )
    slip: Num = Field(0.2, ge=-1.0, le=0.95, description="commanded slip i = 1 - v_x/(omega r); negative = braked")
    slip_angle_deg: Num = Field(
        0.0, ge=-60.0, le=60.0, description="yaw beta of the wheel about +z; the carriage keeps moving along +x"
    )
    slip_radius: Literal["rim", "grouser_tip"] = Field(
        "grouser_tip", description="radius r in the slip definition: the grouser tips (default: at i = 0 the "
        "lowest grouser tip does not slide over the ground; on the rim radius i = 0 already sweeps the tips "
        "backward by h/r) or the rim; the slip on both radii is recorded"
    )
    drive: Literal["slip", "towed", "torque"] = Field(
        "slip", description="how the spin is set: 'slip' prescribes the spin rate from testbed.slip; 'towed' "
        "leaves the wheel free about its axle (no motor torque); 'torque' applies testbed.drive_torque_Nm. In "
        "'towed' and 'torque' the spin follows I domega/dt = T_drive + T_soil and the slip is measured"
    )
    drive_torque_Nm: Num | None = Field(
        None, ge=-1e4, le=1e4, description="motor torque about the axle for drive = 'torque' (positive drives the "
        "wheel forward); |T| at most 1.5 W r_tip (checked with the study)"
    )
    wheel_inertia_kgm2: Num | None = Field(
        None, gt=0.0, le=1e4, description="moment of inertia about the axle when the spin is free (default: a "
        "uniform disc of the slide's mass and the rim radius, m r^2 / 2)"
    )
    carriage_speed_ms: Num = Field(
        0.1, gt=0.0, le=5.0, description="carriage speed along +x (default 0.1 m/s, a DEM speed-up over a rig's "
        "0.01-0.05 m/s: wheel inertial number about 0.008-0.013 at slips 0.2-0.5; bench/testbed_cost.py)"
    )
    travel_m: Num = Field(
        0.15, gt=0.0, le=50.0, description="carriage travel while driving (default 0.15 m: the reference wheel is "
        "steady from 0.05 m at slip 0.2 and from 0.075 m at slip 0.5 in a 7 cm bed, bench/testbed_cost.py; the 10 cm "
        "bed of studies/single_wheel_testbed.toml has a start-up of 0.09 m braked and 0.12-0.15 m driven, so that "
        "study drives 0.30 m)"
    )
    start_gap_m: Num = Field(0.002, ge=0.0, le=0.5, description="gap between the lowest grouser and the bed surface at the start")
    wall_margin_diameters: Num = Field(
        3.0, ge=0.0, le=100.0, description="clearance from the end walls at start and end of travel, in largest grain diameters"
    )
    load_tolerance: Num = Field(
        0.05, gt=0.0, le=0.5, description="settled when the vertical soil force over a settle chunk is within this fraction of the load"
    )
    rest_speed_ms: Num = Field(0.002, gt=0.0, le=1.0, description="settled when the slide speed is below this")
    settle_chunk_s: Num = Field(0.02, gt=0.0, le=10.0, description="settle check interval (forces averaged over it)")
    settle_min_s: Num = Field(0.1, ge=0.0, le=100.0, description="settle at least this long")
    settle_max_s: Num = Field(1.0, gt=0.0, le=1000.0, description="give up settling after this long (the run then fails loudly)")
    settle_damping_Nsm: Num | None = Field(
        None, ge=0.0, le=1e6, description="viscous damping on the slide while settling (default: critical for a soil "
        "stiffness of load / mean grain diameter, 2 m sqrt(g/d))"
    )
    drive_damping_Nsm: Num = Field(0.0, ge=0.0, le=1e6, description="viscous damping on the slide while driving")
    output_every_s: Num = Field(0.005, gt=0.0, le=10.0, description="time between time-series rows")
    n_blocks: Int = Field(10, ge=4, le=200, description="blocks of the drive for the steady-state drift test")
    min_steady_blocks: Int = Field(4, ge=3, le=100, description="shortest steady window, in blocks")
    drift_t: Num = Field(
        2.0, gt=0.0, le=10.0, description="a channel drifts when |slope of its block means| > drift_t x its standard error"
    )
    render: bool = Field(True, description="write render.png (pyvista, off-screen)")

    @model_validator(mode="after")
    def _consistent(self) -> "TestbedConfig":
        if self.normal_load_N is not None and self.effective_mass_kg is not None:
            raise ValueError("give testbed.normal_load_N or testbed.effective_mass_kg, not both")
        if self.min_steady_blocks > self.n_blocks:
            raise ValueError("testbed.min_steady_blocks must not exceed testbed.n_blocks")
        if self.settle_min_s > self.settle_max_s:
            raise ValueError("testbed.settle_min_s must not exceed testbed.settle_max_s")
        if self.drive == "torque" and self.drive_torque_Nm is None:
            raise ValueError("testbed.drive = 'torque' needs testbed.drive_torque_Nm (the motor torque about the axle, N m)")
        if self.drive != "slip" and "slip" in self.model_fields_set:
            raise ValueError(
                f"testbed.slip = {self.slip:g} is the commanded slip of testbed.drive = 'slip'; with drive = "
                f"'{self.drive}' the spin is free and the slip is measured: remove testbed.slip"
            )
        if self.drive != "torque" and self.drive_torque_Nm is not None:
            raise ValueError(
                f"testbed.drive_torque_Nm = {self.drive_torque_Nm:g} N m is used only with testbed.drive = 'torque' "
                f"(drive = '{self.drive}'{': a towed wheel has no motor torque' if self.drive == 'towed' else ''})"
            )
        return self

    @model_serializer(mode="wrap")
    def _omit_outcome_slip(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        """Dumps leave ``slip`` out when the spin is free (towed or torque-driven): it is then an
        outcome, and refused as an input."""
        data: dict[str, Any] = handler(self)
        if self.drive != "slip":
            data.pop("slip", None)
        return data

    def load_N(self, g: float) -> float:
        """The vertical load W the slide carries (N)."""
        if self.effective_mass_kg is not None:
            return self.effective_mass_kg * g
        return self.normal_load_N if self.normal_load_N is not None else DEFAULT_TESTBED_LOAD_N

    def mass_kg(self, g: float) -> float:
        """The slide's mass: the inertia of the vertical degree of freedom."""
        return self.effective_mass_kg if self.effective_mass_kg is not None else self.load_N(g) / g

    def footprint_half_extents_m(self, outer_radius_m: float, width_m: float) -> tuple[float, float]:
        """Half extents (x, y) of the yawed wheel's bounding box."""
        b = math.radians(self.slip_angle_deg)
        ex = outer_radius_m * abs(math.cos(b)) + 0.5 * width_m * abs(math.sin(b))
        ey = outer_radius_m * abs(math.sin(b)) + 0.5 * width_m * abs(math.cos(b))
        return ex, ey

    def inertia_kgm2(self, g: float, rim_radius_m: float) -> float:
        """Moment of inertia about the axle of the free spin (``wheel_inertia_kgm2`` or m r_rim^2 / 2)."""
        if self.wheel_inertia_kgm2 is not None:
            return self.wheel_inertia_kgm2
        return 0.5 * self.mass_kg(g) * rim_radius_m**2

    @property
    def spin_free(self) -> bool:
        """True when the spin follows Newton's law (towed or prescribed torque), not the slip."""
        return self.drive != "slip"

    @property
    def drive_s(self) -> float:
        """Driving time: the travel at the carriage speed."""
        return self.travel_m / self.carriage_speed_ms


def check_testbed_fits(study: "Study") -> None:
    """Refuse a testbed whose travel (plus wall margins) does not fit along the bed, or whose
    yawed wheel does not fit across it; the message names the fields. A user STL is checked
    later, when its size is known (regomech.experiments.testbed.plan_testbed)."""
    tb = study.testbed
    if tb.drive == "torque" and tb.stl_file is None:
        assert tb.drive_torque_Nm is not None
        load = tb.load_N(study.gravity_ms2)
        limit = MAX_TORQUE_COEFFICIENT * load * tb.geometry.outer_radius_m
        if abs(tb.drive_torque_Nm) > limit:
            raise ValueError(
                f"testbed.drive_torque_Nm = {tb.drive_torque_Nm:g} N m is out of range for this wheel: allowed "
                f"{-limit:.4g} to {limit:.4g} N m, |T| <= {MAX_TORQUE_COEFFICIENT:g} W r_tip (load W = {load:.4g} N, "
                f"grouser-tip radius {tb.geometry.outer_radius_m:.4g} m); a soil carrying W resists far less, so the "
                f"wheel would spin up without bound (N mm given as N m?)"
            )
    if tb.stl_file is not None:
        return
    rmax = max(g.max_radius_m() for g in study.layer_grains())
    margin = tb.wall_margin_diameters * 2.0 * rmax
    ex, ey = tb.footprint_half_extents_m(tb.geometry.outer_radius_m, tb.geometry.width_m)
    need_len = 2.0 * (ex + margin) + tb.travel_m
    if need_len > study.bed.length_m * (1.0 + 1e-12):
        raise ValueError(
            f"testbed.travel_m = {tb.travel_m:.4g} m does not fit in bed.length_m = {study.bed.length_m:.4g} m: "
            f"start and end clearances (yawed wheel half-length {ex:.4g} m + testbed.wall_margin_diameters = "
            f"{tb.wall_margin_diameters:g} grain diameters = {margin:.4g} m, at each end) need "
            f"bed.length_m >= {need_len:.4g} m, or testbed.travel_m <= {study.bed.length_m - 2.0 * (ex + margin):.4g} m"
        )
    need_w = 2.0 * (ey + margin)
    if need_w > study.bed.width_m * (1.0 + 1e-12):
        raise ValueError(
            f"bed.width_m = {study.bed.width_m:.4g} m is too narrow for the testbed wheel at "
            f"testbed.slip_angle_deg = {tb.slip_angle_deg:g} (half-width {ey:.4g} m + margin {margin:.4g} m "
            f"each side): it must be >= {need_w:.4g} m"
        )


# ---------------------------------------------------------------- triaxial
class ServoGains(FrozenModel):
    """PI gains of the lateral stress servo (LIGGGHTS mesh/surface/stress/servo, ctrlPV force)."""

    kp: Num = Field(1.0, gt=0.0, le=100.0)
    ki: Num = Field(200.0, ge=0.0, le=1e4, description="integral gain: 20 left a ~1.3 % bias in shear, 200 holds sigma3 within 0.3 %")
    vel_max_ms: Num = Field(0.1, gt=0.0, le=10.0)


class CylinderCell(FrozenModel):
    """The cylindrical cell (``triaxial.cell = "cylinder"``): a regular polygon of ``staves`` planar
    servo staves around the specimen's axis, each servoing sigma3 x its current face area along its
    outward normal; the diameter is ``triaxial.sample_width_m`` (twice the polygon's apothem)."""

    staves: Int = Field(
        12, ge=6, le=48, description="number of planar staves of the polygonal membrane (6 to 48; "
        "12 makes a polygon whose area is 1.1 % above the inscribed circle's)"
    )
    roundness_tolerance: Num = Field(
        0.15, gt=0.0, le=0.5, description="fail if the out-of-roundness during shear (spread of the staves' "
        "radii about the polygon's best-fit centre / mean radius) exceeds this"
    )
    radial_stress_worst_band: Num = Field(
        0.10, gt=0.0, le=1.0, description="fail if the worst radial-stress error of any history row "
        "during shear (all staves together) leaves sigma3 x (1 +- this)"
    )


class CoreSpec(FrozenModel):
    """Where the core is taken from the study's filled bed (``triaxial.specimen = "core"``): a
    vertical cylinder ``triaxial.sample_width_m`` across and ``height_to_width`` x that tall, its
    grains chosen by their centres (a grain whose centre lies inside is in the core)."""

    centre_x_m: Num = Field(0.0, ge=-10.0, le=10.0, description="core axis x in the bed (the bed's centre is 0)")
    centre_y_m: Num = Field(0.0, ge=-10.0, le=10.0, description="core axis y in the bed (the bed's centre is 0)")
    base_height_m: Num | None = Field(
        None, ge=0.0, le=10.0, description="height of the core's bottom above the bed floor (default: "
        "clearance_grains largest-grain diameters)"
    )
    clearance_grains: Num = Field(
        3.0, ge=2.0, le=20.0, description="least distance from the core to the bed's side walls, floor and "
        "surface, in largest-grain diameters (the packing is ordered within about 2-3 diameters of a wall)"
    )


class TriaxialConfig(FrozenModel):
    """A servo triaxial cell: lateral walls (``cell = "cube"``: four planar walls of a prism;
    ``"cylinder"``: the staves of a polygonal cylinder) servo sigma3 x face area, the platens
    consolidate to sigma3 and then shear at a constant axial strain rate."""

    cell: Literal["cube", "cylinder"] = Field(
        "cube", description="cube: a square prism in six planar walls; cylinder: a polygonal cylinder of "
        "servo staves (triaxial.cylinder)"
    )
    cylinder: CylinderCell = Field(default_factory=CylinderCell)
    specimen: Literal["poured", "core"] = Field(
        "poured", description="poured: a loose cloud poured into the cell and consolidated; core: a cylinder "
        "of grains taken out of the study's filled bed (triaxial.core), positions kept (cell = 'cylinder')"
    )
    core: CoreSpec = Field(default_factory=CoreSpec)

    confining_pressures_Pa: tuple[Annotated[Num, Field(ge=50.0, le=1e8)], ...] = Field(
        (5e3, 10e3, 20e3, 40e3), min_length=1, max_length=20
    )
    sample_width_m: Num = Field(0.06, gt=0.001, le=2.0)
    height_to_width: Num = Field(1.0, ge=0.5, le=3.0)
    initial_solid_fraction: Num = Field(0.35, gt=0.05, le=0.5, description="loose cloud the sample is poured into")
    consolidation_friction: Num | None = Field(
        None, ge=0.0, le=2.0, description="friction during consolidation (lower = denser sample); default: contact.friction"
    )
    axial_strain_rate_per_s: Num = Field(0.5, gt=0.0, le=100.0)
    max_axial_strain: Num = Field(0.15, gt=0.005, le=0.6)
    consolidation_s: Num = Field(0.3, gt=0.0, le=100.0)
    servo: ServoGains = ServoGains()
    lateral_stress_band: Num = Field(
        0.05, gt=0.0, le=0.5, description="fail if the mean lateral stress during shear leaves sigma3 x (1 +- band)"
    )
    gravity: bool = Field(False, description="apply the study's gravity to the sample (off: the cell tests the soil, not its weight)")
    cohesion: Literal["free", "zero"] = "free"
    output_every_strain: Num = Field(0.001, gt=0.0, le=0.05)

    @field_validator("confining_pressures_Pa")
    @classmethod
    def _distinct(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if len(set(v)) != len(v):
            raise ValueError("confining pressures must be distinct")
        return tuple(sorted(v))

    @model_validator(mode="after")
    def _cylinder_table_needs_cylinder(self) -> "TriaxialConfig":
        if self.cell != "cylinder" and "cylinder" in self.model_fields_set:
            raise ValueError(
                f"triaxial.cylinder is read only with triaxial.cell = 'cylinder' (cell = '{self.cell}'): "
                "set cell = 'cylinder' or remove the [triaxial.cylinder] table"
            )
        if self.specimen != "core" and "core" in self.model_fields_set:
            raise ValueError(
                f"triaxial.core is read only with triaxial.specimen = 'core' (specimen = '{self.specimen}'): "
                "set specimen = 'core' or remove the [triaxial.core] table"
            )
        if self.specimen == "core" and self.cell != "cylinder":
            raise ValueError(
                f"triaxial.cell = '{self.cell}': a core (triaxial.specimen = 'core') is cut as a cylinder and "
                "tested in the cylindrical cell; set cell = 'cylinder'"
            )
        return self

    @model_serializer(mode="wrap")
    def _omit_unused_cylinder(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        """Dumps leave the ``cylinder`` table out of a cube cell and the ``core`` table (and the
        default ``specimen = "poured"``) out of a poured specimen: they are refused there as inputs
        (a dump read back, as a sweep case is, must validate), and a poured study's case ID stays
        what it was before cores existed."""
        data: dict[str, Any] = handler(self)
        if self.cell != "cylinder":
            data.pop("cylinder", None)
        if self.specimen != "core":
            data.pop("core", None)
            data.pop("specimen", None)
        return data


def core_placement(study: "Study") -> tuple[float, float, float]:
    """(core base height, core height, clearance) in metres, from ``triaxial`` and the grains."""
    tri = study.triaxial
    clearance = tri.core.clearance_grains * 2.0 * study.grains.max_radius_m()
    base = clearance if tri.core.base_height_m is None else tri.core.base_height_m
    return base, tri.height_to_width * tri.sample_width_m, clearance


def core_fit_problems(study: "Study", surface_height_m: float | None = None) -> list[str]:
    """Why the core of ``study`` does not fit its bed (empty if it does), each naming the field and
    its allowed range. The surface is ``bed.fill_height_m`` before the fill, the measured surface
    (``fill/bed.json`` ``surface_height_m``) once it has run."""
    tri, bed = study.triaxial, study.bed
    radius = 0.5 * tri.sample_width_m
    base, height, clear = core_placement(study)
    problems = []
    if bed.layers:
        problems.append(
            f"bed.layers: a core is taken from a bed of one material (the cell has one grain type); this bed has "
            f"{len(bed.layers)} layers"
        )
    for name, centre, size in (("x", tri.core.centre_x_m, bed.length_m), ("y", tri.core.centre_y_m, bed.width_m)):
        room = 0.5 * size - radius - clear
        if room < 0.0:
            problems.append(
                f"triaxial.sample_width_m = {tri.sample_width_m:.4g} m: the core and its clearance of "
                f"triaxial.core.clearance_grains = {tri.core.clearance_grains:g} largest-grain diameters "
                f"({clear:.4g} m) to each wall need a bed at least {2 * (radius + clear):.4g} m along {name} "
                f"(it is {size:.4g} m); allowed sample_width_m <= {max(0.0, size - 2 * clear):.4g} m"
            )
        elif abs(centre) > room * (1.0 + 1e-12):
            problems.append(
                f"triaxial.core.centre_{name}_m = {centre:.4g} m puts the core within {clear:.4g} m "
                f"(clearance_grains = {tri.core.clearance_grains:g} diameters) of a side wall; allowed range "
                f"{-room:.4g} to {room:.4g} m"
            )
    surface = bed.fill_height_m if surface_height_m is None else surface_height_m
    what = "bed.fill_height_m" if surface_height_m is None else "the filled bed's measured surface"
    top_room = surface - clear - height
    if top_room < clear:
        problems.append(
            f"triaxial.height_to_width = {tri.height_to_width:g}: a core {height:.4g} m tall with {clear:.4g} m "
            f"clearance below and above needs a bed at least {height + 2 * clear:.4g} m deep ({what} is "
            f"{surface:.4g} m)"
        )
    elif not (clear * (1.0 - 1e-12) <= base <= top_room * (1.0 + 1e-12)):
        problems.append(
            f"triaxial.core.base_height_m = {base:.4g} m: the core ({height:.4g} m tall) must stay "
            f"{clear:.4g} m (clearance_grains = {tri.core.clearance_grains:g} diameters) above the floor and below "
            f"the surface ({what}: {surface:.4g} m); allowed range {clear:.4g} to {top_room:.4g} m"
        )
    return problems


