"""What a study will cost, known before anything runs: grains, steps, memory, core hours.

The estimate is arithmetic on the study (no deck is rendered), so it is cheap enough for every
case of a large sweep. Its figures come from ``bench/`` (bench/README.md, scaling section):

- LIGGGHTS costs about :data:`US_PER_PARTICLE_STEP` = 0.35 us of CPU per particle per step on
  the wheel deck at 20k-100k grains (0.20-0.27 for a bare bed; small beds cost more per grain);
- the wheel is a near-fixed cost per step of about :data:`WHEEL_GRAIN_EQUIVALENT` grains;
- memory is about :data:`FIXED_MEMORY_MB` per rank plus :data:`KB_PER_GRAIN` per grain.

Grain counts assume a settled solid fraction of :data:`SOLID_FRACTION`. The estimate is meant
to catch unit slips and runaway inputs (orders of magnitude), not to plan a budget to 10 %.
:func:`check_cost` refuses a study above the caps of :func:`cost_caps` (environment or the
user's ``engine.toml`` ``[limits]``), naming the figure and the cap.
"""
from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from regomech.errors import ConfigError

US_PER_PARTICLE_STEP = 0.35
WHEEL_GRAIN_EQUIVALENT = 8000.0
FIXED_MEMORY_MB = 47.0
KB_PER_GRAIN = 1.44
SOLID_FRACTION = 0.6
#: A step estimated to need more than this many times ``[engine] walltime_s`` is refused: the
#: estimate is rough (a fill may settle before ``settle_max_s``), a unit slip is not.
WALLTIME_FACTOR = 10.0

#: Default caps per run (one study, or one sweep case); see :func:`cost_caps`.
DEFAULT_CAPS: dict[str, float] = {
    "max_grains": 2e7,
    "max_steps": 1e9,
    "max_core_hours": 200.0,
    "max_memory_GB": 64.0,
    "max_cases": 5000.0,
}
CAP_ENV = {
    "max_grains": "REGOMECH_MAX_GRAINS",
    "max_steps": "REGOMECH_MAX_STEPS",
    "max_core_hours": "REGOMECH_MAX_CORE_HOURS",
    "max_memory_GB": "REGOMECH_MAX_MEMORY_GB",
    "max_cases": "REGOMECH_MAX_CASES",
}


@dataclass(frozen=True)
class StepCost:
    """One step of a study: its grains, engine steps and CPU seconds."""

    name: str
    grains: float
    steps: float
    dt_s: float
    simulated_s: float
    cpu_s: float


@dataclass(frozen=True)
class CostEstimate:
    """The estimated cost of one study run (all its steps)."""

    steps: tuple[StepCost, ...]
    ranks: int
    memory_GB: float
    core_hours: float
    grains: float
    total_steps: float
    largest_run_steps: float
    walltime_s: float = math.inf
    notes: tuple[str, ...] = field(default=())

    def summary(self) -> str:
        """One line: grains, steps, memory, core hours."""
        per = ", ".join(f"{s.name} {_fmt(s.steps)}" for s in self.steps)
        return (
            f"~{_fmt(self.grains)} grains, {_fmt(self.total_steps)} steps ({per}), ~{self.memory_GB:.2g} GB, "
            f"~{self.core_hours:.3g} core-hours on {self.ranks} rank(s)"
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "grains": self.grains, "total_steps": self.total_steps, "largest_run_steps": self.largest_run_steps,
            "memory_GB": self.memory_GB, "core_hours": self.core_hours, "ranks": self.ranks,
            "steps": {s.name: {"grains": s.grains, "steps": s.steps, "dt_s": s.dt_s, "simulated_s": s.simulated_s}
                      for s in self.steps},
        }


def _fmt(x: float) -> str:
    if not math.isfinite(x):
        return str(x)
    return f"{x:.3g}" if abs(x) >= 1e5 or x != int(x) else f"{int(x)}"


def _per_solid_m3(grains: Any) -> float:
    """Grains per cubic metre of solid, from the size bins (volume-equivalent radii)."""
    return sum(frac / (4.0 / 3.0 * math.pi * r**3) for r, frac in grains.bins())


def _dt(study: Any, name: str) -> float:
    try:
        return float(study.dt_s(name))
    except TypeError:  # a dt_s() without per-experiment steps
        return float(study.dt_s())
    except Exception:  # noqa: BLE001 - an experiment the time-step code does not know
        return float(study.dt_s())


def bed_grains(study: Any) -> float:
    """Expected grains of the filled bed: its volume x solid fraction / grain volume, per layer."""
    area = study.bed.length_m * study.bed.width_m
    grains = study.layer_grains()
    if not study.bed.layers:
        return area * study.bed.fill_height_m * SOLID_FRACTION * _per_solid_m3(grains[0])
    return sum(area * layer.thickness_m * SOLID_FRACTION * _per_solid_m3(g) for layer, g in zip(study.bed.layers, grains))


