"""The time step and the contact overlap, from the contact physics at each experiment's stress.

Why: a Hertz contact stiffens as it is pressed (k_n = 2 E* sqrt(R* delta)), so a step that is a
safe fraction of the Rayleigh time for a loose bed can be far too coarse for a soft-grain
triaxial cell at 40 kPa (issue #11: q at 5 % strain 28 % low at 0.15 Rayleigh times). The
Rayleigh time does not see the load; the Hertz collision time at the experiment's largest
expected overlap does.

Formulas (grains of radius r, density rho, Young's modulus E, Poisson ratio nu; two equal
smallest grains in contact: R* = r/2, m* = m/2, E* = E / (2 (1 - nu^2))):

- Rayleigh time  t_R = pi r sqrt(rho / G) / (0.1631 nu + 0.8766),  G = E / (2 (1 + nu));
- mean contact force at a stress sigma (Love-Weber: sigma = (1/V) sum f l, l = 2 r):
  F = 4 pi r^2 sigma / (phi Z), with phi Z = PHI_Z = 3.6 (solid fraction 0.6, 6 contacts);
- Hertz overlap of that force: F = (4/3) E* sqrt(R*) delta^(3/2), so
  delta / r = (3 pi sqrt(2) sigma / (phi Z E*))^(2/3)  (independent of r and rho); SJKR
  cohesion k adds its pull k pi r delta (the lens area of two equal spheres) to F;
- Hertz collision time at maximum overlap delta (Johnson 1985, t_c = 2.94 delta / v_impact):
  t_H = 2.87 sqrt(m* / (E* sqrt(R* delta))).

The automatic step is ``min(rayleigh_fraction t_R, collision_fraction t_H(delta_peak))``, with
delta_peak the overlap at the experiment's *peak* stress (below), and each fraction held at the
experiment's converged limit for its contact class (CONVERGED_FRACTIONS: the wheel dig with
rolling resistance, for one, was shown converged at 0.1236 t_R, not at the default 0.15).
``timestep.json`` of each experiment records both times, which one governs, the requested and
the used fractions and the expected overlaps.

Stress scales (``reference``: what the grains carry on average, for the mean-overlap check;
``peak``: the largest principal stress expected, for the collision time):

- fill: the overburden at the bed floor, rho_bulk g H (rho_bulk: the target, else 0.6 rho);
- wheel dig, time scaling and testbed: the wheel's weight over its contact patch (width x an
  arc of r acos(1 - 0.15), the patch at a sinkage of 0.15 r), or the bed's overburden if larger;
- triaxial (sigma3 the largest of the cell): reference the mean stress in shear at the critical
  state, p = sigma3 (K + 2) / 3 with K = tan^2(45 deg + phi/2) at phi = 30 deg (5/3 sigma3);
  peak sigma1 = K sigma3 at phi = 40 deg (the peak deviator a dense granular soil reaches).

The fractions were set from measured convergence (bench/convergence.py, README "Time step and
contact stiffness"): at 40 kPa on E = 5 MPa grains, q at 5 % strain is converged at steps up to
0.07 t_H and 19 % low at 0.097 t_H; 0.05 (default) keeps a factor 1.4 of margin. The overlap
estimate is meant to be an upper bound of what the final dump measures, so that a study that
passes validation does not fail after its run: in the cells' final dumps the mean overlap was
13 % at 40 kPa (estimate 20 %), 6 % at 10 kPa (8 %), 10.9 % at 20 kPa after 15 % strain with
rolling resistance (12.7 %).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from regomech.analysis.contact import (
    hertz_collision_time_s,
    measured_overlaps,
    overlap_ratio,
    rayleigh_time_s,
    youngs_for_overlap_Pa,
)
from regomech.errors import EngineError
from regomech.experiments import registry as experiments
from regomech.util import write_json_atomic

if TYPE_CHECKING:  # the study models import this module; it only reads a Study
    from regomech.study.models import Study, Timestep

# Nothing runs above this fraction of the smallest grain's Rayleigh time, not even with
# timestep.allow_unconverged: bench/timestep.py measured that at 0.3 a bed never settles (+1.4 %
# density, +35 % static wheel sinkage); at 0.25 (0.10 t_H then) the dig torque was +12 %. What is
# accepted without the opt-in is CONVERGED_FRACTIONS below.
MAX_RAYLEIGH_FRACTION = 0.25
DEFAULT_RAYLEIGH_FRACTION = 0.15

#: Sinkage / wheel radius at which the wheel's contact patch is estimated.
NOMINAL_SINKAGE_RATIO = 0.15
#: Friction angle of the peak deviator expected in a triaxial cell (dense granular soil).
EXPECTED_PEAK_FRICTION_DEG = 40.0
#: Friction angle of the critical state, whose mean stress sets the cell's mean overlap.
EXPECTED_CRITICAL_FRICTION_DEG = 30.0
#: Bulk solid fraction assumed for the overburden when the bed has no target density.
BULK_SOLID_FRACTION = 0.6

DEFAULT_COLLISION_FRACTION = 0.05
#: Largest collision fraction the engine is let run at (explicit steps included): the soft rig's
#: q at 5 % was within 2 % at 0.07 at 20-40 kPa and 19 % low at 0.097.
MAX_COLLISION_FRACTION = 0.07

#: The coarsest step, per experiment and contact class (rolling resistance on or off), at which
#: halving it was *shown* to move no quantity by more than 2 % (bench/convergence.py's ensembles;
#: README "Convergence per experiment"), as fractions (of the Rayleigh time, of the Hertz
#: collision time at the peak overlap). The automatic step is held at it: each experiment uses
#: min(timestep.rayleigh_fraction, its own) and likewise for the collision fraction, unless the
#: study sets ``timestep.allow_unconverged``. An explicit step above it is refused without that
#: opt-in; the stability caps above bound even the opt-in. The contact class matters because a
#: stand-in covers only its own contact model (bench/step_coverage.py).
#: - fill: the quickstart bed at 1.78 m/s2 with rayleigh_fraction 0.25, where 0.25 t_R = 0.05 t_H
#:   (40 seeds each, with epsd2 rolling resistance and without);
#: - wheel and time scaling, rolling: the quickstart dig (N = 150 per step) at 0.12356 t_R = 0.05
#:   t_H. At 0.15 t_R (the same dig at 3.07 m/s2, N = 97) the last-half torque was not resolved
#:   within 2 % (+1.1 % [-0.6, +2.8]), so the default 0.15 is held here. Without rolling: the
#:   loop's base dig (N = 181) at 0.13363 t_R = 0.05 t_H;
#: - testbed: the test-scale testbed (epsd2, two beds pooled) at 0.13240 t_R and the loop's base
#:   testbed (no rolling, N = 263) at 0.13320 t_R, both at 0.05 t_H;
#: - triaxial, no rolling: the loop's base cell at 0.10537 t_R = 0.05 t_H (N = 321 pairs, every
#:   quantity within). With rolling: not yet a converged limit. The shipped cylinder (epsd2,
#:   0.08621 t_R = 0.05 t_H) has peak q and q at 5 % open at 5 kPa; holding rolling cells at its
#:   0.0863 would cost light cells up to 74 % more steps for a limit not shown converged either,
#:   so they take the base cell's 0.1054 until a rolling cell ensemble closes.
#: The fourth digit is rounded up: bench/step_coverage.py counts a step as covered by a stand-in
#: that ran within 1 % of it.
_WHEEL_DIG_FRACTIONS: dict[str, tuple[float, float]] = {"rolling": (0.1236, 0.05), "no_rolling": (0.1337, 0.05)}
CONVERGED_FRACTIONS: dict[str, dict[str, tuple[float, float]]] = {
    "fill": {"rolling": (0.25, 0.05), "no_rolling": (0.25, 0.05)},
    "wheel": _WHEEL_DIG_FRACTIONS,
    "time_scaling": _WHEEL_DIG_FRACTIONS,  # its runs are wheel digs at scaled rates: the dig's limit
    "testbed": {"rolling": (0.1333, 0.05), "no_rolling": (0.1333, 0.05)},
    "triaxial": {"rolling": (0.1054, 0.05), "no_rolling": (0.1054, 0.05)},
}

Experiment = Literal["fill", "wheel", "time_scaling", "testbed", "triaxial"]


ContactClass = Literal["rolling", "no_rolling"]


def contact_class(study: Study) -> ContactClass:
    """"rolling" when any layer's contacts carry a rolling-resistance model, else "no_rolling"."""
    return "rolling" if any(c.rolling_model != "off" for c in study.layer_contacts()) else "no_rolling"


