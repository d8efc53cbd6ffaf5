"""Study files: TOML validated into typed, frozen models before anything runs.

All quantities are SI. Names carry a unit suffix where the unit is not obvious
(``density_kgm3``, ``thickness_m``). Every validation failure becomes one
:class:`~regomech.errors.ConfigError` whose message names each offending field
(dotted path) and what is allowed, so nothing runs on a bad study.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    field_validator,
    model_serializer,
    model_validator,
)

from regomech.errors import ConfigError
from regomech.strict import Int, Num
from regomech.wheel_geometry import WheelGeometry
from regomech.numerics import rayleigh_time_s

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

GRAVITY_PRESETS_MS2: dict[str, float] = {"earth": 9.81, "mars": 3.71, "moon": 1.62}

# A step above this fraction of the smallest grain's Rayleigh time is refused: bench/timestep.py
# measured that at 0.3 a bed never settles (+1.4 % density, +35 % static wheel sinkage) and at
# 0.25 the dig torque is still +12 %, while 0.05-0.20 agree within the scatter. The default
# automatic fraction 0.15 sits in the converged range.
MAX_RAYLEIGH_FRACTION = 0.25
DEFAULT_RAYLEIGH_FRACTION = 0.15


class _Model(BaseModel):
    """Base: unknown keys are errors, models are immutable once validated."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