def _simulated(study: Any, name: str) -> tuple[float, float, float]:
    """(simulated seconds, grains, extra grain-equivalents) of one step of the study."""
    n_bed = bed_grains(study)
    if name == "fill":
        return study.bed.settle_max_s, n_bed, 0.0
    if name == "wheel":
        return study.wheel.settle_s + study.wheel.dig_s, n_bed, WHEEL_GRAIN_EQUIVALENT
    if name == "time_scaling":
        factors = (*study.time_scaling.factors, *([1.0] * study.time_scaling.twins))
        return sum(study.wheel.settle_s + study.wheel.dig_s / f for f in factors), n_bed, WHEEL_GRAIN_EQUIVALENT
    if name == "triaxial":
        t = study.triaxial
        width = t.sample_width_m
        # cross-section: the cube's square, or the cylinder's stave polygon (apothem width/2)
        section = width**2
        if t.cell == "cylinder":
            section = t.cylinder.staves * (0.5 * width) ** 2 * math.tan(math.pi / t.cylinder.staves)
        n = section * width * t.height_to_width * SOLID_FRACTION * _per_solid_m3(study.grains)
        per_test = t.consolidation_s + t.max_axial_strain / t.axial_strain_rate_per_s
        return per_test * len(t.confining_pressures_Pa), n, 0.0
    if name == "testbed":
        t = study.testbed
        return t.settle_max_s + t.travel_m / t.carriage_speed_ms, n_bed, WHEEL_GRAIN_EQUIVALENT
    return 0.0, n_bed, 0.0


def estimate_cost(study: Any, ranks: int | None = None) -> CostEstimate:
    """Grains, engine steps, memory and core hours of running ``study`` (every step)."""
    ranks = ranks or study.engine.ranks
    costs = []
    notes = []
    for name in study.steps:
        sim_s, grains, extra = _simulated(study, name)
        dt = _dt(study, name)
        steps = sim_s / dt if dt > 0 else math.inf
        cpu = (grains + extra) * steps * US_PER_PARTICLE_STEP * 1e-6
        costs.append(StepCost(name, grains, steps, dt, sim_s, cpu))
        if sim_s == 0.0 and name not in ("fill",):
            notes.append(f"no cost model for step {name!r}")
    grains = max((c.grains for c in costs), default=0.0)
    memory = (FIXED_MEMORY_MB * ranks + KB_PER_GRAIN * grains / 1000.0) / 1000.0
    return CostEstimate(
        steps=tuple(costs), ranks=ranks, memory_GB=memory, core_hours=sum(c.cpu_s for c in costs) / 3600.0,
        grains=grains, total_steps=sum(c.steps for c in costs),
        largest_run_steps=max((c.steps for c in costs), default=0.0), walltime_s=float(study.engine.walltime_s),
        notes=tuple(notes),
    )


def cost_caps(environ: Mapping[str, str] | None = None) -> dict[str, float]:
    """The caps: ``REGOMECH_MAX_GRAINS`` / ``_STEPS`` / ``_CORE_HOURS`` / ``_MEMORY_GB`` / ``_CASES``
    (cases of one sweep), else the
    ``[limits]`` table of the user's ``engine.toml``, else :data:`DEFAULT_CAPS`."""
    import tomllib

    from regomech.engine.settings import user_config_path

    env = os.environ if environ is None else environ
    caps = dict(DEFAULT_CAPS)
    path = user_config_path(env)
    if path.is_file():
        try:
            limits = tomllib.loads(path.read_text(encoding="utf-8")).get("limits", {})
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            raise ConfigError(f"{path}: cannot read the engine configuration ({err})") from None
        for key, value in limits.items():
            if key not in caps:
                raise ConfigError(f"{path}: [limits] has unknown key {key!r} (allowed: {', '.join(caps)})")
            caps[key] = _cap(value, f"{path}: limits.{key}")
    for key, var in CAP_ENV.items():
        if env.get(var):
            caps[key] = _cap(env[var], var)
    return caps


def _cap(value: Any, where: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: expected a positive number, got {value!r}") from None
    if isinstance(value, bool) or not out > 0 or math.isnan(out):
        raise ConfigError(f"{where}: expected a positive number, got {value!r}")
    return out


def check_cost(estimate: CostEstimate, caps: Mapping[str, float] | None = None, what: str = "the study") -> None:
    """ConfigError naming the figure and the cap when ``estimate`` exceeds any cap."""
    caps = cost_caps() if caps is None else caps
    problems = []
    if estimate.grains > caps["max_grains"]:
        problems.append(f"~{_fmt(estimate.grains)} grains > max_grains {_fmt(caps['max_grains'])}")
    for s in estimate.steps:
        if not s.steps <= caps["max_steps"]:
            problems.append(
                f"step {s.name}: {_fmt(s.simulated_s)} s / dt {s.dt_s:.3g} s = {_fmt(s.steps)} steps > "
                f"max_steps {_fmt(caps['max_steps'])}"
            )
        wall = s.cpu_s / max(estimate.ranks, 1)
        if not wall <= WALLTIME_FACTOR * estimate.walltime_s:
            problems.append(
                f"step {s.name}: ~{wall / 3600:.3g} h on {estimate.ranks} rank(s) ({_fmt(s.steps)} steps of "
                f"~{_fmt(s.grains)} grains), over {WALLTIME_FACTOR:g} x [engine] walltime_s = "
                f"{estimate.walltime_s / 3600:.3g} h"
            )
    if not estimate.core_hours <= caps["max_core_hours"]:
        problems.append(f"~{estimate.core_hours:.3g} core-hours > max_core_hours {caps['max_core_hours']:g}")
    if estimate.memory_GB > caps["max_memory_GB"]:
        problems.append(f"~{estimate.memory_GB:.3g} GB of memory > max_memory_GB {caps['max_memory_GB']:g}")
    if problems:
        raise ConfigError(
            f"{what} is too expensive to run: " + "; ".join(problems)
            + " (raise the cap with REGOMECH_MAX_* or [limits] in ~/.config/regomech/engine.toml, "
            "or pass --no-cost-limits)"
        )