def converged_fractions(experiment: str, contacts: ContactClass = "rolling") -> tuple[float, float]:
    """The experiment's converged limit for that contact class (CONVERGED_FRACTIONS). An
    experiment registered without convergence figures of its own is held to the default
    fractions, never coarser."""
    limits = CONVERGED_FRACTIONS.get(experiment)
    return limits[contacts] if limits else (DEFAULT_RAYLEIGH_FRACTION, DEFAULT_COLLISION_FRACTION)


@dataclass(frozen=True)
class StressScale:
    """The stresses an experiment's grains carry: on average, and at the peak."""

    reference_Pa: float
    peak_Pa: float
    basis: str


def _overburden(study: Study) -> tuple[float, str]:
    bed = study.bed
    grains = study.layer_grains()
    if bed.layers:
        weight = 0.0
        for layer, g in zip(bed.layers, grains):
            weight += (layer.target_bulk_density_kgm3 or BULK_SOLID_FRACTION * g.density_kgm3) * layer.thickness_m
    else:
        target = bed.target_bulk_density_kgm3
        if target is None and bed.target_porosity is not None:
            target = (1.0 - bed.target_porosity) * study.grains.density_kgm3
        weight = (target or BULK_SOLID_FRACTION * study.grains.density_kgm3) * bed.fill_height_m
    sigma = weight * study.gravity_ms2
    return sigma, f"overburden at the bed floor, rho_bulk g H = {sigma:.4g} Pa"