# ---------------------------------------------------------------- engine
class EngineConfig(_Model):
    """What a study may say about the engine: MPI ranks and the wall-time limit of one run.

    Which programs run is not study data: ``executable``, ``mpirun`` and ``mpirun_args`` come
    only from the environment (``REGOMECH_LIGGGHTS``, ``REGOMECH_MPIRUN``,
    ``REGOMECH_MPIRUN_ARGS``) or the user's ``~/.config/regomech/engine.toml``
    (:func:`regomech.engine.engine_settings`). The three fields stay here at their defaults only
    so that resolved studies (``study.json``) and their hashes are unchanged; a study (or a sweep
    parameter) that sets any of them to another value is refused.
    """

    executable: str = Field("liggghts", description="fixed; set REGOMECH_LIGGGHTS or the user engine.toml")
    ranks: Int = Field(1, ge=1, le=4096, description="MPI ranks per run")
    mpirun: str = Field("mpirun", description="fixed; set REGOMECH_MPIRUN or the user engine.toml")
    mpirun_args: tuple[str, ...] = Field((), description="fixed; set REGOMECH_MPIRUN_ARGS or the user engine.toml")
    walltime_s: Num = Field(4 * 3600.0, gt=0, le=30 * 86400, description="wall-time limit of one run")

    @model_validator(mode="before")
    @classmethod
    def _no_programs(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        defaults = {"executable": "liggghts", "mpirun": "mpirun", "mpirun_args": []}
        where = {"executable": "REGOMECH_LIGGGHTS", "mpirun": "REGOMECH_MPIRUN", "mpirun_args": "REGOMECH_MPIRUN_ARGS"}
        for key, default in defaults.items():
            if key not in data:
                continue
            value = data[key]
            same = list(value) == default if isinstance(value, (list, tuple)) else value == default
            if not same:
                raise ValueError(
                    f"engine.{key} = {value!r}: a study cannot choose which programs run (a study file is "
                    f"data); set {where[key]} in the environment or '{key}' in "
                    f"~/.config/regomech/engine.toml ($XDG_CONFIG_HOME/regomech/engine.toml)"
                )
        return data


# ---------------------------------------------------------------- grains
class DiscreteSizes(_Model):
    """A discrete size distribution: radii with their mass fractions."""

    kind: Literal["discrete"] = "discrete"
    radii_m: tuple[Annotated[Num, Field(gt=1e-6, lt=0.5)], ...] = Field(..., min_length=1, max_length=20)
    mass_fractions: tuple[Annotated[Num, Field(gt=0, le=1)], ...] = Field(..., min_length=1, max_length=20)

    @model_validator(mode="after")
    def _consistent(self) -> "DiscreteSizes":
        if len(self.radii_m) != len(self.mass_fractions):
            raise ValueError(
                f"radii_m has {len(self.radii_m)} entries but mass_fractions has "
                f"{len(self.mass_fractions)}: they must have the same length"
            )
        s = sum(self.mass_fractions)
        if abs(s - 1.0) > 1e-6:
            raise ValueError(f"mass_fractions sum to {s:.6g}; they must sum to 1")
        if len(set(self.radii_m)) != len(self.radii_m):
            raise ValueError("radii_m must be distinct")
        return self

    def bins(self) -> list[tuple[float, float]]:
        return list(zip(self.radii_m, self.mass_fractions))


class LogNormalSizes(_Model):
    """Log-normal radius distribution (by mass), discretised into ``n_bins`` radii for the engine."""

    kind: Literal["lognormal"] = "lognormal"
    median_radius_m: Num = Field(..., gt=1e-6, lt=0.5)
    sigma: Num = Field(..., gt=0.0, le=1.0, description="standard deviation of ln(radius)")
    n_bins: Int = Field(5, ge=2, le=20)
    truncate_sigmas: Num = Field(2.0, gt=0.5, le=4.0)

    def bins(self) -> list[tuple[float, float]]:
        """Equal-width bins in ln r over +-truncate_sigmas, mass fraction from the normal CDF."""
        lo, hi = -self.truncate_sigmas, self.truncate_sigmas
        edges = [lo + (hi - lo) * i / self.n_bins for i in range(self.n_bins + 1)]
        cdf = [0.5 * (1 + math.erf(e / math.sqrt(2))) for e in edges]
        total = cdf[-1] - cdf[0]
        out = []
        for i in range(self.n_bins):
            mid = 0.5 * (edges[i] + edges[i + 1])
            r = self.median_radius_m * math.exp(mid * self.sigma)
            out.append((r, (cdf[i + 1] - cdf[i]) / total))
        return out


SizeDistribution = Annotated[Union[DiscreteSizes, LogNormalSizes], Field(discriminator="kind")]


class SphereShape(_Model):
    kind: Literal["sphere"] = "sphere"


class ClumpShape(_Model):
    """A rigid multisphere clump of 2-3 equal spheres in a row; aspect = length / width."""

    kind: Literal["multisphere"] = "multisphere"
    n_spheres: Int = Field(2, ge=2, le=3)
    aspect_ratio: Num = Field(1.5, ge=1.05, le=3.0)

    @model_validator(mode="after")
    def _reachable(self) -> "ClumpShape":
        # spheres of radius r, centres spaced s along x: length = 2r + (n-1)s, s <= 2r
        max_aspect = 1.0 + (self.n_spheres - 1)
        if self.aspect_ratio > max_aspect:
            raise ValueError(
                f"aspect_ratio {self.aspect_ratio} cannot be reached with {self.n_spheres} "
                f"touching spheres: allowed range [1.05, {max_aspect}]"
            )
        return self


GrainShape = Annotated[Union[SphereShape, ClumpShape], Field(discriminator="kind")]


class Grains(_Model):
    density_kgm3: Num = Field(2600.0, gt=100.0, lt=25000.0, description="particle (solid) density")
    size: SizeDistribution = DiscreteSizes(radii_m=(0.007, 0.008, 0.009), mass_fractions=(0.3, 0.4, 0.3))
    shape: GrainShape = SphereShape()

    def bins(self) -> list[tuple[float, float]]:
        return self.size.bins()

    def min_radius_m(self) -> float:
        """Smallest sphere radius in the grain set (clump spheres are scaled to the clump's volume)."""
        return min(self.sphere_radius_m(r) for r, _ in self.bins())

    def max_radius_m(self) -> float:
        return max(self.bounding_radius_m(r) for r, _ in self.bins())

    def sphere_radius_m(self, r_equiv: float) -> float:
        """Radius of each sphere of a clump whose volume-equivalent radius is ``r_equiv``."""
        if isinstance(self.shape, SphereShape):
            return r_equiv
        return r_equiv * clump_volume_scale(self.shape) ** (-1.0 / 3.0)

    def bounding_radius_m(self, r_equiv: float) -> float:
        if isinstance(self.shape, SphereShape):
            return r_equiv
        rs = self.sphere_radius_m(r_equiv)
        return rs * self.shape.aspect_ratio

    def mean_radius_m(self) -> float:
        """Mass-weighted mean (volume-equivalent) radius."""
        return sum(r * f for r, f in self.bins())


def clump_sphere_offsets(shape: ClumpShape) -> list[float]:
    """x offsets (in sphere radii) of the spheres of a clump centred on the origin."""
    n = shape.n_spheres
    spacing = 2.0 * (shape.aspect_ratio - 1.0) / (n - 1)
    return [(i - (n - 1) / 2.0) * spacing for i in range(n)]


def clump_volume_scale(shape: ClumpShape) -> float:
    """Clump volume in units of one sphere's volume (overlaps removed analytically)."""
    offs = clump_sphere_offsets(shape)
    d = offs[1] - offs[0]  # centre distance in radii (< 2 means overlap)
    # volume of the lens of two unit spheres at distance d: pi (4+d)(2-d)^2 / 12
    lens = math.pi * (4 + d) * (2 - d) ** 2 / 12.0 if d < 2 else 0.0
    n = shape.n_spheres
    return (n * 4.0 / 3.0 * math.pi - (n - 1) * lens) / (4.0 / 3.0 * math.pi)


# ---------------------------------------------------------------- contact
RollingModel = Literal["off", "cdt", "epsd", "epsd2", "epsd3"]


class Contact(_Model):
    """Hertz-Mindlin contact with optional rolling resistance and SJKR cohesion."""

    youngs_modulus_Pa: Num = Field(
        5e6, ge=5e6, lt=1e12, description="LIGGGHTS refuses softer grains in SI units (its soft_particles limit)"
    )
    poisson_ratio: Num = Field(0.3, gt=0.0, lt=0.5)
    restitution: Num = Field(0.3, gt=0.05, le=1.0, description="LIGGGHTS needs more than 0.05")
    friction: Num = Field(0.5, ge=0.0, le=2.0, description="particle-particle sliding friction")
    wall_friction: Num = Field(0.5, ge=0.0, le=2.0, description="particle-wall (and wheel) friction")
    rolling_model: RollingModel = "epsd2"
    rolling_friction: Num = Field(0.1, ge=0.0, le=1.0)
    rolling_viscous_damping: Num = Field(
        0.3, ge=0.0, le=1.0, description="viscous rolling damping of the epsd and epsd3 models (unused otherwise)"
    )
    rolling_stiffness_coeff: Num = Field(
        1.0, gt=0.0, le=100.0, description="epsd3 rolling stiffness prefactor (Ai et al. 2011; unused otherwise)"
    )
    cohesion_energy_density_Jm3: Num = Field(
        0.0, ge=0.0, le=1e8, description="SJKR cohesion energy density (0 = no cohesion)"
    )

    @model_validator(mode="after")
    def _rolling(self) -> "Contact":
        if self.rolling_model == "off" and self.rolling_friction != 0.0:
            raise ValueError("rolling_friction must be 0 when rolling_model = 'off'")
        check_cohesion(self, "contact.cohesion_energy_density_Jm3")
        return self


#: Largest overlap / radius at which SJKR cohesion alone may hold two grains (see check_cohesion).
MAX_COHESIVE_OVERLAP = 0.075


def cohesive_overlap_ratio(energy_density_Jm3: float, youngs_Pa: float, poisson: float) -> float:
    """Overlap / radius at which SJKR cohesion balances Hertz repulsion for two equal spheres.

    SJKR pulls with k pi a^2 over the contact radius a; Hertz pushes with (4/3) E* a^3 / R*
    (R* = r/2, E* = E / (2 (1 - nu^2))), so they balance at a/R* = 3 pi k / (4 E*), i.e. an
    overlap delta = a^2 / R* of delta / r = (3 pi k / (4 E*))^2 / 2.
    """
    e_star = youngs_Pa / (2.0 * (1.0 - poisson**2))
    return 0.5 * (3.0 * math.pi * energy_density_Jm3 / (4.0 * e_star)) ** 2


def max_cohesion_energy_density(youngs_Pa: float, poisson: float) -> float:
    """The SJKR energy density whose cohesive equilibrium overlap is MAX_COHESIVE_OVERLAP r
    (the overlap grows as the square of the energy density)."""
    return math.sqrt(MAX_COHESIVE_OVERLAP / cohesive_overlap_ratio(1.0, youngs_Pa, poisson))


def check_cohesion(contact: "Contact", field: str) -> None:
    """Refuse a cohesion so strong for the grains' stiffness that grains pull deep into each other.

    Beyond an equilibrium overlap of MAX_COHESIVE_OVERLAP radii Hertz contact is far outside
    its small-strain range and fills no longer settle: 5e5 J/m3 on E = 5 MPa grains (overlap
    0.09 r by this estimate) gave dangerous neighbour builds and an unsettled bed, 3e5 J/m3
    (0.03 r) runs well; the limit sits between them.
    """
    k = contact.cohesion_energy_density_Jm3
    if k <= 0.0:
        return
    limit = max_cohesion_energy_density(contact.youngs_modulus_Pa, contact.poisson_ratio)
    if k > limit:
        raise ValueError(
            f"{field} = {k:.4g} J/m3 is too strong for grains of youngs_modulus_Pa = "
            f"{contact.youngs_modulus_Pa:.4g}: cohesion alone would hold contacts at an overlap of "
            f"{cohesive_overlap_ratio(k, contact.youngs_modulus_Pa, contact.poisson_ratio):.2f} radii "
            f"(allowed up to {MAX_COHESIVE_OVERLAP}); allowed range [0, {limit:.4g}] J/m3 at this "
            "stiffness (stiffer grains allow more)"
        )


class ContactOverride(_Model):
    """Per-layer contact overrides (only the fields given replace the study's)."""

    friction: Num | None = Field(None, ge=0.0, le=2.0)
    rolling_friction: Num | None = Field(None, ge=0.0, le=1.0)
    cohesion_energy_density_Jm3: Num | None = Field(None, ge=0.0, le=1e8)
    restitution: Num | None = Field(None, gt=0.05, le=1.0)


class GrainOverride(_Model):
    density_kgm3: Num | None = Field(None, gt=100.0, lt=25000.0)
    size: SizeDistribution | None = None


# ---------------------------------------------------------------- bed
class Layer(_Model):
    """A horizontal layer, listed bottom-up. Its grains are poured and settled on the one below."""

    name: str = Field(..., pattern=r"^[A-Za-z][A-Za-z0-9_]{0,31}$")
    thickness_m: Num = Field(..., gt=0.0, lt=10.0)
    grains: GrainOverride = GrainOverride()
    contact: ContactOverride = ContactOverride()
    fill_friction: Num | None = Field(
        None,
        ge=0.0,
        le=5.0,
        description="friction used while this layer is poured: lower pours denser "
        "(e.g. 0 for a dense crust); restored to the layer's friction afterwards",
    )
    target_bulk_density_kgm3: Num | None = Field(
        None, gt=100.0, lt=25000.0, description="reached by calibrated pouring (see Compaction); "
        "replaces fill_friction"
    )

    @model_validator(mode="after")
    def _one_control(self) -> "Layer":
        if self.target_bulk_density_kgm3 is not None and self.fill_friction is not None:
            raise ValueError(f"layer {self.name!r}: give fill_friction or target_bulk_density_kgm3, not both")
        return self


class Compaction(_Model):
    """Calibrated pouring: a granular bed's packing is set by the friction its grains have
    while they are poured and settle (frictionless grains pour near random close packing,
    very frictional ones pour loose). To reach a target bulk density the fill is run again
    with the pouring friction adjusted by bracketed secant search (density falls
    monotonically with pouring friction), measuring the central-region density each time,
    until it is within ``tolerance``. Friction is restored to the study's value before the
    restart is written. Layers with targets are calibrated one after another, bottom-up."""

    method: Literal["pour_friction"] = "pour_friction"
    tolerance: Num = Field(0.015, gt=0.001, le=0.2, description="relative density error accepted")
    max_fills: Int = Field(7, ge=2, le=30, description="fills per calibrated layer at most")
    friction_min: Num = Field(0.0, ge=0.0, le=2.0)
    friction_max: Num = Field(2.0, ge=0.0, le=5.0)

    @model_validator(mode="after")
    def _range(self) -> "Compaction":
        if self.friction_min >= self.friction_max:
            raise ValueError("friction_min must be below friction_max")
        return self


class Bed(_Model):
    """A rectangular bed in a box with frictional walls; x along the wheel's travel."""

    length_m: Num = Field(0.5, gt=0.0, lt=20.0, description="box size along x")
    width_m: Num = Field(0.3, gt=0.0, lt=20.0, description="box size along y")
    fill_height_m: Num = Field(0.1, gt=0.0, lt=10.0, description="target settled bed height")
    box_height_m: Num | None = Field(None, gt=0.0, lt=20.0, description="domain height (default 3 x fill)")
    seed: Int = Field(12345, ge=1, lt=2**31, description="random seed for insertion")
    fill_friction: Num | None = Field(
        None, ge=0.0, le=5.0, description="friction while pouring (default: the contact friction)"
    )
    target_bulk_density_kgm3: Num | None = Field(None, gt=100.0, lt=25000.0)
    target_porosity: Num | None = Field(None, gt=0.2, lt=0.9)
    compaction: Compaction = Compaction()
    layers: tuple[Layer, ...] = ()
    settle_ke_ratio: Num = Field(
        1e-5,
        gt=0.0,
        le=1e-1,
        description="settled when kinetic energy per grain < ratio x (m g d) of a mean grain",
    )
    settle_max_s: Num = Field(3.0, gt=0.0, le=1000.0, description="give up settling after this time")

    @model_validator(mode="after")
    def _consistent(self) -> "Bed":
        if self.target_bulk_density_kgm3 is not None and self.target_porosity is not None:
            raise ValueError("give target_bulk_density_kgm3 or target_porosity, not both")
        if self.fill_friction is not None and (
            self.target_bulk_density_kgm3 is not None or self.target_porosity is not None
        ):
            raise ValueError("a target density is reached by calibrating fill_friction: do not give both")
        if self.layers and (
            self.target_bulk_density_kgm3 is not None or self.target_porosity is not None or self.fill_friction is not None
        ):
            raise ValueError("with layers, give fill_friction or target_bulk_density_kgm3 per layer, not for the bed")
        if self.layers:
            total = sum(layer.thickness_m for layer in self.layers)
            if abs(total - self.fill_height_m) > 1e-9 * max(1.0, self.fill_height_m):
                raise ValueError(
                    f"layer thicknesses sum to {total:.6g} m but fill_height_m is "
                    f"{self.fill_height_m:.6g} m: they must be equal"
                )
            names = [layer.name for layer in self.layers]
            if len(set(names)) != len(names):
                raise ValueError(f"layer names must be unique, got {names}")
        # relative slack: 1.5 x 0.025 is 0.037500000000000006 in floating point, and 0.0375 is meant
        if self.box_height_m is not None and self.box_height_m < 1.5 * self.fill_height_m * (1.0 - 1e-9):
            raise ValueError(
                f"box_height_m = {self.box_height_m} m must be at least 1.5 x fill_height_m "
                f"= {1.5 * self.fill_height_m:.6g} m"
            )
        return self

    @property
    def domain_height_m(self) -> float:
        return self.box_height_m if self.box_height_m is not None else 3.0 * self.fill_height_m


# ---------------------------------------------------------------- time step
class Timestep(_Model):
    """Automatic or explicit. Automatic: per experiment, the smaller of a fraction of the smallest
    grain's Rayleigh time and a fraction of the Hertz collision time at the experiment's largest
    expected overlap (regomech.numerics). An explicit step must not exceed either cap."""

    mode: Literal["auto", "explicit"] = "auto"
    rayleigh_fraction: Num = Field(DEFAULT_RAYLEIGH_FRACTION, gt=0.0, le=MAX_RAYLEIGH_FRACTION)
    collision_fraction: Num = Field(
        0.05, gt=0.0, le=0.07,
        description="fraction of the Hertz collision time at the experiment's peak overlap (converged "
        "up to 0.07 at 40 kPa on E = 5 MPa grains; bench/timestep.py)",
    )
    dt_s: Num | None = Field(None, gt=0.0, lt=1.0)

    @model_validator(mode="after")
    def _explicit(self) -> "Timestep":
        if self.mode == "explicit" and self.dt_s is None:
            raise ValueError("mode = 'explicit' needs dt_s")
        if self.mode == "auto" and self.dt_s is not None:
            raise ValueError("dt_s is only used with mode = 'explicit'")
        return self


class OverlapLimits(_Model):
    """Mean contact overlap / grain radius, estimated before a run at each experiment's stress
    and measured after it from the final dump (regomech.numerics): warned above ``warn_ratio``,
    refused above ``max_ratio``. Soft grains (a common DEM speed-up) overlap more under load;
    raising ``max_ratio`` accepts that explicitly."""

    warn_ratio: Num = Field(0.01, gt=0.0, le=0.4)
    max_ratio: Num = Field(
        0.05, gt=0.0, le=0.4, description="refusal limit; above 0.05 a study opts in to soft contacts explicitly"
    )

    @model_validator(mode="after")
    def _ordered(self) -> "OverlapLimits":
        if self.warn_ratio > self.max_ratio:
            raise ValueError(f"warn_ratio = {self.warn_ratio} must not exceed max_ratio = {self.max_ratio}")
        return self


# ---------------------------------------------------------------- wheel
class WheelConfig(_Model):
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


class TimeScalingConfig(_Model):
    """The same dig at 1x and k x the spin rate (and the arm's carriage speed), each for the
    same number of revolutions, to show whether a DEM speed-up changes torque and sinkage."""

    factors: tuple[Annotated[Num, Field(gt=0.0, le=1000.0)], ...] = Field((1.0, 4.0), min_length=2, max_length=8)
    torque_tolerance: Num = Field(0.15, gt=0.0, le=1.0, description="relative change deemed safe")
    sinkage_tolerance: Num = Field(0.25, gt=0.0, le=1.0)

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


class TestbedConfig(_Model):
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
        "steady from 0.05 m at slip 0.2 and from 0.075 m at slip 0.5; bench/testbed_cost.py)"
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
    def _omit_default_drive(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        """Dumps leave the free-spin fields out at their defaults (prescribed slip), so a study
        written before they existed keeps its case ID (regomech.identity hashes the dump), and
        leave ``slip`` out when the spin is free (it is then an outcome, and refused as an input)."""
        data: dict[str, Any] = handler(self)
        if self.drive != "slip":
            data.pop("slip", None)
        for name, default in (("drive", "slip"), ("drive_torque_Nm", None), ("wheel_inertia_kgm2", None)):
            if name in data and data[name] == default:
                del data[name]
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
    later, when its size is known (regomech.testbed.plan_testbed)."""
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
class ServoGains(_Model):
    """PI gains of the lateral stress servo (LIGGGHTS mesh/surface/stress/servo, ctrlPV force)."""

    kp: Num = Field(1.0, gt=0.0, le=100.0)
    ki: Num = Field(200.0, ge=0.0, le=1e4, description="integral gain: 20 left a ~1.3 % bias in shear, 200 holds sigma3 within 0.3 %")
    vel_max_ms: Num = Field(0.1, gt=0.0, le=10.0)


class TriaxialConfig(_Model):
    """A true-triaxial style cell with six planar walls: lateral walls servo sigma3 x face area,
    the platens consolidate to sigma3 and then shear at a constant axial strain rate."""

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


# ---------------------------------------------------------------- study
class Output(_Model):
    thermo_every: Int = Field(1000, ge=1, le=10**8, description="steps between log thermo lines")
    dump_every_s: Num = Field(
        0.0, ge=0.0, le=1e4, description="time between particle and wheel-mesh dumps during a dig (0 = final only)"
    )
    dump_format: Literal["binary", "text"] = Field(
        "binary",
        description=(
            "format of the time-series particle dump (dump_every_s > 0): 'binary' writes LIGGGHTS' "
            "movie/*.bin plus a .columns file, which regomech.io.read_dump reads at about half the "
            "plain-read rate, several times faster than text (bench/parse.py); 'text' writes a "
            "dump custom text file for tools that read only text. Final-state dumps are always text."
        ),
    )


class Study(_Model):
    """A whole study: what the bed is made of and which steps run on it."""

    name: str = Field("study", pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
    description: str = ""
    gravity: Num | Literal["earth", "mars", "moon"] = "earth"
    engine: EngineConfig = EngineConfig()
    grains: Grains = Grains()
    contact: Contact = Contact()
    bed: Bed = Bed()
    timestep: Timestep = Timestep()
    overlap: OverlapLimits = OverlapLimits()
    output: Output = Output()
    steps: tuple[str, ...] = Field(
        ("fill",), description="experiments to run, in pipeline order (regomech.experiments: the registry)"
    )
    wheel: WheelConfig = WheelConfig()
    triaxial: TriaxialConfig = TriaxialConfig()
    time_scaling: TimeScalingConfig = TimeScalingConfig()
    testbed: TestbedConfig = TestbedConfig()
    sweep: dict[str, Any] | None = None  # validated by regomech.sweep

    @field_validator("gravity")
    @classmethod
    def _gravity(cls, v: float | str) -> float | str:
        if isinstance(v, (int, float)) and not (0.01 <= float(v) <= 100.0):
            raise ValueError(f"gravity = {v} m/s2 is out of range: a preset (earth, mars, moon) or 0.01-100 m/s2")
        return v

    @property
    def gravity_ms2(self) -> float:
        return GRAVITY_PRESETS_MS2[self.gravity] if isinstance(self.gravity, str) else float(self.gravity)

    @model_validator(mode="after")
    def _timestep_stable(self) -> "Study":
        for layer, contact in zip(self.bed.layers, self.layer_contacts()):
            check_cohesion(contact, f"bed.layers[{layer.name}].contact.cohesion_energy_density_Jm3")
        from regomech import experiments

        order = experiments.names()
        unknown = [s for s in self.steps if s not in order]
        if unknown:
            raise ValueError(f"steps: unknown experiment(s) {unknown}; registered: {', '.join(order)}")
        if "fill" not in self.steps:
            raise ValueError("steps must include 'fill' (every other step uses the filled bed)")
        if list(self.steps) != sorted(set(self.steps), key=order.index):
            raise ValueError("steps must be unique and in the order " + ", ".join(order))
        from regomech.numerics import check_numerics

        problems = check_numerics(self)
        if problems:
            raise ValueError("; ".join(problems))
        return self

    @model_validator(mode="after")
    def _testbed_fits(self) -> "Study":
        if "testbed" in self.steps:
            check_testbed_fits(self)
        return self

    # ----- derived quantities
    def layer_grains(self) -> list[Grains]:
        """Grains of each layer (one entry when the bed has no layers)."""
        if not self.bed.layers:
            return [self.grains]
        out = []
        for layer in self.bed.layers:
            upd = {k: v for k, v in layer.grains.model_dump(exclude_none=True).items()}
            if layer.grains.size is not None:
                upd["size"] = layer.grains.size
            out.append(self.grains.model_copy(update=upd))
        return out

    def layer_contacts(self) -> list[Contact]:
        if not self.bed.layers:
            return [self.contact]
        return [
            self.contact.model_copy(update=layer.contact.model_dump(exclude_none=True))
            for layer in self.bed.layers
        ]

    def rayleigh_time_s(self) -> float:
        """Rayleigh time of the smallest sphere in any layer (the engine's stability scale)."""
        return min(
            rayleigh_time_s(g.min_radius_m(), g.density_kgm3, self.contact.youngs_modulus_Pa, self.contact.poisson_ratio)
            for g in self.layer_grains()
        )

    def dt_s(self, experiment: str | None = None) -> float:
        """The time step of ``experiment`` (regomech.numerics.decide_timestep); without one, the
        smallest step of any experiment of this study (a safe common step)."""
        from regomech.numerics import decide_timestep, study_experiments

        names = [experiment] if experiment is not None else study_experiments(self)
        return min(decide_timestep(self, n).dt_s for n in names)

    def canonical_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))

    def param_hash(self) -> str:
        from regomech.identity import canonical_hash

        return canonical_hash(self.model_dump(mode="json"))




# ---------------------------------------------------------------- loading
_TAGS = ("discrete", "lognormal", "sphere", "multisphere", "float", "str", "int")


def _field_info(loc: tuple[Any, ...]) -> Any:
    """The pydantic FieldInfo at a validation-error location, if it can be found."""
    import typing

    from pydantic.fields import FieldInfo

    current: Any = Study
    info: FieldInfo | None = None
    for key in loc:
        if isinstance(key, int):
            continue
        if isinstance(key, str) and key in _TAGS:
            for cand in typing.get_args(current) or (current,):
                if isinstance(cand, type) and issubclass(cand, BaseModel):
                    kf = cand.model_fields.get("kind")
                    if kf is not None and typing.get_args(kf.annotation) == (key,):
                        current = cand
            continue
        models = [c for c in _flatten_types(current) if isinstance(c, type) and issubclass(c, BaseModel)]
        found = [m for m in models if key in m.model_fields]
        if not found:
            return None
        info = found[0].model_fields[key]
        current = info.annotation
    return info


def _flatten_types(tp: Any) -> list[Any]:
    import typing

    out: list[Any] = []
    args = typing.get_args(tp)
    if not args:
        return [tp]
    for a in args:
        out.extend(_flatten_types(a))
    return out


def _allowed_range(loc: tuple[Any, ...]) -> str | None:
    info = _field_info(loc)
    if info is None:
        return None
    sym = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}
    parts = []
    for m in info.metadata:
        for k, op in sym.items():
            if hasattr(m, k):
                parts.append(f"{op} {getattr(m, k)}")
    return " and ".join(parts) or None


