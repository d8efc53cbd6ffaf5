"""Study files: TOML validated into typed, frozen models before anything runs.

All quantities are SI. Names carry a unit suffix where the unit is not obvious
(``density_kgm3``, ``thickness_m``). Every validation failure becomes one
:class:`~regomech.errors.ConfigError` whose message names each offending field
(dotted path) and what is allowed, so nothing runs on a bad study.
"""
from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import (
    Field,
    SerializerFunctionWrapHandler,
    field_validator,
    model_serializer,
    model_validator,
)

from regomech.study.strict import Int, Num
from regomech.analysis.contact import rayleigh_time_s
from regomech.study.timestep import (
    DEFAULT_RAYLEIGH_FRACTION,
    MAX_RAYLEIGH_FRACTION,
    check_numerics,
    decide_timestep,
    study_experiments,
)

from regomech.study.base import FrozenModel
from regomech.study.soil import Bed, Contact, Grains, check_cohesion, check_pair_cohesion
from regomech.study.rigs import (
    TestbedConfig,
    TimeScalingConfig,
    TriaxialConfig,
    WheelConfig,
    check_testbed_fits,
    core_fit_problems,
)


GRAVITY_PRESETS_MS2: dict[str, float] = {"earth": 9.81, "mars": 3.71, "moon": 1.62}



# ---------------------------------------------------------------- engine
class EngineConfig(FrozenModel):
    """What a study may say about the engine: MPI ranks and the wall-time limit of one run.

    Which programs run is not study data: ``executable``, ``mpirun`` and ``mpirun_args`` come
    only from the environment (``REGOMECH_LIGGGHTS``, ``REGOMECH_MPIRUN``,
    ``REGOMECH_MPIRUN_ARGS``) or the user's ``~/.config/regomech/engine.toml``
    (:func:`regomech.engine.liggghts.engine_settings`). The three fields stay here at their defaults only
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


# ---------------------------------------------------------------- time step
class Timestep(FrozenModel):
    """Automatic or explicit. Automatic: per experiment, the smaller of a fraction of the smallest
    grain's Rayleigh time and a fraction of the Hertz collision time at the experiment's largest
    expected overlap (regomech.study.timestep). A step above the experiment's converged limit
    (the coarsest step shown to converge, regomech.study.timestep.CONVERGED_FRACTIONS) is refused
    unless ``allow_unconverged``; none may exceed the stability caps (0.25 t_R, 0.07 t_H)."""

    mode: Literal["auto", "explicit"] = "auto"
    rayleigh_fraction: Num = Field(DEFAULT_RAYLEIGH_FRACTION, gt=0.0, le=MAX_RAYLEIGH_FRACTION)
    collision_fraction: Num = Field(
        0.05, gt=0.0, le=0.07,
        description="fraction of the Hertz collision time at the experiment's peak overlap (converged "
        "up to 0.07 at 40 kPa on E = 5 MPa grains; bench/timestep.py)",
    )
    dt_s: Num | None = Field(None, gt=0.0, lt=1.0)
    allow_unconverged: bool = Field(
        False,
        description="accept a step above the experiment's converged limit (regomech.study.timestep."
        "CONVERGED_FRACTIONS: the coarsest step whose halving was shown to move results by < 2 %), up "
        "to the stability caps; off, such a step is refused",
    )

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        # the opt-in changes what validation accepts, never the step: left out while off, so a
        # study's hash, case ID and fill key are what they were before the field existed
        data: dict[str, Any] = handler(self)
        if not self.allow_unconverged:
            data.pop("allow_unconverged", None)
        return data

    @model_validator(mode="after")
    def _explicit(self) -> "Timestep":
        if self.mode == "explicit" and self.dt_s is None:
            raise ValueError("mode = 'explicit' needs dt_s")
        if self.mode == "auto" and self.dt_s is not None:
            raise ValueError("dt_s is only used with mode = 'explicit'")
        return self


class OverlapLimits(FrozenModel):
    """Mean contact overlap / grain radius, estimated before a run at each experiment's stress
    and measured after it from the final dump (regomech.study.timestep): warned above ``warn_ratio``,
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


# ---------------------------------------------------------------- study
class Output(FrozenModel):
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


class Study(FrozenModel):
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
        ("fill",), description="experiments to run, in pipeline order (regomech.experiments.registry: the registry)"
    )
    wheel: WheelConfig = WheelConfig()
    triaxial: TriaxialConfig = TriaxialConfig()
    time_scaling: TimeScalingConfig = TimeScalingConfig()
    testbed: TestbedConfig = TestbedConfig()
    sweep: dict[str, Any] | None = None  # validated by regomech.study.sweep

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
        check_pair_cohesion(self.bed, self.layer_contacts())
        from regomech.experiments import registry as experiments

        order = experiments.names()
        unknown = [s for s in self.steps if s not in order]
        if unknown:
            raise ValueError(f"steps: unknown experiment(s) {unknown}; registered: {', '.join(order)}")
        if "fill" not in self.steps:
            raise ValueError("steps must include 'fill' (every other step uses the filled bed)")
        if list(self.steps) != sorted(set(self.steps), key=order.index):
            raise ValueError("steps must be unique and in the order " + ", ".join(order))

        problems = check_numerics(self)
        if problems:
            raise ValueError("; ".join(problems))
        return self

    @model_validator(mode="after")
    def _testbed_fits(self) -> "Study":
        if "testbed" in self.steps:
            check_testbed_fits(self)
        return self

    @model_validator(mode="after")
    def _core_fits(self) -> "Study":
        if "triaxial" in self.steps and self.triaxial.specimen == "core":
            problems = core_fit_problems(self)
            if problems:
                raise ValueError("; ".join(problems))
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
        """The time step of ``experiment`` (regomech.study.timestep.decide_timestep); without one, the
        smallest step of any experiment of this study (a safe common step)."""

        names = [experiment] if experiment is not None else study_experiments(self)
        return min(decide_timestep(self, n).dt_s for n in names)

    def canonical_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))

    def param_hash(self) -> str:
        from regomech.study.identity import canonical_hash

        return canonical_hash(self.model_dump(mode="json"))




