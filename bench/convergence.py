"""Is each experiment's automatic time step converged? Quantities of interest against the step.

The automatic step (regomech.study.timestep: the smaller of 0.15 Rayleigh times and 0.05 Hertz
collision times at the experiment's peak overlap).

- triaxial: the soft-grain rig of issue #11 (3-4 mm spheres, E = 5 MPa, Hertz-Mindlin, friction
  0.5, no rolling resistance, 720 grains), sigma3 = 10, 20 and 40 kPa, one run per step at
  factors {1.4, 1, 0.5, 0.25} x auto (1.4x probes above the default; explicit steps are set on a
  validated study with ``model_copy``, so probes above the caps still run): q at 5 % axial
  strain, peak q (to 6 %), void ratio after consolidation, against the smallest step. The cell is
  quasi-static and nearly deterministic, so single runs resolve 2 %.
- wheel and testbed: single runs are chaotic (runs started 10-20 um apart scatter by 15 % in
  the wheel's last-half torque and 200 % in the testbed's drawbar pull), so each is an
  **ensemble**: N replicates at the automatic step dt and N at dt/2. Every run of an experiment starts from the same bed restart;
  replicate k (k = 0 .. N-1) starts the wheel k x 10 um higher, at both steps. The bed
  realisation is thus common to both steps (common random numbers: bed-to-bed scatter cancels
  in the difference; the means are for this one bed), and the tiny start-gap perturbation
  samples the chaotic trajectories on it. Runs are interleaved (dt, dt/2 for replicate 0, then
  replicate 1, ...), so a load change on the shared machine or a stopped campaign leaves
  balanced ensembles.
  - wheel: the quickstart wheel (10 cm, 1.5 kg on the 947 mm arm, 3 rad/s, 0.3 s settle, 0.8 s
    dig): torque time-averaged over the whole dig (every 5 ms sample of the spin phase, not the
    last-half window), final sinkage;
  - testbed: tests/test_testbed.py's scale (2.3k grains of 4-5 mm, a 9 cm wheel under 7 N,
    0.1 m/s over 80 mm at slip 0.3): torque, sinkage and drawbar-pull coefficient DP/W, each
    averaged over one fixed window, the last 60 % of the drive (48 mm; the run's own adaptive
    steady window varies from run to run and would add scatter).

  - testbed, also over the whole drive (``drive_*``: twice the samples, about two thirds of the
    per-run scatter, and a step effect on the approach to steady state counts too);
  - fill: the quickstart bed alone, replicate k poured from bed.seed + k (paired by seed): bulk
    density, surface height, mean and 99th-percentile overlap of the settled bed;
  - cylinder_ensemble: the shipped dense cylinder (``triaxial_cylinder.toml``), replicate k
    poured from bed.seed + k (the same grain cloud at both steps; specimen-to-specimen scatter
    stays in the per-run scatter but is common to the pair): peak friction angle, peak q, q at 5 %
    and void ratio after consolidation at each sigma3;
  - rig_ensemble: the same for issue #11's soft-grain rig (``rig_soft_triaxial.toml``, 10-40 kPa),
    whose single runs scatter by about 2 % in q at 5 % at 10 kPa;
  - base_wheel, base_testbed, base_triaxial: the measured-data loop's base studies
    (``studies/measured/base_*.toml``) as they ship, on one rank: plain Hertz-Mindlin spheres
    without rolling resistance, a contact model no other stand-in has. The wheel dig and the
    testbed by start gap (quantities as above), the 590-grain cell at 2 and 6 kPa paired by seed.
  ``--bed-seed S`` repeats an ensemble on another bed (own run directories and results key);
  ``--pool testbed,testbed_bed22`` pools the recorded comparisons of those beds (inverse-variance
  weights, with a between-bed variance when they disagree: ``pooled_comparison``).

  Per quantity, over the replicates run at both steps (the means wander with the start gap, so
  an ensemble grown further at one step is compared over the same gaps only): ensemble mean +-
  standard error at each step, the difference
  dt - dt/2 with its SE (Welch), its 95 % interval (Student t, Welch-Satterthwaite degrees of
  freedom) and a verdict. Torque and sinkage use a relative band (2 % of the dt/2 mean; the
  mean's own uncertainty in that ratio is second order and neglected); DP/W uses an absolute
  band (0.02 in DP/W), since drawbar pull crosses zero with slip and a relative band on it is
  meaningless. "within" only if the whole 95 % interval lies inside the band; "moves" if it lies
  wholly outside; otherwise "not resolved" with the bound the ensemble gives (|difference| <
  the larger end of the interval, at 95 %).
  The standard error allows for correlation between neighbouring replicates (``serial_mean_se``:
  replicates k and k + 1 start 10 um apart and need not decorrelate within a run; the wheel's
  dig torque has a lag-1 correlation of +0.28 at both steps): the larger of std/sqrt(N) and the
  Newey-West SE (lag floor(4 (N/100)^(2/9)), Bartlett weights). On AR(1) series of 150 with
  lag-1 correlation 0.3 / 0.5 its 95 % intervals cover the mean 90 % / 93 % of the time, where
  std/sqrt(N) covers it about 85 % / 75 %; the record keeps the std/sqrt(N) interval too
  (``serial``).

Run: ``.venv/bin/python bench/convergence.py [--quick] [--only triaxial|fill|wheel|testbed|cylinder_ensemble|...]
[--repeats N] [--resume | --recorded-only] [--budget-s S] [--jobs J] [--bed-seed S] [--set field=value]
[--pool KEY,KEY]``.
The triaxial sweep writes results/convergence.json,
the ensembles results/convergence_ensemble.json (``--only`` keeps the other experiments'
recorded results). ``--resume`` reuses a run recorded in its run directory or, in a checkout
without ``bench/out``, in the results file (same study hash), so an ensemble grows from a clone.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import statistics
import sys
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, as_completed, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import pandas as pd  # noqa: E402

from regomech.experiments import testbed as tb_step  # noqa: E402
from regomech.experiments import triaxial  # noqa: E402
from regomech.experiments import wheel as wheel_step  # noqa: E402
from regomech.study.models import Study, Timestep  # noqa: E402
from regomech.errors import EngineError  # noqa: E402

BAND = 0.02
FACTORS = {"quick": [1.4, 1.0, 0.5], "default": [1.4, 1.0, 0.5, 0.25]}

#: the independent soft-grain rig of issue #11
RIG: dict[str, Any] = C.read_study_dict(C.STUDIES / "rig_soft_triaxial.toml")


def at_step(study: Study, dt: float) -> Study:
    """The study with an explicit step, not re-validated (so probes above the caps run)."""
    return study.model_copy(update={"timestep": Timestep(mode="explicit", dt_s=dt)})


def rel(a: float, b: float) -> float:
    return (a - b) / b if b else float("nan")


#: the shipped cylindrical cell (its own grains and pressures)
CYLINDER: dict[str, Any] = C.read_study_dict(C.STUDIES / "triaxial_cylinder.toml")


def _variant(base: dict[str, Any], contact: dict[str, Any] | None = None, triaxial: dict[str, Any] | None = None,
             drop: tuple[str, ...] = ()) -> dict[str, Any]:
    d = copy.deepcopy(base)
    d["contact"].update(contact or {})
    d["triaxial"].update(triaxial or {})
    for k in drop:
        d["triaxial"].pop(k, None)
    return d


#: probes that say where a cell's step dependence comes from: (rig, pressures or None for the rig's own)
CELL_PROBES: dict[str, tuple[dict[str, Any], list[float] | None]] = {
    # the shipped cylinder: 12 staves, dense (frictionless) consolidation, epsd2 rolling 0.1
    "cylinder": (CYLINDER, None),
    # the same without rolling resistance: is it the rolling model?
    "cylinder_no_rolling": (_variant(CYLINDER, {"rolling_model": "off", "rolling_friction": 0.0}), None),
    # the soft rig with the cylinder's epsd2 rolling resistance, in the cube
    "cube_rolling": (_variant(RIG, {"rolling_model": "epsd2", "rolling_friction": 0.1}), [10000.0, 40000.0]),
    # the cylinder study's grains and dense preparation in the cube: is it the cell?
    "cube_dense": (_variant(CYLINDER, triaxial={"cell": "cube"}, drop=("cylinder",)), None),
}


def triaxial_rows(factors: list[float], pressures: list[float] | None, rig: dict[str, Any] = RIG,
                  name: str = "triaxial") -> list[dict[str, Any]]:
    """One triaxial run per step factor of ``rig`` (at ``pressures``, or the rig's own)."""
    tri = {**rig["triaxial"], **({"confining_pressures_Pa": pressures} if pressures else {})}
    base = C.study({**{k: v for k, v in rig.items() if k != "sweep"}, "triaxial": tri})
    auto = base.dt_s("triaxial")
    rows = []
    for f in factors:
        st = at_step(base, f * auto)
        out = C.OUT / "convergence" / f"{name}_{f:g}"
        err = None
        try:
            triaxial.run(st, out, C.make_engine(1, rusage=False), None, out / "fill")
        except EngineError as e:  # a coarse step may fail a check: keep what was measured
            err = str(e).splitlines()[0]
        curves = out / "triaxial" / "curves.csv"
        if not curves.is_file():
            rows.append({"factor": f, "dt_s": f * auto, "error": err})
            continue
        c = pd.read_csv(curves)
        for s3, g in c.groupby("sigma3_Pa"):
            i5 = (g["axial_strain"] - 0.05).abs().idxmin()
            rows.append({"experiment": name, "factor": f, "dt_s": f * auto, "sigma3_Pa": float(s3),
                         "q5_Pa": float(g.loc[i5, "deviator_stress_Pa"]), "qpeak_Pa": float(g["deviator_stress_Pa"].max()),
                         "void_ratio_consolidated": float(g["void_ratio"].iloc[0]), "error": err})
    return rows


def mark(rows: list[dict[str, Any]], keys: list[str], group: str | None) -> None:
    """Relative difference of each quantity against the smallest step of its group."""
    groups: dict[Any, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(r.get(group) if group else None, []).append(r)
    for rs in groups.values():
        ref = min((r for r in rs if all(r.get(k) is not None for k in keys)), key=lambda r: r["factor"], default=None)
        if ref is None:
            continue
        for r in rs:
            ok = r.get("error") is None
            for k in keys:
                if r.get(k) is None:
                    ok = False
                    continue
                r[f"{k}_vs_smallest"] = rel(r[k], ref[k])
                ok = ok and abs(r[f"{k}_vs_smallest"]) <= BAND
            r["converged"] = ok


# ------------------------------------------------------------------ ensembles (wheel, testbed)

#: the steps of an ensemble comparison, as factors of the automatic step
ENSEMBLE_FACTORS = (1.0, 0.5)
#: replicates per step (``--repeats`` overrides)
REPLICATES = {"quick": {"fill": 2, "wheel": 2, "testbed": 2, "cylinder_ensemble": 2, "rig_ensemble": 2,
                        "base_wheel": 2, "base_testbed": 2, "base_triaxial": 2},
              "default": {"fill": 20, "wheel": 4, "testbed": 6, "cylinder_ensemble": 6, "rig_ensemble": 6,
                          "base_wheel": 4, "base_testbed": 6, "base_triaxial": 6}}
#: replicate k starts the wheel k x GAP_STEP_M higher (runs 10 um apart are known to decorrelate)
GAP_STEP_M = 1e-5
#: the testbed's averaging window: the last TESTBED_WINDOW of the drive (by time: equal travel)
TESTBED_WINDOW = 0.6
#: do not start an engine run while the 1-minute load average is above this (shared machine);
#: right after one of ours, its own contribution (1) is allowed for
MAX_LOAD = 2.5


@dataclass(frozen=True)
class Quantity:
    key: str
    label: str
    band: float
    absolute: bool  # band in the quantity's units (DP/W crosses zero) rather than relative
    fmt: str
    scale: float = 1.0  # display only (m -> mm)


@dataclass(frozen=True)
class Ensemble:
    """One experiment's ensemble: its test study, the config section holding ``start_gap_m``
    (also the experiment name of ``Study.dt_s``), and a run function (study, out dir, bed dir)
    -> the run's quantities of interest."""

    name: str
    base: Callable[[str], Study]
    run: Callable[[Study, Path, Path | None], dict[str, Any]]
    quantities: tuple[Quantity, ...]
    #: (study at its step, replicate k) -> (replicate k's study, what was perturbed, for the record);
    #: None: the wheel's start gap, k x GAP_STEP_M higher (section ``name``)
    perturb: Callable[[Study, int], tuple[Study, dict[str, Any]]] | None = None
    #: (study, out dir) -> the quantities again from a finished run's files (a resumed record
    #: that lacks a quantity added since it ran gets it without a rerun)
    reread: Callable[[Study, Path], dict[str, Any]] | None = None
    #: whether the run starts from the study's filled bed (a poured triaxial cell does not)
    needs_bed: bool = True
    #: the experiment whose automatic step is halved (``Study.dt_s``); "" for ``name``
    experiment: str = ""
    #: replicate k shares its specimen at both steps (a seed, not a chaotic start gap): the verdict
    #: comes from the paired interval
    paired: bool = False
    #: appended to ``name`` in run directories and the results key (another bed: ``_bed<seed>``)
    tag: str = ""

    @property
    def step_experiment(self) -> str:
        """The experiment whose step is halved, also the section holding ``start_gap_m``."""
        return self.experiment or self.name


def with_field(st: Study, section: str, fld: str, value: Any) -> Study:
    """The study with ``section.fld`` replaced (not re-validated: probes may leave the caps)."""
    sec = getattr(st, section)
    return st.model_copy(update={section: sec.model_copy(update={fld: value})})


def with_settings(ex: Ensemble, settings: list[str]) -> Ensemble:
    """The ensemble with ``section.field=value`` settings (value: JSON) on its study: a probe of a
    deck setting (``testbed.output_every_s=0.005``), with its own runs and results key. A field of
    the study itself has no section (``gravity=3.07``); it is re-validated, a section's field is not."""
    parsed: list[tuple[str, str, Any]] = []
    for item in settings:
        key, sep, value = item.partition("=")
        section, dot, fld = key.rpartition(".")
        if not sep or not fld:
            raise ValueError(f"--set {item!r}: expected section.field=value or field=value")
        parsed.append((section, fld, json.loads(value)))

    def base(mode: str) -> Study:
        st = ex.base(mode)
        for section, fld, value in parsed:
            if not section:
                if fld not in type(st).model_fields:
                    raise ValueError(f"--set {fld}: a study has no field {fld!r}")
                st = type(st).model_validate({**st.model_dump(), fld: value})
                continue
            if fld not in type(getattr(st, section)).model_fields:
                raise ValueError(f"--set {section}.{fld}: {section} has no field {fld!r}")
            st = with_field(st, section, fld, value)
        return st
    tag = "_set-" + "-".join(f"{fld}{value:g}" if isinstance(value, float) else f"{fld}{value}" for _, fld, value in parsed)
    return dataclasses.replace(ex, base=base, tag=ex.tag + tag)


def on_bed(ex: Ensemble, seed: int) -> Ensemble:
    """The same ensemble on the bed (or specimen clouds) of another seed: its own runs and results key."""
    def base(mode: str) -> Study:
        return with_field(ex.base(mode), "bed", "seed", seed)
    return dataclasses.replace(ex, base=base, tag=ex.tag + f"_bed{seed}")


def wheel_study(mode: str) -> Study:
    d = C.read_study_dict(C.STUDIES / "quickstart.toml")
    d["engine"] = {"ranks": 1}
    d["steps"] = ["fill", "wheel"]
    d["wheel"] = {**d["wheel"], "settle_s": 0.3, "dig_s": 0.3 if mode == "quick" else 0.8, "render": False}
    return C.study(d)


def run_wheel(st: Study, out: Path, bed_dir: Path | None) -> dict[str, Any]:
    assert bed_dir is not None  # Ensemble.needs_bed
    s = wheel_step.run(st, out, C.make_engine(1, rusage=False), None, bed_dir)
    ts = pd.read_csv(out / "wheel" / "timeseries.csv")
    dig = ts[ts["phase"] == "dig"]
    return {"dig_torque_Nm": float(dig["torque_Nm"].mean()), "final_sinkage_m": float(s["final_sinkage_m"]),
            "last_half_torque_Nm": s.get("steady_torque_mean_Nm"), "dig_samples": int(len(dig)),
            "mean_overlap": (s.get("overlap") or {}).get("mean_overlap_ratio"), "engine_wall_s": s.get("wall_s")}


#: a small testbed (tests/test_testbed.py's scale): 2.3k grains of 4-5 mm, a 9 cm wheel under 7 N,
#: 0.1 m/s over 80 mm at slip 0.3
TESTBED: dict[str, Any] = {
    "name": "conv_testbed",
    "steps": ["fill", "testbed"],
    "grains": {"size": {"kind": "discrete", "radii_m": [0.004, 0.005], "mass_fractions": [0.5, 0.5]}},
    "bed": {"length_m": 0.24, "width_m": 0.13, "fill_height_m": 0.045, "box_height_m": 0.18, "seed": 21},
    "overlap": {"max_ratio": 0.15},
    "testbed": {"normal_load_N": 7.0, "carriage_speed_ms": 0.1, "travel_m": 0.08, "slip": 0.3,
                "wall_margin_diameters": 2.0, "render": False,
                "geometry": {"diameter_m": 0.09, "width_m": 0.04, "grouser_count": 10, "grouser_height_m": 0.005,
                             "grouser_thickness_m": 0.003, "mesh_size_m": 0.008}},
}


def testbed_study(mode: str) -> Study:
    return C.study(TESTBED)


def testbed_quantities(out: Path, load_N: float) -> dict[str, Any]:
    """A finished testbed run's quantities, from its timeseries: torque, sinkage and DP/W over the
    whole drive (all of it: a longer mean, two thirds of the window's per-run scatter) and over the
    last TESTBED_WINDOW of it (the steady part)."""
    ts = pd.read_csv(out / "testbed" / "timeseries.csv")
    drive = ts[ts["phase"] == "drive"]
    t0, t1 = float(drive["time_s"].iloc[0]), float(drive["time_s"].iloc[-1])
    win = drive[drive["time_s"] >= t1 - TESTBED_WINDOW * (t1 - t0)]
    return {"torque_Nm": float(win["torque_Nm"].mean()), "sinkage_m": float(win["sinkage_m"].mean()),
            "dp_coefficient": float(win["drawbar_pull_N"].mean()) / load_N, "window_samples": int(len(win)),
            "drive_torque_Nm": float(drive["torque_Nm"].mean()), "drive_sinkage_m": float(drive["sinkage_m"].mean()),
            "drive_dp_coefficient": float(drive["drawbar_pull_N"].mean()) / load_N, "drive_samples": int(len(drive))}


def run_testbed(st: Study, out: Path, bed_dir: Path | None) -> dict[str, Any]:
    assert bed_dir is not None  # Ensemble.needs_bed
    summ = tb_step.run(st, out, C.make_engine(1, rusage=False), None, bed_dir)
    load_rec = summ.get("load_N") or st.testbed.normal_load_N
    if load_rec is None:
        raise ValueError(f"testbed run in {out}: its summary records no load_N and the study sets no normal_load_N")
    load = float(load_rec)
    return {**testbed_quantities(out, load), "steady": summ.get("steady"),
            "own_window_dp_coefficient": summ.get("drawbar_pull_coefficient"), "engine_wall_s": summ.get("wall_s")}


def reread_testbed(st: Study, out: Path) -> dict[str, Any]:
    if st.testbed.normal_load_N is None:
        raise ValueError("testbed.normal_load_N: the ensemble's study sets the load")
    return testbed_quantities(out, st.testbed.normal_load_N)


#: the cylinder ensemble's pressures (the shipped study's)
CYLINDER_PRESSURES_PA = tuple(float(p) for p in CYLINDER["triaxial"]["confining_pressures_Pa"])
#: replicate k's specimen is poured from bed.seed + k x SEED_STEP (the same cloud at every step)
SEED_STEP = 1


def cylinder_study(mode: str) -> Study:
    d = copy.deepcopy(CYLINDER)
    d["engine"] = {"ranks": 1}
    return C.study(d)


def seed_perturbation(st: Study, k: int) -> tuple[Study, dict[str, Any]]:
    """Replicate k: a specimen poured from another grain cloud (bed.seed + k), the same at every step."""
    seed = st.bed.seed + k * SEED_STEP
    return with_field(st, "bed", "seed", seed), {"seed": seed}


def _kpa(s3: float) -> str:
    return f"{s3 / 1000:g}kPa"


def run_cylinder(st: Study, out: Path, bed_dir: Path | None) -> dict[str, Any]:
    """The shipped cylinder's quantities: q at 5 %, peak q and void ratio after consolidation per
    sigma3, and the fitted peak friction angle."""
    s = triaxial.run(st, out, C.make_engine(1, rusage=False), None, None)
    c = pd.read_csv(out / "triaxial" / "curves.csv")
    row: dict[str, Any] = {"friction_angle_peak_deg": float(s["friction_angle_peak_deg"]), "engine_wall_s": s.get("wall_s")}
    for s3, g in c.groupby("sigma3_Pa"):
        i5 = (g["axial_strain"] - 0.05).abs().idxmin()
        ipk = g["deviator_stress_Pa"].idxmax()
        row[f"q5_{_kpa(float(s3))}_Pa"] = float(g.loc[i5, "deviator_stress_Pa"])
        row[f"qpeak_{_kpa(float(s3))}_Pa"] = float(g.loc[ipk, "deviator_stress_Pa"])
        row[f"strain_at_peak_{_kpa(float(s3))}"] = float(g.loc[ipk, "axial_strain"])
        row[f"e_{_kpa(float(s3))}"] = float(g["void_ratio"].iloc[0])
    return row


def rig_study(mode: str) -> Study:
    """The soft-grain rig of issue #11 (studies/rig_soft_triaxial.toml) at 10, 20 and 40 kPa."""
    d = copy.deepcopy(RIG)
    d["engine"] = {"ranks": 1}
    return C.study(d)


#: the rig ensemble's pressures (the rig's own)
RIG_PRESSURES_PA = tuple(float(p) for p in RIG["triaxial"]["confining_pressures_Pa"])


def _cylinder_quantities(pressures: tuple[float, ...] = CYLINDER_PRESSURES_PA) -> tuple[Quantity, ...]:
    qs = [Quantity("friction_angle_peak_deg", "peak friction angle (deg)", BAND, False, ".2f")]
    for s3 in pressures:
        k = _kpa(s3)
        qs += [Quantity(f"qpeak_{k}_Pa", f"peak q at {k[:-3]} kPa (Pa)", BAND, False, ".0f"),
               Quantity(f"q5_{k}_Pa", f"q at 5 % at {k[:-3]} kPa (Pa)", BAND, False, ".0f"),
               Quantity(f"e_{k}", f"e after consolidation at {k[:-3]} kPa", BAND, False, ".4f")]
    return tuple(qs)


def fill_study(mode: str) -> Study:
    """The quickstart's bed alone (2.5k grains of 4-5 mm, 0.05 m deep, no density target: the
    poured density is free to show a step effect)."""
    d = C.read_study_dict(C.STUDIES / "quickstart.toml")
    d["engine"] = {"ranks": 1}
    d["steps"] = ["fill"]
    return C.study(d)


def run_fill_replicate(st: Study, out: Path, bed_dir: Path | None) -> dict[str, Any]:
    """One pour and settle: bulk density, surface height, mean and 99th-percentile contact overlap
    of the settled bed, and the grains lost (none may be)."""
    from regomech.experiments.fill import run_fill

    b = run_fill(st, out, C.make_engine(1, rusage=False))
    ov = b.get("overlap") or {}
    if b.get("lost_grains"):
        raise EngineError(f"fill in {out}: {b['lost_grains']} grains lost")
    return {"bulk_density_kgm3": float(b["bulk_density_kgm3"]), "surface_height_m": float(b["surface_height_m"]),
            "mean_overlap_ratio": ov.get("mean_overlap_ratio"), "p99_overlap_ratio": ov.get("p99_overlap_ratio"),
            "n_grains": b.get("n_grains"), "lost_grains": b.get("lost_grains"), "settled": b.get("settled"),
            "engine_wall_s": b.get("wall_s")}


#: the measured-data loop's base studies (``studies/measured/base_*.toml``), run as they ship on one
#: rank: plain Hertz-Mindlin spheres, no rolling resistance, the contact model no other stand-in has
MEASURED = C.STUDIES / "measured"


def measured_study(name: str) -> Callable[[str], Study]:
    """``studies/measured/<name>.toml`` as it ships (its ``extends`` resolved), on one rank."""
    def base(mode: str) -> Study:
        d = C.read_study_dict(MEASURED / f"{name}.toml")
        d["engine"] = {**d.get("engine", {}), "ranks": 1}
        return C.study(d)
    return base


def _measured_cell_quantities() -> tuple[Quantity, ...]:
    d = C.read_study_dict(MEASURED / "base_triaxial.toml")
    return _cylinder_quantities(tuple(float(p) for p in d["triaxial"]["confining_pressures_Pa"]))


#: the wheel dig's quantities of interest (the quickstart dig and the loop's base dig)
WHEEL_QUANTITIES = (
    Quantity("dig_torque_Nm", "mean dig torque (N m)", BAND, False, ".4f"),
    Quantity("final_sinkage_m", "final sinkage (mm)", BAND, False, ".2f", 1e3),
    Quantity("last_half_torque_Nm", "last-half torque (N m; the run's steady window)", BAND, False, ".4f"))
#: the testbed's: torque, sinkage and DP/W over the window and over the whole drive
TESTBED_QUANTITIES = (
    Quantity("torque_Nm", "steady torque (N m)", BAND, False, ".4f"),
    Quantity("sinkage_m", "sinkage (mm)", BAND, False, ".2f", 1e3),
    Quantity("dp_coefficient", "DP/W", 0.02, True, ".3f"),
    Quantity("drive_torque_Nm", "whole-drive torque (N m)", BAND, False, ".4f"),
    Quantity("drive_sinkage_m", "whole-drive sinkage (mm)", BAND, False, ".2f", 1e3),
    Quantity("drive_dp_coefficient", "whole-drive DP/W", 0.02, True, ".3f"))


ENSEMBLES: dict[str, Ensemble] = {
    "fill": Ensemble("fill", fill_study, run_fill_replicate, (
        Quantity("bulk_density_kgm3", "bulk density (kg/m3)", BAND, False, ".1f"),
        Quantity("surface_height_m", "surface height (mm)", BAND, False, ".2f", 1e3),
        Quantity("mean_overlap_ratio", "mean contact overlap (% of r)", BAND, False, ".3f", 100.0),
        Quantity("p99_overlap_ratio", "99th-percentile overlap (% of r)", BAND, False, ".3f", 100.0)),
        perturb=seed_perturbation, needs_bed=False, experiment="fill", paired=True),
    "wheel": Ensemble("wheel", wheel_study, run_wheel, WHEEL_QUANTITIES),
    "testbed": Ensemble("testbed", testbed_study, run_testbed, TESTBED_QUANTITIES, reread=reread_testbed),
    "cylinder_ensemble": Ensemble("cylinder_ensemble", cylinder_study, run_cylinder, _cylinder_quantities(),
                                  perturb=seed_perturbation, needs_bed=False, experiment="triaxial", paired=True),
    # the single runs scatter by about 2 % in q at 5 % at 10 kPa (4 steps, no order): as an ensemble
    "rig_ensemble": Ensemble("rig_ensemble", rig_study, run_cylinder, _cylinder_quantities(RIG_PRESSURES_PA),
                             perturb=seed_perturbation, needs_bed=False, experiment="triaxial", paired=True),
    # the loop's base studies as they ship (rolling resistance off): the wheel dig and testbed by
    # start gap like the others, the cell paired by specimen seed
    "base_wheel": Ensemble("base_wheel", measured_study("base_wheel"), run_wheel, WHEEL_QUANTITIES,
        experiment="wheel"),
    "base_testbed": Ensemble("base_testbed", measured_study("base_testbed"), run_testbed, TESTBED_QUANTITIES, reread=reread_testbed,
        experiment="testbed"),
    "base_triaxial": Ensemble("base_triaxial", measured_study("base_triaxial"), run_cylinder,
                              _measured_cell_quantities(), perturb=seed_perturbation, needs_bed=False,
                              experiment="triaxial", paired=True),
}


def with_gap(st: Study, section: str, gap: float) -> Study:
    return with_field(st, section, "start_gap_m", getattr(st, section).start_gap_m + gap)


def gap_perturbation(section: str) -> Callable[[Study, int], tuple[Study, dict[str, Any]]]:
    """Replicate k starts the wheel k x GAP_STEP_M higher (same bed restart: common random numbers)."""
    def perturb(st: Study, k: int) -> tuple[Study, dict[str, Any]]:
        return with_gap(st, section, k * GAP_STEP_M), {"start_gap_plus_um": k * GAP_STEP_M * 1e6}
    return perturb


def study_hash(st: Study) -> str:
    return hashlib.sha1(st.model_dump_json().encode()).hexdigest()[:16]


def wait_for_load(ours_just_ran: bool, max_load: float = MAX_LOAD) -> None:
    limit = max_load + (1.0 if ours_just_ran else 0.0)
    while (la := C.loadavg()[0]) > limit:
        print(f"  load average {la:.2f} > {limit:.1f}: waiting", flush=True)
        time.sleep(30)


def _replicate(ex: Ensemble, base: Study, auto: float, k: int, f: float) -> tuple[Study, dict[str, Any], Path]:
    """Replicate ``k``'s study at ``f`` x the automatic step, what was perturbed, and its run directory."""
    st, perturbed = (ex.perturb or gap_perturbation(ex.step_experiment))(at_step(base, f * auto), k)
    return st, perturbed, C.OUT / "convergence" / "ensemble" / f"{ex.name}{ex.tag}_{f:g}_rep{k}"


def results_path(mode: str) -> Path:
    """The ensembles' results file (``C.write_results("convergence_ensemble", ..., mode)`` writes it)."""
    return C.RESULTS / f"convergence_ensemble{'_quick' if mode == 'quick' else ''}.json"


def results_rows(ex: Ensemble, mode: str) -> dict[tuple[int, float], dict[str, Any]]:
    """The runs the results file records for this ensemble, by (replicate, factor): a checkout
    without ``bench/out`` (a fresh clone) resumes from them instead of rerunning."""
    path = results_path(mode)
    rec = json.loads(path.read_text()).get(ex.name + ex.tag, {}) if path.is_file() else {}
    return {(int(r["replicate"]), float(r["factor"])): r for r in rec.get("runs", [])
            if r.get("study_hash") and r.get("error") is None}


def _recorded(ex: Ensemble, st: Study, out: Path,
              fallback: dict[str, Any] | None = None) -> dict[str, Any] | None:
    """The run's recorded quantities if they are for this study (hash), else None: from its run
    directory, or else from ``fallback`` (its row in the results file) when that holds every quantity."""
    rec = out / "quantities.json"
    if not rec.is_file():
        if (fallback is not None and fallback.get("study_hash") == study_hash(st)
                and all(fallback.get(q.key) is not None for q in ex.quantities)):
            return {**fallback, "resumed": True, "from_results_file": True}
        return None
    row: dict[str, Any] = json.loads(rec.read_text())
    if row.get("study_hash") != study_hash(st):
        return None
    if ex.reread is not None and row.get("error") is None and any(q.key not in row for q in ex.quantities):
        row.update(ex.reread(st, out))
        rec.write_text(json.dumps(row, indent=1))
    row["resumed"] = True
    return row


def _run_one(ex: Ensemble, base: Study, auto: float, bed_dir: Path | None, k: int, f: float, resume: bool,
             fallback: dict[str, Any] | None = None) -> dict[str, Any]:
    """Replicate ``k`` at ``f`` x the automatic step, or its record when ``resume`` finds it for
    this study (in its run directory, or ``fallback``: its row in the results file)."""
    st, perturbed, out = _replicate(ex, base, auto, k, f)
    if resume and (row := _recorded(ex, st, out, fallback)) is not None:
        return row
    t0 = time.monotonic()
    row = {"experiment": ex.name + ex.tag, "factor": f, "dt_s": f * auto, "replicate": k,
           **perturbed, "study_hash": study_hash(st), "error": None}
    try:
        row.update(ex.run(st, out, bed_dir))
    except EngineError as e:  # keep the failure; the ensemble statistics leave it out
        row["error"] = str(e).splitlines()[0]
    row["wall_s"] = time.monotonic() - t0
    row["loadavg_after"] = C.loadavg()
    out.mkdir(parents=True, exist_ok=True)
    (out / "quantities.json").write_text(json.dumps(row, indent=1))
    return row


def ensemble_rows(ex: Ensemble, mode: str, n: int, resume: bool, budget_s: float | None,
                  factors: tuple[float, ...] = ENSEMBLE_FACTORS, max_load: float = MAX_LOAD,
                  jobs: int = 1, recorded_only: bool = False) -> list[dict[str, Any]]:
    """Run ``n`` replicates at each of ``factors`` x the automatic step, interleaved, ``jobs`` at a time.

    With ``resume`` a run whose recorded quantities match its study (hash) is not rerun. With
    ``budget_s`` no further run is started once the time spent plus the mean time of a finished
    run would exceed it. Each run is one engine rank on the same bed restart, so runs in parallel
    give the same numbers as in series (the engine is deterministic for a given rank count). With
    ``recorded_only`` nothing runs: every recorded run of this study at ``factors``. With ``resume``
    or ``recorded_only`` a recorded run beyond replicate ``n`` is kept, so a smaller ``n`` never
    drops runs from the results file."""
    base = ex.base(mode)
    bed_dir = (C.ensure_bed(base, ranks=1, engine=C.make_engine(1, rusage=False))
               if ex.needs_bed and not recorded_only else None)
    auto = base.dt_s(ex.step_experiment)
    tasks = [(k, f) for k in range(n) for f in factors]
    in_results = results_rows(ex, mode) if (resume or recorded_only) else {}
    beyond = [(k, f) for k in sorted({k for k, _ in in_results if k >= n}) for f in factors]
    if recorded_only:
        found = []
        for k, f in tasks + beyond:
            st, _, out = _replicate(ex, base, auto, k, f)
            if (row := _recorded(ex, st, out, in_results.get((k, f)))) is not None:
                found.append(row)
        return found
    rows: dict[tuple[int, float], dict[str, Any]] = {}
    t_start = time.monotonic()

    def show(row: dict[str, Any]) -> None:
        q = ", ".join(f"{x.key} {row[x.key] * x.scale:{x.fmt}}" for x in ex.quantities if row.get(x.key) is not None)
        print(f"  {ex.name}{ex.tag} x{row['factor']:g} rep {row['replicate']}: {q or row.get('error')} "
              f"({row.get('wall_s', 0):.0f} s)", flush=True)

    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        pending: dict[Future[dict[str, Any]], tuple[int, float]] = {}
        for k, f in tasks:
            # the first run alone: it builds the wheel mesh (gmsh's state is per process) into the cache
            while len(pending) >= (max(1, jobs) if rows else 1):
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    rows[pending.pop(fut)] = row = fut.result()
                    show(row)
            ran = [r.get("wall_s", 0.0) for r in rows.values() if not r.get("resumed")]
            if budget_s is not None and ran and time.monotonic() - t_start + sum(ran) / len(ran) > budget_s:
                print(f"  {ex.name}: budget {budget_s:.0f} s reached at replicate {k}", flush=True)
                break
            wait_for_load(bool(ran) or bool(pending), max_load + len(pending))
            pending[pool.submit(_run_one, ex, base, auto, bed_dir, k, f, resume, in_results.get((k, f)))] = (k, f)
        for fut in as_completed(list(pending)):
            rows[pending[fut]] = row = fut.result()
            show(row)
    for k, f in beyond:  # recorded earlier by a larger campaign: kept if still for this study
        st, _, out = _replicate(ex, base, auto, k, f)
        if (row := _recorded(ex, st, out, in_results.get((k, f)))) is not None:
            rows[(k, f)] = row
    return [rows[t] for t in tasks + beyond if t in rows]


def t975(df: float) -> float:
    from scipy import stats

    return float(stats.t.ppf(0.975, df)) if df > 0 and math.isfinite(df) else float("nan")


def mean_se(xs: list[float]) -> tuple[float, float]:
    m = statistics.fmean(xs) if xs else float("nan")
    se = statistics.stdev(xs) / math.sqrt(len(xs)) if len(xs) > 1 else float("nan")
    return m, se


def newey_west_lag(n: int) -> int:
    """The usual automatic lag of the Newey-West estimator, floor(4 (n / 100)^(2/9)): 3 at n = 40,
    4 at n = 100-184."""
    return int(4 * (n / 100) ** (2 / 9)) if n > 0 else 0


def serial_mean_se(xs: list[float]) -> dict[str, float]:
    """Mean of a series ordered by replicate, with a standard error that allows for correlation
    between neighbouring replicates.

    Replicate k of the wheel and the testbed starts the wheel k x 10 um higher than replicate 0,
    so neighbours start 0.25 % of a grain radius apart: their trajectories need not decorrelate
    within a run (and a slow trend with the start gap shows up the same way). Positive
    correlation between neighbours makes std / sqrt(N) too small. The Newey-West estimate of the
    long-run variance (autocovariances up to lag L, Bartlett weights 1 - j / (L + 1)) does not.
    ``se`` is the larger of the two: a negative estimate of the correlation, which
    at these N is noise, never narrows an interval. ``r1`` is the lag-1 autocorrelation,
    ``inflation`` = se_newey_west / se_iid."""
    n = len(xs)
    m, se_iid = mean_se(xs)
    if n < 3:
        return {"mean": m, "se": se_iid, "se_iid": se_iid, "se_newey_west": float("nan"), "r1": float("nan"),
                "lag": 0, "inflation": float("nan")}
    d = [x - m for x in xs]

    def gamma(j: int) -> float:
        return sum(d[t] * d[t + j] for t in range(n - j)) / n

    g0 = gamma(0)
    lag = min(newey_west_lag(n), n - 2)
    long_run = g0 + 2 * sum((1 - j / (lag + 1)) * gamma(j) for j in range(1, lag + 1))
    se_nw = math.sqrt(max(long_run, 0.0) * n / (n - 1) / n)
    r1 = gamma(1) / g0 if g0 > 0 else float("nan")
    return {"mean": m, "se": max(se_iid, se_nw), "se_iid": se_iid, "se_newey_west": se_nw, "r1": r1, "lag": lag,
            "inflation": se_nw / se_iid if se_iid > 0 else float("nan")}


def verdict_of(lo: float, hi: float, q: Quantity) -> str:
    """The 95 % interval [lo, hi] of a difference against the quantity's band."""
    bound = max(abs(lo), abs(hi))
    unit = "" if q.absolute else " %"
    show = (lambda x: f"{x:.3f}") if q.absolute else (lambda x: f"{100 * x:.1f}")
    if not math.isfinite(bound):
        return "too few runs"
    if -q.band <= lo and hi <= q.band:
        return f"within {show(q.band)}{unit}"
    if lo > q.band or hi < -q.band:
        return f"moves by more than {show(q.band)}{unit}"
    return f"not resolved: difference within +-{show(bound)}{unit} (95 %)"


def welch(diff: float, se1: float, n1: int, se2: float, n2: int, norm: float) -> tuple[float, float, list[float]]:
    """The SE of a difference of two means (SEs se1, se2 of n1, n2 runs), scaled by ``norm``, its
    Welch-Satterthwaite degrees of freedom and the 95 % Student-t interval around ``diff``."""
    se_d = math.hypot(se1, se2)
    df = se_d**4 / (se1**4 / (n1 - 1) + se2**4 / (n2 - 1)) if n1 > 1 and n2 > 1 and se_d > 0 else float("nan")
    t = t975(df)
    se_diff = se_d / norm
    return se_diff, df, [diff - t * se_diff, diff + t * se_diff]


def compare(rows: list[dict[str, Any]], q: Quantity, f1: float = ENSEMBLE_FACTORS[0],
            f2: float = ENSEMBLE_FACTORS[1], paired_design: bool = False) -> dict[str, Any]:
    """Ensemble means at f1 x dt and f2 x dt (f2 = f1 / 2 by default), their difference with SE,
    95 % interval, verdict: from the unpaired (Welch) interval, or with ``paired_design`` (replicate
    k shares its specimen at both steps) from the paired one.

    Both use only the replicates run at both steps. Replicate k's start gap (or seed) is shared by
    the two steps, and the ensemble means wander with k (bed 22's half step: whole-drive torque
    0.1375 N m over replicates 0-99, 0.1358 over 0-140), so a step whose ensemble was grown
    further would be compared over other start gaps than the step it is compared with. The
    replicates run at one step only are counted in ``n_*_all``."""
    by_rep = {f: {int(r["replicate"]): r[q.key] for r in rows if r["factor"] == f and not r.get("error")
                  and r.get(q.key) is not None} for f in (f1, f2)}
    common = sorted(by_rep[f1].keys() & by_rep[f2].keys())
    # ordered by replicate: neighbours may be correlated (``serial_mean_se``)
    vals = {f: [by_rep[f][k] for k in common] for f in (f1, f2)}
    s1, s2 = serial_mean_se(vals[f1]), serial_mean_se(vals[f2])
    (m1, se1), (m2, se2) = (s1["mean"], s1["se"]), (s2["mean"], s2["se"])
    n1, n2 = len(vals[f1]), len(vals[f2])
    norm = 1.0 if q.absolute else abs(m2)
    diff = (m1 - m2) / norm
    se_diff, df, (lo, hi) = welch(diff, se1, n1, se2, n2, norm)
    # paired correlation of replicate k at both steps (same start gap): near 0 means the step change
    # itself decorrelates the runs, and the paired interval is then no narrower than the unpaired one
    pairs = [(by_rep[f1][k], by_rep[f2][k]) for k in common]
    corr = float(pd.DataFrame(pairs).corr().iloc[0, 1]) if len(pairs) > 2 else float("nan")
    # the paired statistic: replicate k at both steps share a bed and a start gap (or a specimen)
    dpair = [a - b for a, b in pairs]
    sp = serial_mean_se(dpair)
    pm, pse = sp["mean"], sp["se"]
    ptt = t975(len(dpair) - 1) if len(dpair) > 1 else float("nan")
    plo, phi = (pm - ptt * pse) / norm, (pm + ptt * pse) / norm
    paired = {"n": len(dpair), "difference": pm / norm, "difference_se": pse / norm, "ci95": [plo, phi],
              "serial_r1": sp["r1"], "serial_inflation": sp["inflation"], "verdict": verdict_of(plo, phi, q)}
    # the same interval with std / sqrt(N), as before the serial correction: for the record
    se_iid_d, _, ci_iid = welch(diff, s1["se_iid"], n1, s2["se_iid"], n2, norm)
    unpaired_verdict = verdict_of(lo, hi, q)
    return {"quantity": q.key, "label": q.label, "absolute_band": q.absolute, "band": q.band,
            "factors": [f1, f2], "paired": paired,
            "n_dt": n1, "mean_dt": m1, "se_dt": se1, "n_half": n2, "mean_half": m2, "se_half": se2,
            "n_dt_all": len(by_rep[f1]), "n_half_all": len(by_rep[f2]), "replicates": "run at both steps",
            "difference": diff, "difference_se": se_diff, "welch_df": df, "ci95": [lo, hi],
            "bound95": max(abs(lo), abs(hi)),
            "serial": {"r1_dt": s1["r1"], "r1_half": s2["r1"], "lag": [s1["lag"], s2["lag"]],
                       "inflation_dt": s1["inflation"], "inflation_half": s2["inflation"],
                       "difference_se_iid": se_iid_d, "ci95_iid": ci_iid, "verdict_iid": verdict_of(ci_iid[0], ci_iid[1], q)},
            "replicate_std_rel_dt": (statistics.stdev(vals[f1]) / abs(m1)) if n1 > 1 and not q.absolute else None,
            "paired_correlation": corr, "unpaired_verdict": unpaired_verdict, "verdict_from": "paired" if paired_design else "unpaired",
            "verdict": paired["verdict"] if paired_design else unpaired_verdict}


def serial_cell(c: dict[str, Any]) -> str:
    """The serial correction of one comparison, for the table: each step's lag-1 correlation of
    neighbouring replicates and how much wider the Newey-West SE is than std / sqrt(N)."""
    sr = c.get("serial")
    if not sr:
        return "-"
    def one(r1: float, infl: float) -> str:  # a constant series (a grid-sampled height) has neither
        return f"{r1:+.2f}, x{infl:.2f}" if math.isfinite(r1) and math.isfinite(infl) else "constant"

    return (f"{one(sr['r1_dt'], sr['inflation_dt'])}; {one(sr['r1_half'], sr['inflation_half'])}"
            + ("" if sr["verdict_iid"] == c["unpaired_verdict"] else f" (iid: {sr['verdict_iid']})"))


def ensemble_table(ex: Ensemble, comps: list[dict[str, Any]]) -> str:
    a, b = comps[0].get("factors", ENSEMBLE_FACTORS)
    lines = [f"| quantity | {a:g} dt: mean +- SE (n) | {b:g} dt: mean +- SE (n) | difference +- SE | 95 % interval | verdict "
             "| paired difference +- SE (95 %) | neighbours' r1, SE x (dt; dt/2) |",
             "|---|---:|---:|---:|---:|---|---:|---:|"]
    for q, c in zip(ex.quantities, comps):
        def v(x: float, q: Quantity = q) -> str:
            return f"{x * q.scale:{q.fmt}}"

        if q.absolute:
            dd = f"{c['difference']:+.3f} +- {c['difference_se']:.3f}"
            ci = f"[{c['ci95'][0]:+.3f}, {c['ci95'][1]:+.3f}]"
        else:
            dd = f"{100 * c['difference']:+.1f} % +- {100 * c['difference_se']:.1f} %"
            ci = f"[{100 * c['ci95'][0]:+.1f} %, {100 * c['ci95'][1]:+.1f} %]"
        pr = c.get("paired") or {}
        k = 1.0 if q.absolute else 100.0
        pp = (f"{k * pr['difference']:+.3g} +- {k * pr['difference_se']:.2g} ([{k * pr['ci95'][0]:+.3g}, "
              f"{k * pr['ci95'][1]:+.3g}]){'' if q.absolute else ' %'}") if pr.get("n", 0) > 1 else "-"
        how = " (paired)" if c.get("verdict_from") == "paired" else ""
        lines.append(f"| {q.label} | {v(c['mean_dt'])} +- {v(c['se_dt'])} ({c['n_dt']}) | "
                     f"{v(c['mean_half'])} +- {v(c['se_half'])} ({c['n_half']}) | {dd} | {ci} | {c['verdict']}{how} | {pp} | "
                     f"{serial_cell(c)} |")
    return "\n".join(lines)


def pooled_comparison(per_bed: list[dict[str, Any]], q: Quantity) -> dict[str, Any]:
    """One comparison pooled over several beds' ensembles.

    Each bed gives its own difference d_b +- s_b (its verdict's statistic: paired or Welch, already
    relative for a relative band). The fixed-effect mean weights them by 1 / s_b^2; Cochran's Q
    tests whether the beds disagree beyond their errors, and the DerSimonian-Laird between-bed
    variance tau^2 widens the weights to 1 / (s_b^2 + tau^2). The verdict uses the random-effects
    95 % interval (normal), which is the fixed-effect one when the beds agree (tau^2 = 0): a
    step effect that differs from bed to bed is not averaged away."""
    from scipy import stats

    def stat(c: dict[str, Any]) -> tuple[float, float]:
        src = c["paired"] if c.get("verdict_from") == "paired" else c
        return float(src["difference"]), float(src["difference_se"])

    ds, ses = zip(*(stat(c) for c in per_bed))
    w = [1.0 / s**2 for s in ses]
    fe = sum(wi * di for wi, di in zip(w, ds)) / sum(w)
    q_stat = sum(wi * (di - fe) ** 2 for wi, di in zip(w, ds))
    dfq = len(ds) - 1
    tau2 = max(0.0, (q_stat - dfq) / (sum(w) - sum(wi**2 for wi in w) / sum(w))) if dfq > 0 else 0.0
    wr = [1.0 / (s**2 + tau2) for s in ses]
    re = sum(wi * di for wi, di in zip(wr, ds)) / sum(wr)
    re_se = 1.0 / math.sqrt(sum(wr))
    z = float(stats.norm.ppf(0.975))
    lo, hi = re - z * re_se, re + z * re_se
    return {"quantity": q.key, "label": q.label, "absolute_band": q.absolute, "band": q.band,
            "factors": per_bed[0].get("factors"), "per_bed": [{"difference": d, "difference_se": s} for d, s in zip(ds, ses)],
            "fixed_effect": fe, "fixed_effect_se": 1.0 / math.sqrt(sum(w)),
            "cochran_q": q_stat, "heterogeneity_p": float(stats.chi2.sf(q_stat, dfq)) if dfq > 0 else float("nan"),
            "tau": math.sqrt(tau2), "difference": re, "difference_se": re_se, "ci95": [lo, hi],
            "bound95": max(abs(lo), abs(hi)), "verdict": verdict_of(lo, hi, q)}


def pool_beds(data: dict[str, Any], keys: list[str]) -> dict[str, Any]:
    """Every comparison that all of ``keys`` (recorded ensembles of one experiment on different
    beds: ``testbed``, ``testbed_bed22``) hold, pooled over them (``pooled_comparison``)."""
    missing = [k for k in keys if k not in data]
    if missing:
        raise ValueError(f"--pool: no recorded ensemble {', '.join(missing)} (recorded: "
                         f"{', '.join(k for k, v in data.items() if isinstance(v, dict) and 'comparisons' in v)})")
    names = [n for n in ENSEMBLES if all(k == n or k.startswith(n + "_") for k in keys)]
    if not names:
        raise ValueError(f"--pool {','.join(keys)}: not all ensembles of one experiment ({', '.join(ENSEMBLES)})")
    ex = ENSEMBLES[max(names, key=len)]
    pairs = [p for p in data[keys[0]]["comparisons"] if all(p in data[k]["comparisons"] for k in keys[1:])]
    out: dict[str, Any] = {"keys": keys, "experiment": ex.name, "comparisons": {}}
    for pair in pairs:
        by_key = [{c["quantity"]: c for c in data[k]["comparisons"][pair]} for k in keys]
        out["comparisons"][pair] = [pooled_comparison([b[q.key] for b in by_key], q)
                                    for q in ex.quantities if all(q.key in b for b in by_key)]
    return out


def pooled_table(ex_keys: list[str], comps: list[dict[str, Any]]) -> str:
    heads = " | ".join(f"{k}: difference +- SE" for k in ex_keys)
    lines = [f"| quantity | {heads} | pooled +- SE | 95 % interval | beds disagree (p) | verdict |",
             "|---|" + "---:|" * len(ex_keys) + "---:|---:|---:|---|"]
    for c in comps:
        k = 1.0 if c["absolute_band"] else 100.0
        u = "" if c["absolute_band"] else " %"
        f = ".3f" if c["absolute_band"] else ".1f"
        per = " | ".join(f"{k * b['difference']:+{f}} +- {k * b['difference_se']:{f}}{u}" for b in c["per_bed"])
        lines.append(f"| {c['label']} | {per} | {k * c['difference']:+{f}} +- {k * c['difference_se']:{f}}{u} | "
                     f"[{k * c['ci95'][0]:+{f}}, {k * c['ci95'][1]:+{f}}]{u} | {c['heterogeneity_p']:.2g} | {c['verdict']} |")
    return "\n".join(lines)


def report_cell(name: str, result: str, rows: list[dict[str, Any]], mode: str, mach: dict[str, Any],
                factors: list[float]) -> None:
    """Mark a cell's rows against its smallest step, print the table and verdict, save ``result``."""
    mark(rows, ["q5_Pa", "qpeak_Pa", "void_ratio_consolidated"], "sigma3_Pa")
    print(C.table(rows, [("sigma3_Pa", "sigma3 (Pa)", ".0f"), ("factor", "x auto", ""), ("dt_s", "dt (s)", ".3g"),
                         ("q5_Pa", "q at 5 % (Pa)", ".0f"), ("q5_Pa_vs_smallest", "vs smallest", "+.3f"),
                         ("qpeak_Pa", "peak q (Pa)", ".0f"), ("qpeak_Pa_vs_smallest", "vs smallest", "+.3f"),
                         ("void_ratio_consolidated", "e after consolidation", ".4f"),
                         ("void_ratio_consolidated_vs_smallest", "vs smallest", "+.4f"), ("converged", "within 2 %", "")]))
    bad = sorted({r["factor"] for r in rows if not r.get("converged")})
    verdict = {"not_converged_factors": bad, "auto_converged": 1.0 not in bad and 0.5 not in bad}
    print(f"{name}: automatic step {'converged' if verdict['auto_converged'] else 'NOT converged'} "
          f"within {BAND:.0%} (factors outside the band: {bad or 'none'})")
    C.write_results(result, {"mode": mode, "machine": mach, "band": BAND, "factors": factors,
                             name: rows, "verdict": {name: verdict}, "loadavg_at_end": C.loadavg()}, mode)


def main(argv: list[str] | None = None) -> int:
    p = C.mode_from_argv(argv, __doc__.splitlines()[0])
    p.add_argument("--only", choices=("triaxial", *CELL_PROBES, *ENSEMBLES),
                   help="run one experiment; keep the others' recorded results")
    p.add_argument("--resume", action="store_true", help="reuse ensemble runs already recorded for the same study")
    p.add_argument("--budget-s", type=float, default=None, help="per ensemble: start no replicate that would run past this")
    p.add_argument("--checkpoint-s", type=float, default=None,
                   help="ensembles: write the results key at least this often (a long campaign in chunks, each "
                        "resuming the last), so a lost bench/out keeps what ran")
    p.add_argument("--factors", default=",".join(f"{f:g}" for f in ENSEMBLE_FACTORS),
                   help="ensembles: step factors, largest first (default 1,0.5); each is compared with the next, "
                        "and the largest with every other")
    p.add_argument("--max-load", type=float, default=MAX_LOAD,
                   help=f"ensembles: start a run only below this load average (default {MAX_LOAD}; the quantities do not depend on it)")
    p.add_argument("--bed-seed", type=int, default=None,
                   help="ensembles: another bed (bed.seed), with its own run directories and results key")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="ensembles: a study setting to probe (JSON value; repeatable), with its own runs and results key")
    p.add_argument("--recorded-only", action="store_true",
                   help="ensembles: run nothing; report every run recorded for the same study")
    p.add_argument("--pool", default=None, metavar="KEY,KEY[,...]",
                   help="ensembles: run nothing; pool the recorded comparisons of one experiment on several beds "
                        "(results keys, e.g. testbed,testbed_bed22) and write the key <experiment>_pooled")
    p.add_argument("--jobs", type=int, default=1,
                   help="ensembles: runs at a time, one engine rank each (default 1)")
    args = p.parse_args(argv)
    if args.jobs < 1:
        p.error(f"--jobs {args.jobs}: at least 1")
    if args.checkpoint_s is not None and args.checkpoint_s <= 0:
        p.error(f"--checkpoint-s {args.checkpoint_s:g}: positive seconds")
    ens_factors = tuple(float(x) for x in args.factors.split(","))
    if list(ens_factors) != sorted(ens_factors, reverse=True) or min(ens_factors) <= 0:
        p.error(f"--factors {args.factors}: positive factors, largest first")
    mode = "quick" if args.quick else "default"
    factors = FACTORS[mode]
    mach = C.machine()
    print(f"convergence ({mode}) on {C.machine_line(mach)}", flush=True)
    recorded = results_path(mode)
    if args.pool:
        keys = [k.strip() for k in args.pool.split(",") if k.strip()]
        try:
            pooled = pool_beds(json.loads(recorded.read_text()) if recorded.is_file() else {}, keys)
        except ValueError as e:
            p.error(str(e))
        for pair, comps in pooled["comparisons"].items():
            print(f"\n{pooled['experiment']} pooled over {', '.join(keys)}: {pair} x dt", flush=True)
            print(pooled_table(keys, comps), flush=True)
        rec = json.loads(recorded.read_text())  # read just before writing (a campaign may have written)
        rec[f"{pooled['experiment']}_pooled"] = pooled
        C.write_results("convergence_ensemble", rec, mode)
        return 0
    if args.only in (None, "triaxial") and not args.recorded_only:
        print(f"triaxial: factors of the automatic step {factors}", flush=True)
        pressures = [10000.0, 40000.0] if mode == "quick" else [10000.0, 20000.0, 40000.0]
        report_cell("triaxial", "convergence", triaxial_rows(factors, pressures), mode, mach, factors)
    for name, (rig, cell_pressures) in CELL_PROBES.items():
        if not args.recorded_only and (args.only == name or (args.only is None and name == "cylinder")):  # single runs
            print(f"{name}: factors of the automatic step {factors}", flush=True)
            report_cell(name, f"convergence_{name}", triaxial_rows(factors, cell_pressures, rig, name), mode, mach, factors)
    names = [n for n in ENSEMBLES if args.only in (None, n)]
    if not names:
        return 0
    header = {"mode": mode, "machine": mach, "factors": list(ens_factors), "gap_step_um": GAP_STEP_M * 1e6,
              "testbed_window_fraction": TESTBED_WINDOW}
    data: dict[str, Any] = {}
    for name in names:
        ex = ENSEMBLES[name] if args.bed_seed is None else on_bed(ENSEMBLES[name], args.bed_seed)
        if args.set:
            ex = with_settings(ex, args.set)
        n = args.repeats or REPLICATES[mode][name]
        print(f"\n{name}{ex.tag}: ensembles of {n} at {' and '.join(f'{f:g}' for f in ens_factors)} x the automatic step",
              flush=True)
        t0 = time.monotonic()
        deadline = None if args.budget_s is None else t0 + args.budget_s
        resume = args.resume
        while True:  # one chunk, or chunks of --checkpoint-s, each writing the key and resuming the last
            limits = [x for x in (args.checkpoint_s, None if deadline is None else deadline - time.monotonic())
                      if x is not None]
            chunk = min(limits) if limits else None
            rows = ensemble_rows(ex, mode, n, resume, chunk, ens_factors, args.max_load, args.jobs,
                                 args.recorded_only)
            data = _write_key(recorded, name, ex, rows, ens_factors, header, data, bool(args.only), mode, mach, t0)
            done = {(int(r["replicate"]), float(r["factor"])) for r in rows if not r.get("error")}
            complete = all((k, f) in done for k in range(n) for f in ens_factors)
            ran_now = sum(not r.get("resumed") for r in rows)
            if (args.checkpoint_s is None or args.recorded_only or complete or not ran_now
                    or (deadline is not None and time.monotonic() >= deadline)):
                break
            print(f"  {name}{ex.tag}: checkpoint after {time.monotonic() - t0:.0f} s ({len(done)} runs recorded)",
                  flush=True)
            resume = True
    return 0


def _write_key(recorded: Path, name: str, ex: Ensemble, rows: list[dict[str, Any]], ens_factors: tuple[float, ...],
               header: dict[str, Any], data: dict[str, Any], only: bool, mode: str, mach: dict[str, Any],
               t0: float) -> dict[str, Any]:
    """Print the ensemble's comparisons and write its results key (with the record's runs at other
    factors kept); return the results written."""
    # a campaign at some of the factors (``--factors 0.5`` to grow one step's ensemble) keeps the
    # record's runs at the others, so the key still holds every step and its comparisons
    prev = json.loads(recorded.read_text()).get(name + ex.tag, {}) if recorded.is_file() else {}
    kept = [r for r in prev.get("runs", []) if float(r["factor"]) not in ens_factors]
    if kept:
        print(f"  kept from the record: {len(kept)} runs at "
              f"{', '.join(f'{f:g}' for f in sorted({float(r['factor']) for r in kept}, reverse=True))} x dt", flush=True)
    rows = rows + kept
    steps = sorted({float(r["factor"]) for r in rows}, reverse=True)
    by_pair = {}
    # each step against the next, and the largest against every other (1 - 0.25 as well)
    pairs = list(zip(steps, steps[1:]))
    pairs += [(steps[0], f) for f in steps[2:]]
    for f1, f2 in pairs:
        comps = [compare(rows, q, f1, f2, ex.paired) for q in ex.quantities]
        by_pair[f"{f1:g}-{f2:g}"] = comps
        print(ensemble_table(ex, comps), flush=True)
    # read just before writing: another --only campaign may have written its own key meanwhile
    if only and recorded.is_file():
        data = {**json.loads(recorded.read_text()), **{k: v for k, v in data.items() if k not in header}}
    data.update(header)
    data[name + ex.tag] = {"runs": rows, "comparison": next(iter(by_pair.values()), []), "comparisons": by_pair,
                           "campaign_wall_s": time.monotonic() - t0,
                           # the runs' own wall time, whenever they ran (a resumed run keeps its first figure)
                           "engine_wall_s": sum(r.get("wall_s", 0.0) for r in rows),
                           "machine_at_start": mach, "loadavg_at_end": C.loadavg()}
    C.write_results("convergence_ensemble", data, mode)
    return data


if __name__ == "__main__":
    raise SystemExit(main())