def wheel_contact_pressure_Pa(load_N: float, radius_m: float, width_m: float) -> float:
    """Weight over the contact patch of a rigid wheel at a sinkage of NOMINAL_SINKAGE_RATIO r."""
    arc = radius_m * math.acos(1.0 - NOMINAL_SINKAGE_RATIO)
    return load_N / (width_m * arc)


def _wheel_load(study: Study, experiment: str) -> tuple[float, float, float]:
    """(load N, radius m, width m) of the wheel of a dig or a testbed."""
    if experiment == "testbed":
        tb = study.testbed
        geom = tb.geometry
        load = float(tb.load_N(study.gravity_ms2))
    else:
        geom = study.wheel.geometry
        load = study.wheel.effective_mass_kg * study.gravity_ms2
    return load, 0.5 * geom.diameter_m, geom.width_m


def stress_scale(study: Study, experiment: str) -> StressScale:
    """The stress scale of one experiment of ``study`` (see the module docstring); a registered
    experiment says whose scale it uses (``Experiment.stress_scale``)."""

    if experiment in experiments.names():
        experiment = experiments.get(experiment).stress_scale
    over, over_basis = _overburden(study)
    if experiment == "fill":
        return StressScale(over, over, over_basis)
    if experiment in ("wheel", "testbed"):
        load, radius, width = _wheel_load(study, experiment)
        p = wheel_contact_pressure_Pa(load, radius, width)
        if p >= over:
            basis = (
                f"wheel contact pressure {load:.4g} N / ({width:.4g} m x {radius:.4g} m x "
                f"acos(1 - {NOMINAL_SINKAGE_RATIO})) = {p:.4g} Pa"
            )
            return StressScale(p, p, basis)
        return StressScale(over, over, over_basis + " (above the wheel's contact pressure)")
    if experiment == "triaxial":
        s3 = max(study.triaxial.confining_pressures_Pa)
        kp = math.tan(math.radians(45.0 + 0.5 * EXPECTED_PEAK_FRICTION_DEG)) ** 2
        kc = math.tan(math.radians(45.0 + 0.5 * EXPECTED_CRITICAL_FRICTION_DEG)) ** 2
        p = s3 * (kc + 2.0) / 3.0
        return StressScale(
            p, kp * s3,
            f"sigma3 = {s3:.4g} Pa: mean stress in shear {p:.4g} Pa (critical state at "
            f"{EXPECTED_CRITICAL_FRICTION_DEG:g} deg), peak sigma1 {kp * s3:.4g} Pa (at {EXPECTED_PEAK_FRICTION_DEG:g} deg)",
        )
    raise ValueError(f"unknown experiment {experiment!r}")


