"""What the soil is made of: grains (sizes and shape), contact laws, layers, compaction and the bed."""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal, Union

from pydantic import (
    Field,
    SerializerFunctionWrapHandler,
    model_serializer,
    model_validator,
)

from regomech.study.strict import Int, Num

from regomech.study.base import FrozenModel


# ---------------------------------------------------------------- grains
class DiscreteSizes(FrozenModel):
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


class LogNormalSizes(FrozenModel):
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


class SphereShape(FrozenModel):
    kind: Literal["sphere"] = "sphere"


class ClumpShape(FrozenModel):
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


class Grains(FrozenModel):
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


class Contact(FrozenModel):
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
MAX_COHESIVE_OVERLAP = 0.3


def cohesive_overlap_ratio(energy_density_Jm3: float, youngs_Pa: float, poisson: float) -> float:
    """Overlap / radius at which SJKR cohesion balances Hertz repulsion for two equal spheres.

    LIGGGHTS' SJKR pulls with k times the lens cross-section of the two spheres, pi (r delta -
    delta^2 / 4) ~ pi r delta (cohesion_model_sjkr.h; twice the Hertz contact area pi R* delta,
    the same area regomech.analysis.contact.overlap_ratio uses); Hertz pushes with
    (4/3) E* sqrt(R*) delta^(3/2) (R* = r/2, E* = E / (2 (1 - nu^2))). They balance at
    delta / r = 2 (3 pi k / (4 E*))^2. (Before session 5 this used pi R* delta, a quarter of
    the overlap; the limit below was rescaled with it, so the same energy densities pass.)
    """
    e_star = youngs_Pa / (2.0 * (1.0 - poisson**2))
    return 2.0 * (3.0 * math.pi * energy_density_Jm3 / (4.0 * e_star)) ** 2


def max_cohesion_energy_density(youngs_Pa: float, poisson: float) -> float:
    """The SJKR energy density whose cohesive equilibrium overlap is MAX_COHESIVE_OVERLAP r
    (the overlap grows as the square of the energy density)."""
    return math.sqrt(MAX_COHESIVE_OVERLAP / cohesive_overlap_ratio(1.0, youngs_Pa, poisson))


def check_cohesion(contact: "Contact", field: str) -> None:
    """Refuse a cohesion so strong for the grains' stiffness that grains pull deep into each other.

    Beyond an equilibrium overlap of MAX_COHESIVE_OVERLAP radii Hertz contact is far outside
    its small-strain range and fills no longer settle: 5e5 J/m3 on E = 5 MPa grains (overlap
    0.36 r by this estimate) gave dangerous neighbour builds and an unsettled bed, 3e5 J/m3
    (0.13 r; 0.156 r measured under a 5 kPa overburden) runs well; the limit sits between them.
    """
    check_cohesion_value(contact.cohesion_energy_density_Jm3, contact.youngs_modulus_Pa, contact.poisson_ratio, field)


def check_cohesion_value(k: float, youngs_Pa: float, poisson: float, field: str) -> None:
    """:func:`check_cohesion` for one energy density ``k`` (a layer's or a pair's)."""
    if k <= 0.0:
        return
    limit = max_cohesion_energy_density(youngs_Pa, poisson)
    if k > limit:
        raise ValueError(
            f"{field} = {k:.4g} J/m3 is too strong for grains of youngs_modulus_Pa = "
            f"{youngs_Pa:.4g}: cohesion alone would hold contacts at an overlap of "
            f"{cohesive_overlap_ratio(k, youngs_Pa, poisson):.2f} radii "
            f"(allowed up to {MAX_COHESIVE_OVERLAP}); allowed range [0, {limit:.4g}] J/m3 at this "
            "stiffness (stiffer grains allow more)"
        )


class ContactOverride(FrozenModel):
    """Per-layer contact overrides (only the fields given replace the study's)."""

    friction: Num | None = Field(None, ge=0.0, le=2.0)
    rolling_friction: Num | None = Field(None, ge=0.0, le=1.0)
    cohesion_energy_density_Jm3: Num | None = Field(None, ge=0.0, le=1e8)
    restitution: Num | None = Field(None, gt=0.05, le=1.0)


class GrainOverride(FrozenModel):
    density_kgm3: Num | None = Field(None, gt=100.0, lt=25000.0)
    size: SizeDistribution | None = None


# ---------------------------------------------------------------- bed
class Layer(FrozenModel):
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


def pair_key(a: str, b: str) -> str:
    """The ``bed.pair_cohesion`` key of two layers: ``"a-b"`` (layer names hold no '-')."""
    return f"{a}-{b}"


def _split_pair(key: str, names: Sequence[str]) -> tuple[str, str]:
    parts = key.split("-")
    if len(parts) != 2 or not all(parts):
        raise ValueError(f"bed.pair_cohesion: key {key!r} must name two layers as \"<layer>-<layer>\" (e.g. \"crust-soil\")")
    unknown = [p for p in parts if p not in names]
    if unknown:
        raise ValueError(
            f"bed.pair_cohesion.{key}: {', '.join(repr(u) for u in unknown)} is not a layer of bed.layers "
            f"(layers: {', '.join(names) or 'none'})"
        )
    return parts[0], parts[1]