def format_validation_error(err: ValidationError, source: str) -> str:
    """One message that names every offending field by its dotted path."""
    lines = [f"{source}: invalid study ({err.error_count()} problem{'s' if err.error_count() > 1 else ''})"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"] if not (isinstance(p, str) and p in _TAGS))
        msg = e["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        typ = e["type"]
        if typ == "extra_forbidden":
            msg = "unknown key (check spelling; see the study reference in README)"
        ctx = e.get("ctx") or {}
        if any(k in ctx for k in ("gt", "ge", "lt", "le")):
            rng = _allowed_range(tuple(e["loc"])) or " and ".join(f"{k} {ctx[k]}" for k in ctx)
            msg = f"{msg} (allowed: {rng}; got {e.get('input')!r})"
        elif typ not in ("extra_forbidden", "value_error", "missing"):
            msg = f"{msg} (got {e.get('input')!r})"
        lines.append(f"  {loc or '<study>'}: {msg}")
    return "\n".join(lines)


def study_from_dict(data: dict[str, Any], source: str = "<study>") -> Study:
    try:
        return Study.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source)) from None


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


#: Tables whose ``stl_file`` names a user mesh: resolved against the study file's folder.
_STL_TABLES = ("wheel", "testbed")


def _resolve_stl_paths(data: dict[str, Any], study_path: Path) -> None:
    """Make a relative ``stl_file`` absolute against the folder of the file that names it (as
    ``extends`` is), so a study runs the same from any working directory. Other types are
    left for validation to refuse."""
    for table in _STL_TABLES:
        section = data.get(table)
        if isinstance(section, dict) and isinstance(section.get("stl_file"), str):
            value = section["stl_file"]
            if value and not Path(value).is_absolute():
                section["stl_file"] = str((study_path.parent / value).resolve())


def read_study_dict(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The raw TOML of a study, with ``extends = "other.toml"`` (relative to this file)
    resolved: this file's tables are deep-merged over the other's."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise ConfigError(f"{p}: cannot read study file ({err.strerror})") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from None
    _resolve_stl_paths(data, p)
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{p}: extends must be a file name (string)")
    base_path = (p.parent / base).resolve()
    if base_path in _seen or base_path == p.resolve():
        raise ConfigError(f"{p}: extends forms a cycle through {base_path}")
    return _deep_merge(read_study_dict(base_path, (*_seen, p.resolve())), data)


def load_study(path: str | Path) -> Study:
    """Read and validate a study TOML file; raises ConfigError on any problem."""
    return study_from_dict(read_study_dict(path), source=str(path))