@dataclass(frozen=True)
class TimestepDecision:
    """The step of one experiment and why: what ``timestep.json`` records."""

    experiment: str
    dt_s: float
    governs: Literal["rayleigh", "collision", "explicit"]
    rayleigh_time_s: float
    rayleigh_fraction: float
    collision_time_s: float
    collision_fraction: float
    requested_fractions: tuple[float, float]
    held_at_converged: bool
    stable_limit_s: float
    converged_limit_s: float
    converged_fractions: tuple[float, float]
    contact_class: ContactClass
    beyond_converged: bool
    mean_overlap_ratio: float
    peak_overlap_ratio: float
    stress_reference_Pa: float
    stress_peak_Pa: float
    stress_basis: str
    youngs_modulus_Pa: float
    smallest_radius_m: float

    def record(self) -> dict[str, Any]:
        return {"formula": "dt = min(rayleigh_fraction t_R, collision_fraction t_H(peak overlap))",
                "reference": "regomech.study.timestep", **asdict(self)}


def decide_timestep(study: Study, experiment: str) -> TimestepDecision:
    """The time step of ``experiment`` in ``study``: the smaller of the Rayleigh and the Hertz
    collision bound (or the explicit step, which must not exceed either cap).

    The fractions used are the study's, each held at the experiment's converged limit
    (CONVERGED_FRACTIONS) unless ``timestep.allow_unconverged``; the record keeps both the
    requested and the used fractions, and says whether the hold applied."""

    ts = study.timestep
    contact = study.contact
    e, nu = contact.youngs_modulus_Pa, contact.poisson_ratio
    scale = stress_scale(study, experiment)
    coh = max(c.cohesion_energy_density_Jm3 for c in study.layer_contacts())
    peak_ratio = overlap_ratio(scale.peak_Pa, e, nu, coh)
    t_r = math.inf
    t_h = math.inf
    r_small = math.inf
    for g in study.layer_grains():
        r = g.min_radius_m()
        r_small = min(r_small, r)
        t_r = min(t_r, rayleigh_time_s(r, g.density_kgm3, e, nu))
        t_h = min(t_h, hertz_collision_time_s(r, g.density_kgm3, e, nu, peak_ratio * r))
    limit = min(MAX_RAYLEIGH_FRACTION * t_r, MAX_COLLISION_FRACTION * t_h)
    contacts = contact_class(study)
    conv_r, conv_h = converged_fractions(experiment, contacts)
    converged = min(conv_r * t_r, conv_h * t_h)
    requested = (ts.rayleigh_fraction, ts.collision_fraction)
    use_r, use_h = requested if ts.allow_unconverged else (min(requested[0], conv_r), min(requested[1], conv_h))
    if ts.mode == "explicit":
        assert ts.dt_s is not None
        dt, governs = ts.dt_s, "explicit"
    else:
        by_r, by_h = use_r * t_r, use_h * t_h
        dt, governs = (by_r, "rayleigh") if by_r <= by_h else (by_h, "collision")
    return TimestepDecision(
        experiment=experiment, dt_s=dt, governs=governs,  # type: ignore[arg-type]
        rayleigh_time_s=t_r, rayleigh_fraction=use_r,
        collision_time_s=t_h, collision_fraction=use_h,
        requested_fractions=requested, stable_limit_s=limit,
        held_at_converged=ts.mode == "auto" and dt < min(requested[0] * t_r, requested[1] * t_h) * (1 - 1e-9),
        converged_limit_s=converged, converged_fractions=(conv_r, conv_h), contact_class=contacts,
        beyond_converged=dt > converged * (1 + 1e-9),
        mean_overlap_ratio=overlap_ratio(scale.reference_Pa, e, nu, coh), peak_overlap_ratio=peak_ratio,
        stress_reference_Pa=scale.reference_Pa, stress_peak_Pa=scale.peak_Pa, stress_basis=scale.basis,
        youngs_modulus_Pa=e, smallest_radius_m=r_small,
    )


def study_experiments(study: Study) -> list[str]:
    """The experiments whose stress scales bound this study's steps (the fill always runs)."""
    return list(dict.fromkeys(["fill", *study.steps]))


def study_decisions(study: Study) -> dict[str, TimestepDecision]:
    """The step decision of each of the study's experiments, in ``study_experiments`` order: what
    the checks and warnings below read, decided once per check."""
    return {name: decide_timestep(study, name) for name in study_experiments(study)}