def _fold_same_layer_pairs(data: Any) -> Any:
    """Move ``"a-a"`` entries of ``bed.pair_cohesion`` into layer ``a``'s own contact cohesion (so the
    time-step and overlap estimates, which read the layers' contacts, see them). A different value
    given both ways is refused."""
    if not isinstance(data, dict) or not isinstance(data.get("pair_cohesion"), Mapping):
        return data
    pairs = dict(data["pair_cohesion"])
    layers = list(data.get("layers") or ())
    names = [ly.name if isinstance(ly, Layer) else (ly.get("name") if isinstance(ly, Mapping) else None) for ly in layers]
    for key in [k for k in pairs if isinstance(k, str) and k.count("-") == 1 and k.split("-")[0] == k.split("-")[1]]:
        name = key.split("-")[0]
        if name not in names:
            continue  # refused with the other keys by the Bed validator
        i = names.index(name)
        value = pairs.pop(key)
        ly = layers[i]
        if isinstance(ly, Layer):
            given = ly.contact.cohesion_energy_density_Jm3
            contact = ly.contact.model_dump(exclude_none=True)
        else:
            contact = dict(ly.get("contact") or {})
            given = contact.get("cohesion_energy_density_Jm3")
        if given is not None and given != value:
            raise ValueError(
                f"bed.pair_cohesion.{key} = {value} but bed.layers[{name}].contact.cohesion_energy_density_Jm3 = "
                f"{given}: a layer's own cohesion is given once (either place)"
            )
        contact["cohesion_energy_density_Jm3"] = value
        layers[i] = ly.model_copy(update={"contact": ContactOverride(**contact)}) if isinstance(ly, Layer) else {**ly, "contact": contact}
    return {**data, "pair_cohesion": pairs, "layers": layers} if layers else {**data, "pair_cohesion": pairs}


class Compaction(FrozenModel):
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


class Bed(FrozenModel):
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
    pair_cohesion: dict[str, Annotated[Num, Field(ge=0.0, le=1e8)]] = Field(
        default_factory=dict,
        description="SJKR cohesion energy density (J/m3) between two layers, keyed \"<layer>-<layer>\" (either "
        "order); an unlisted pair of different layers takes the mean of their own; a \"a-a\" key is layer a's own "
        "cohesion (bed.layers[a].contact.cohesion_energy_density_Jm3). A pair may not exceed the larger of its two "
        "layers' own (the time-step and overlap estimates use the layers' largest)",
    )
    settle_ke_ratio: Num = Field(
        1e-5,
        gt=0.0,
        le=1e-1,
        description="settled when kinetic energy per grain < ratio x (m g d) of a mean grain",
    )
    settle_max_s: Num = Field(3.0, gt=0.0, le=1000.0, description="give up settling after this time")

    @model_validator(mode="before")
    @classmethod
    def _same_layer_pairs(cls, data: Any) -> Any:
        return _fold_same_layer_pairs(data)

    @model_validator(mode="after")
    def _pairs(self) -> "Bed":
        if self.pair_cohesion and not self.layers:
            raise ValueError("bed.pair_cohesion needs bed.layers (it sets the cohesion between two layers)")
        names = [layer.name for layer in self.layers]
        seen: dict[frozenset[str], str] = {}
        for key in self.pair_cohesion:
            a, b = _split_pair(key, names)
            both = frozenset((a, b))
            if both in seen:
                raise ValueError(f"bed.pair_cohesion: {seen[both]!r} and {key!r} name the same pair of layers")
            seen[both] = key
        return self

    @model_serializer(mode="wrap")
    def _omit_empty_pairs(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        """Dumps leave ``pair_cohesion`` out when empty, so studies written before it keep their case IDs."""
        data: dict[str, Any] = handler(self)
        if not data.get("pair_cohesion"):
            data.pop("pair_cohesion", None)
        return data

    def pair_cohesion_of(self, a: str, b: str) -> float | None:
        """The declared cohesion between layers ``a`` and ``b`` (either order), or None (the mean rule)."""
        for key in (pair_key(a, b), pair_key(b, a)):
            if key in self.pair_cohesion:
                return float(self.pair_cohesion[key])
        return None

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




def check_pair_cohesion(bed: Bed, contacts: Sequence[Contact]) -> None:
    """Each declared ``bed.pair_cohesion`` value against the grains' stiffness (:func:`check_cohesion`)
    and against the larger of its two layers' own cohesion; ``contacts`` are the layers' resolved contacts.
    Called by the Study's validation (the layers inherit the study's contact)."""
    names = [layer.name for layer in bed.layers]
    for key, k in bed.pair_cohesion.items():
        a, b = _split_pair(key, names)
        ca, cb = contacts[names.index(a)], contacts[names.index(b)]
        check_cohesion_value(float(k), ca.youngs_modulus_Pa, ca.poisson_ratio, f"bed.pair_cohesion.{key}")
        own = max(ca.cohesion_energy_density_Jm3, cb.cohesion_energy_density_Jm3)
        if float(k) > own * (1 + 1e-12):
            raise ValueError(
                f"bed.pair_cohesion.{key} = {float(k):.4g} J/m3 exceeds both layers' own cohesion ({a}: "
                f"{ca.cohesion_energy_density_Jm3:.4g}, {b}: {cb.cohesion_energy_density_Jm3:.4g} J/m3): allowed range "
                f"[0, {own:.4g}] J/m3 (raise a layer's own cohesion first)"
            )
