"""The wheel's parameters (a light module: pydantic only, so validating a study imports no mesher).

The meshers and mesh checks that turn these parameters into an STL live in regomech.experiments.meshes.
"""
from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from regomech.study.strict import Int, Num

_MAX_DIAMETER_M = 5.0
_MAX_WIDTH_M = 2.0
_MAX_GROUSERS = 200


def _out_of_range(name: str, value: float, low: float, high: float, why: str) -> str:
    """Format a range violation the same way for every field, so users can grep for it."""
    return (
        f"wheel.{name} = {value:.6g} m is out of range: must be in "
        f"({low:.6g}, {high:.6g}) m ({why})"
    )


class WheelGeometry(BaseModel):
    """Geometry of a rigid rover wheel with straight grousers; defaults describe the MER wheel.

    All lengths are in metres.  Only the outer envelope matters to DEM contact, so the wheel is
    a closed solid: rim cylinder, optional rim lips, and grousers spanning the full width.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    diameter_m: Num = Field(
        default=0.26,
        gt=0.0,
        lt=_MAX_DIAMETER_M,
        description=(
            "Rim diameter without grousers. MER: 0.26 m (Knuth et al. 2012, J. Terramechanics "
            "49:27-36, doi:10.1016/j.jterra.2011.09.003; NASA/JPL MER mobility releases, "
            "'26 centimeters in diameter')."
        ),
    )
    width_m: Num = Field(
        default=0.16,
        gt=0.0,
        lt=_MAX_WIDTH_M,
        description=(
            "Axial width of the rim. MER: 0.16 m as commonly quoted for the MER wheel "
            "(Knuth et al. 2012); assumption: not re-verified against a primary drawing."
        ),
    )
    grouser_count: Int = Field(
        default=31,
        ge=0,
        le=_MAX_GROUSERS,
        description=(
            "Number of straight axial grousers, evenly spaced. MER: 31 (the MER wheel modelled "
            "by Knuth et al. 2012); not re-verified against a primary drawing."
        ),
    )
    grouser_height_m: Num = Field(
        default=0.007,
        gt=0.0,
        description=(
            "Radial height of a grouser above the rim surface. 0.007 m is an assumption "
            "(order of magnitude of MER/MSL grousers; MSL's are 7.5 mm, JPL); must be below "
            "the wheel radius."
        ),
    )
    grouser_thickness_m: Num = Field(
        default=0.004,
        gt=0.0,
        description=(
            "Tangential thickness of a grouser at the rim surface (base width for triangular "
            "grousers). Assumption: 4 mm, not from a source; grousers must not overlap."
        ),
    )
    grouser_shape: Literal["rectangular", "triangular"] = Field(
        default="rectangular",
        description=(
            "Grouser cross-section. MER grousers are thin straight plates, so 'rectangular' "
            "(assumption on the profile)."
        ),
    )
    rim_lip_height_m: Num = Field(
        default=0.0,
        ge=0.0,
        description=(
            "Radial height of a raised lip ring at each rim edge (axial width = "
            "grouser_thickness_m); 0 = no lip. Assumption: none on the default wheel."
        ),
    )
    mesh_size_m: Num = Field(
        default=0.03,
        gt=0.0,
        description=(
            "Target (largest) triangle edge length. Assumption, chosen by "
            "bench/engine_overhead.py: 0.03 m still cuts the MER rim between grousers into "
            "chords of at most 22 mm (sagitta < 0.5 mm); the wheel deck's cost grows with the "
            "triangle count."
        ),
    )
    mesher: Literal["extruded", "gmsh"] = Field(
        default="extruded",
        description=(
            "How the surface is triangulated. 'extruded' (default; assumption chosen by "
            "bench/engine_overhead.py): the grousered rim profile extruded across the width "
            "plus ring-by-ring side discs, 1 960 triangles for the MER wheel at 0.03 m; "
            "'gmsh': an OpenCASCADE solid meshed by gmsh (about 4 000 at 0.03 m, 17 000 at "
            "0.01 m: grouser edges refine the side discs), needed for rim lips."
        ),
    )

    @property
    def radius_m(self) -> float:
        """Rim radius, the reference for every radial limit."""
        return 0.5 * self.diameter_m

    @property
    def outer_radius_m(self) -> float:
        """Largest radius of the envelope: the grouser tips or the lip, whichever is higher."""
        tip = self.grouser_height_m if self.grouser_count > 0 else 0.0
        return self.radius_m + max(tip, self.rim_lip_height_m)

    @model_validator(mode="after")
    def _check_consistency(self) -> "WheelGeometry":
        """Refuse combinations that cannot form a single sensible solid."""
        radius = self.radius_m
        if not self.grouser_height_m < radius:
            raise ValueError(
                _out_of_range(
                    "grouser_height_m", self.grouser_height_m, 0.0, radius,
                    "below the wheel radius",
                )
            )
        if not self.rim_lip_height_m < radius:
            raise ValueError(
                _out_of_range(
                    "rim_lip_height_m", self.rim_lip_height_m, 0.0, radius,
                    "0 allowed, below the wheel radius",
                )
            )
        if self.grouser_count > 0:
            circumference = math.pi * self.diameter_m
            pitch = circumference / self.grouser_count
            limit = min(pitch, radius)
            if not self.grouser_thickness_m < limit:
                why = (
                    f"{self.grouser_count} grousers must not overlap around the "
                    f"{circumference:.4g} m circumference, pitch {pitch:.4g} m"
                    if pitch <= radius
                    else "below the wheel radius"
                )
                raise ValueError(
                    _out_of_range("grouser_thickness_m", self.grouser_thickness_m, 0.0, limit, why)
                )
        if self.rim_lip_height_m > 0.0 and not 2.0 * self.grouser_thickness_m < self.width_m:
            raise ValueError(
                _out_of_range(
                    "grouser_thickness_m", self.grouser_thickness_m, 0.0, 0.5 * self.width_m,
                    "it is also the lip width, and two lips must fit in width_m",
                )
            )
        if self.mesher == "extruded" and self.rim_lip_height_m > 0.0:
            raise ValueError(
                f"wheel.rim_lip_height_m = {self.rim_lip_height_m:.6g} m needs "
                "wheel.mesher = 'gmsh': the 'extruded' mesher builds rims without lips "
                "(rim_lip_height_m = 0)"
            )
        low, high = self.diameter_m / 1000.0, radius
        if not low <= self.mesh_size_m <= high:
            raise ValueError(
                f"wheel.mesh_size_m = {self.mesh_size_m:.6g} m is out of range: must be in "
                f"[{low:.6g}, {high:.6g}] m (diameter/1000 to the radius; finer meshes "
                "have millions of triangles)"
            )
        return self

    def param_hash(self) -> str:
        """Stable short id of the parameter set, used to name and cache the STL."""
        from regomech.study.identity import canonical_hash

        return canonical_hash(self.model_dump(mode="json"))