def check_numerics(study: Study) -> list[str]:
    """Problems of the study's time step and overlap, as messages naming the fields (empty: fine).

    Refuses an explicit step above either stable cap; an explicit step above the experiment's
    converged limit (CONVERGED_FRACTIONS; automatic steps are held at it) unless
    ``timestep.allow_unconverged``; and a mean overlap estimate
    above ``overlap.max_ratio`` (naming the Young's modulus that would keep it and its step).
    """
    problems: list[str] = []
    limit_ratio = study.overlap.max_ratio
    for name, d in study_decisions(study).items():
        if d.governs == "explicit" and d.dt_s > d.stable_limit_s:
            problems.append(
                f"timestep.dt_s = {d.dt_s:.4g} s is above the stable limit {d.stable_limit_s:.4g} s of the "
                f"{name} (the smaller of {MAX_RAYLEIGH_FRACTION} x the Rayleigh time {d.rayleigh_time_s:.4g} s and "
                f"{MAX_COLLISION_FRACTION} x the Hertz collision time {d.collision_time_s:.4g} s at "
                f"{d.stress_basis}); allowed range (0, {d.stable_limit_s:.4g}] s"
            )
        elif d.beyond_converged and not study.timestep.allow_unconverged:
            problems.append(unconverged_message(d, study.timestep))
        if d.mean_overlap_ratio > limit_ratio:
            coh = max(c.cohesion_energy_density_Jm3 for c in study.layer_contacts())
            e_need = youngs_for_overlap_Pa(d.stress_reference_Pa, limit_ratio, study.contact.poisson_ratio, coh)
            stiffer = study.model_copy(update={"contact": study.contact.model_copy(update={"youngs_modulus_Pa": e_need})})
            dt_need = decide_timestep(stiffer, name).dt_s
            problems.append(
                f"contact.youngs_modulus_Pa = {d.youngs_modulus_Pa:.4g} Pa gives an estimated mean contact "
                f"overlap of {d.mean_overlap_ratio:.1%} of the grain radius in the {name} ({d.stress_basis}), "
                f"above overlap.max_ratio = {limit_ratio:g}: use youngs_modulus_Pa >= {e_need:.3g} Pa (its "
                f"time step would be {dt_need:.3g} s), or accept softer contacts explicitly by raising "
                f"overlap.max_ratio (allowed up to 0.4)"
            )
    return problems


def unconverged_reason(d: TimestepDecision, ts: Timestep) -> str:
    """Which field puts the experiment's step above its converged limit, and by how much."""
    conv_r, conv_h = d.converged_fractions
    field = (f"timestep.dt_s = {d.dt_s:.4g} s" if d.governs == "explicit" else
             f"timestep.rayleigh_fraction = {ts.rayleigh_fraction:g}" if ts.rayleigh_fraction > conv_r else
             f"timestep.collision_fraction = {ts.collision_fraction:g}")
    return (
        f"{field} gives the {d.experiment} a step of {d.dt_s:.4g} s ({d.dt_s / d.rayleigh_time_s:.3g} x its "
        f"Rayleigh time, {d.dt_s / d.collision_time_s:.3g} x its Hertz collision time), above "
        f"{d.converged_limit_s:.4g} s (the smaller of {conv_r:g} t_R and {conv_h:g} t_H): the coarsest "
        f"{d.experiment} step {'with' if d.contact_class == 'rolling' else 'without'} rolling resistance "
        f"whose halving was shown to move its results by less than 2 % (README, "
        f"\"Convergence per experiment\")"
    )


def unconverged_message(d: TimestepDecision, ts: Timestep) -> str:
    """The refusal of a step above the experiment's converged limit, naming the allowed range."""
    conv_r, conv_h = d.converged_fractions
    return (
        f"{unconverged_reason(d, ts)}; allowed: rayleigh_fraction <= {conv_r:g} and collision_fraction <= "
        f"{conv_h:g}, or dt_s <= {d.converged_limit_s:.4g} s; or accept an unconverged step explicitly "
        f"with timestep.allow_unconverged = true"
    )


class UnconvergedStepWarning(UserWarning):
    """A step above the experiment's converged limit, accepted because the study opted in."""


class OverlapWarning(UserWarning):
    """A mean contact overlap above ``overlap.warn_ratio``: allowed, but said."""


class HeldStepWarning(UserWarning):
    """A fraction raised above the package default that an experiment does not get: its
    automatic step is held at the experiment's converged limit."""


def held_step_warnings(study: Study, decisions: dict[str, TimestepDecision] | None = None) -> list[str]:
    """Experiments whose automatic step is held below what a *raised* fraction asked for (a study
    at the default fractions is held silently: the hold is the default's meaning)."""
    ts = study.timestep
    if ts.allow_unconverged or (ts.rayleigh_fraction <= DEFAULT_RAYLEIGH_FRACTION
                                and ts.collision_fraction <= DEFAULT_COLLISION_FRACTION):
        return []
    out = []
    for name, d in (study_decisions(study) if decisions is None else decisions).items():
        if d.held_at_converged:
            conv_r, conv_h = d.converged_fractions
            out.append(
                f"{name}: timestep.rayleigh_fraction = {ts.rayleigh_fraction:g} and collision_fraction = "
                f"{ts.collision_fraction:g} are held at the {name}'s converged limit ({conv_r:g} t_R, {conv_h:g} "
                f"t_H): its step is {d.dt_s:.4g} s; timestep.allow_unconverged = true uses the fractions as given"
            )
    return out


def warn_overlaps(study: Study) -> None:
    """Issue an OverlapWarning per experiment above ``overlap.warn_ratio``, an
    UnconvergedStepWarning per opted-in step above its converged limit, and a HeldStepWarning per
    experiment held below a raised fraction (the CLI shows all three)."""
    import warnings

    decisions = study_decisions(study)
    for text in overlap_warnings(study, decisions):
        warnings.warn(text, OverlapWarning, stacklevel=3)
    for d in decisions.values():
        if d.beyond_converged and study.timestep.allow_unconverged:
            warnings.warn(f"{unconverged_reason(d, study.timestep)}; accepted (timestep.allow_unconverged)",
                          UnconvergedStepWarning, stacklevel=3)
    for text in held_step_warnings(study, decisions):
        warnings.warn(text, HeldStepWarning, stacklevel=3)


def overlap_warnings(study: Study, decisions: dict[str, TimestepDecision] | None = None) -> list[str]:
    """Experiments whose estimated mean overlap is above ``overlap.warn_ratio`` (allowed, said);
    ``decisions`` (``study_decisions``) when the caller has them already."""
    out = []
    for name, d in (study_decisions(study) if decisions is None else decisions).items():
        if d.mean_overlap_ratio > study.overlap.warn_ratio:
            out.append(
                f"{name}: estimated mean contact overlap {d.mean_overlap_ratio:.1%} of the grain radius "
                f"(above overlap.warn_ratio = {study.overlap.warn_ratio:g}) at {d.stress_basis}; stiffer "
                f"grains (contact.youngs_modulus_Pa) reduce it as E^(-2/3)"
            )
    return out


def check_measured_overlap(measured: dict[str, float], study: Study, where: str) -> None:
    """Fail loudly when a run's measured mean overlap exceeds ``overlap.max_ratio``."""
    limit = study.overlap.max_ratio
    if measured["mean_overlap_ratio"] > limit:
        raise EngineError(
            f"{where}: measured mean contact overlap {measured['mean_overlap_ratio']:.1%} of the grain radius "
            f"(99th percentile {measured['p99_overlap_ratio']:.1%}) is above overlap.max_ratio = {limit:g}: "
            f"the grains are too soft for this load (raise contact.youngs_modulus_Pa)"
        )


def write_timestep_record(run_dir: Path, decision: TimestepDecision, measured: dict[str, Any] | None = None) -> Path:
    """``timestep.json``: the step, both time scales, which governs, expected (and measured) overlaps."""
    rec = decision.record()
    if measured is not None:
        rec["measured_overlap"] = measured
    return write_json_atomic(Path(run_dir) / "timestep.json", rec)


def record_and_check_overlap(study: Study, experiment: str, atoms: Any, run_dir: Path, max_types: int | None) -> dict[str, Any]:
    """After a run: measure the overlaps of its final frame, write ``timestep.json`` (decision
    and measurement), and raise EngineError if the measured mean exceeds ``overlap.max_ratio``.

    Multisphere clumps are not measured: their own spheres overlap by construction, and the
    dump does not say which spheres share a clump.
    """
    decision = decide_timestep(study, experiment)
    if study.grains.shape.kind != "sphere":
        measured: dict[str, Any] = {"measured": False, "reason": "multisphere clumps overlap by construction"}
        write_timestep_record(run_dir, decision, measured)
        return measured
    measured = {"measured": True, **measured_overlaps(atoms, max_types)}
    write_timestep_record(run_dir, decision, measured)
    check_measured_overlap(measured, study, f"{experiment} in {run_dir}")
    return measured
