"""Make the synthetic measured datasets shipped in studies/measured/ (regomech.testing.synthetic).

    .venv/bin/python studies/measured/make_datasets.py [--cache DIR] [--only NAME[,NAME]] [--jobs N]

Each dataset is the model's soil with an effect switched on that the sidecar does not declare,
plus realistic sampling, jitter, relative noise and quantisation. The sidecar (NAME.toml) holds
only the declared test conditions, the noise (except where noted) and the free parameter with its
bounds; NAME.truth.json records what was injected (read by the tests, never by the loop).

No inverse crime (issue #15 item 9). The loop's model is base_wheel.toml / base_triaxial.toml at
bed seed 21 (and its model-noise replicate at 22). No dataset is made from either:

- another bed seed: each dataset has its own (DATA_SEED below, 7001 + i), which in regomech
  also re-draws every insertion seed (the pour's distribution, insertion and template seeds are
  all primes derived from bed.seed, regomech.experiments.materials.seed_primes): another pour of
  the grains, another packing under the wheel, another triaxial specimen;
- another grain realisation: the same size law as declared, but not identical. The sidecar
  declares what a sieve analysis gives (radii 4 and 5 mm, half the mass each); the grains poured
  are each of those classes split in two, r (1 -+ 6 %), a quarter of the mass each (DATA_SIZES).
  Every class keeps its mass and its mass-weighted mean radius (so the declared law is a fair
  description of the soil: the bulk mass-mean radius is 4.5 mm in both), but the data's bed
  holds four sizes where the model's holds two: the model can never be exactly the soil.

Both are recorded in NAME.truth.json (model_bed_seed, data_bed_seed, realisation), and
regomech.testing.synthetic refuses a realisation at the model's seed or its replicate's.

Noise is relative where a sensor's is (a load cell's or torque sensor's error scales with its
reading): torque 5 % on top of 5 mN m, sinkage 1 % on top of 0.1 mm, deviator stress 0.5 % on top
of 15 Pa; the volumetric strain, near zero at the start of shear, keeps an absolute 2e-4.

Datasets:
  wheel_plain        no effect (friction 0.47); no [noise]: the loop estimates it from the signal
  (the others: grain friction 0.45 unless said)
  wheel_rig_torque   apparatus: a rig friction torque of 0.1 N m on the torque channel
  wheel_compaction   a denser bed: poured at friction 0.05 instead of the contact friction
  wheel_cohesion     SJKR cohesion 3e5 J/m3 (1.5e5 is below what this small bed resolves)
  wheel_rolling      rolling friction 0.25 (the same soil as triax_rolling)
  wheel_crust        a cohesive crust: the top 2 cm of the 5 cm bed with SJKR cohesion 3e5 J/m3
                     within it only (catalogue effect crust: bed.layers + bed.pair_cohesion)
  triax_plain        no effect (friction 0.47)
  triax_rolling      rolling friction 0.25 (angular grains)
  triax_cohesion     SJKR cohesion 3e5 J/m3 (the same soil as wheel_cohesion)
  pair_wheel,        the two-measurement case: one soil (friction 0.40, SJKR cohesion 2.5e5 J/m3)
  pair_triax         tested in the wheel dig and the triaxial cell; each sidecar names its base
                     study (study = ...), so `regomech loop --measured pair_wheel.toml --measured
                     pair_triax.toml` runs without --study. On the wheel alone lower friction with
                     cohesion and higher friction without trade off (torque and sinkage move the same
                     way); the two confining pressures of the triaxial separate a pressure-independent
                     strength (cohesion) from a pressure-proportional one (friction): only the pair
                     pins both.
  wheel_compaction_density
                     wheel_compaction's data with the bed's bulk density measured beside it, as a
                     laboratory weighs its prepared bin ([states] bed_bulk_density_kgm3, sd 1 %; DERIVED)
  slip_plain         a slip curve from the single-wheel testbed (base_testbed.toml, a tiny bed),
                     no injected effect (friction 0.47): a few (slip) points, steady means with
                     their standard errors and relative noise

Wall times of the last regeneration are in README.md (studies/measured section).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
sys.path.insert(0, str(REPO))

from regomech.study.load import read_study_dict  # noqa: E402
from regomech.calibration.evaluator import Evaluator  # noqa: E402
from regomech.testing.synthetic import synthesize, synthesize_slip_curve  # noqa: E402

# The grain friction is free, within the range a tilt or shear test of the grains would give.
FREE = {"contact.friction": [0.3, 0.7]}
GRAINS = {"density_kgm3": 2600.0, "size": {"kind": "discrete", "radii_m": [0.004, 0.005], "mass_fractions": [0.5, 0.5]}}
WHEEL_CONDITIONS = {
    "gravity": 9.81,
    "grains": GRAINS,
    "bed": {"length_m": 0.24, "width_m": 0.08, "fill_height_m": 0.05},  # the soil bin (the DEM domain height is the base's)
    "wheel": {
        "arm_length_m": 0.947, "effective_mass_kg": 0.6, "spin_rate_rads": 4.0, "arm_damping_Nsm": 5.0,
        "settle_s": 0.15, "start_gap_m": 0.002,
        "geometry": {"diameter_m": 0.08, "width_m": 0.04, "grouser_count": 10, "grouser_height_m": 0.005,
                     "grouser_thickness_m": 0.003, "mesh_size_m": 0.006},
    },
}
TRIAX_CONDITIONS = {
    "grains": GRAINS,
    "triaxial": {"confining_pressures_Pa": [2000.0, 6000.0], "sample_width_m": 0.085, "height_to_width": 1.0,
                 "axial_strain_rate_per_s": 0.5, "consolidation_s": 0.15},
}
WHEEL_NOISE = {"torque_Nm": {"absolute": 0.005, "relative": "5%"}, "sinkage_m": {"absolute": 0.0001, "relative": "1%"}}
# 0.1 s bins: ~2/3 of a grouser period of this wheel (2 pi / (10 x 4 rad/s)), so a bin averages most of
# the grain-scale torque fluctuation that no two DEM realisations share
WHEEL_COMPARE = {"bin_s": 0.1}
TRIAX_NOISE = {"deviator_stress_Pa": {"absolute": 15.0, "relative": "0.5%"}, "volumetric_strain": 0.0002}

SLIP_CONDITIONS = {
    "gravity": 9.81,
    "grains": GRAINS,
    "bed": {"length_m": 0.24, "width_m": 0.10, "fill_height_m": 0.04},  # the testbed's soil bin
    "testbed": {
        "normal_load_N": 6.0, "carriage_speed_ms": 0.1, "travel_m": 0.08, "slip_radius": "rim",
        "geometry": {"diameter_m": 0.08, "width_m": 0.04, "grouser_count": 10, "grouser_height_m": 0.005,
                     "grouser_thickness_m": 0.003, "mesh_size_m": 0.006},
    },
}
SLIP_NOISE = {"drawbar_pull_N": {"absolute": 0.05, "relative": "5%"}, "torque_Nm": {"absolute": 0.005, "relative": "5%"},
              "sinkage_m": {"absolute": 0.0002, "relative": "2%"}}
SLIP_POINTS = [(0.0, 0.0), (0.2, 0.0), (0.4, 0.0), (0.6, 0.0)]  # (slip, slip angle deg): a small curve

# the grain realisation of the data (not declared): each declared size class split in two, r (1 -+ 6 %),
# a quarter of the mass each; same mass per class and same mass-weighted mean radius as declared
SIZE_SPLIT = 0.06
DATA_SIZES = {"kind": "discrete",
              "radii_m": [round(r * (1 + s), 7) for r in GRAINS["size"]["radii_m"] for s in (-SIZE_SPLIT, SIZE_SPLIT)],
              "mass_fractions": [f / 2 for f in GRAINS["size"]["mass_fractions"] for _ in (0, 1)]}
DATA_SEED0 = 7001  # dataset i (in DATASETS order) is poured at bed seed DATA_SEED0 + i

DATASETS = {
    "wheel_plain": dict(kind="wheel", truth={"contact.friction": 0.47}, effects={}, declare_noise=False, seed=11,
                        description="synthetic wheel dig, no injected effect (noise not declared)"),
    "wheel_rig_torque": dict(kind="wheel", truth={"contact.friction": 0.45},
                             effects={"rig_friction_torque": {"T_rig_Nm": 0.1}}, seed=12,
                             description="synthetic wheel dig with an undeclared effect"),
    "wheel_compaction": dict(kind="wheel", truth={"contact.friction": 0.45},
                             effects={"bed_compaction": {"pour_friction": 0.05}}, seed=13,
                             description="synthetic wheel dig with an undeclared effect"),
    "wheel_cohesion": dict(kind="wheel", truth={"contact.friction": 0.45},
                           effects={"cohesion": {"energy_density_Jm3": 3.0e5}}, seed=14,
                           description="synthetic wheel dig with an undeclared effect"),
    "wheel_rolling": dict(kind="wheel", truth={"contact.friction": 0.45},
                          effects={"rolling_resistance": {"rolling_friction": 0.25}}, seed=15,
                          description="synthetic wheel dig with an undeclared effect"),
    "wheel_crust": dict(kind="wheel", truth={"contact.friction": 0.45},
                        effects={"crust": {"thickness_m": 0.02, "cohesion_energy_density_Jm3": 3.0e5}}, seed=16,
                        description="synthetic wheel dig with an undeclared effect"),
    "triax_plain": dict(kind="triaxial", truth={"contact.friction": 0.47}, effects={}, seed=21,
                        description="synthetic triaxial tests, no injected effect"),
    "triax_rolling": dict(kind="triaxial", truth={"contact.friction": 0.45},
                          effects={"rolling_resistance": {"rolling_friction": 0.25}}, seed=22,
                          description="synthetic triaxial tests with an undeclared effect"),
    "triax_cohesion": dict(kind="triaxial", truth={"contact.friction": 0.45},
                           effects={"cohesion": {"energy_density_Jm3": 3.0e5}}, seed=23,
                           description="synthetic triaxial tests with an undeclared effect"),
    "pair_wheel": dict(kind="wheel", truth={"contact.friction": 0.40},
                       effects={"cohesion": {"energy_density_Jm3": 2.5e5}}, seed=31, study="base_wheel.toml",
                       description="synthetic wheel dig of the soil of pair_triax, with an undeclared effect"),
    "pair_triax": dict(kind="triaxial", truth={"contact.friction": 0.40},
                       effects={"cohesion": {"energy_density_Jm3": 2.5e5}}, seed=32, study="base_triaxial.toml",
                       description="synthetic triaxial tests of the soil of pair_wheel, with an undeclared effect"),
    "slip_plain": dict(kind="slip_curve", truth={"contact.friction": 0.47}, effects={}, seed=41, study="base_testbed.toml",
                       description="synthetic testbed slip curve, no injected effect"),
}


#: datasets made from another's data with a datum a laboratory measures beside the test: the prepared
#: bed's bulk density (its value from the run that made the data, rounded to 1 kg/m3), with its sd
#: (1 %: a bin weighed and measured). No DEM run: the sidecar and the truth are written from the source's.
DERIVED = {"wheel_compaction_density": ("wheel_compaction", {"bed_bulk_density_kgm3": "1%"})}


def write_derived(name: str, out: Path) -> tuple[Path, Path]:
    """``NAME.toml`` (the source's sidecar, its data file, plus ``[states]``) and ``NAME.truth.json``."""
    import json

    source, states = DERIVED[name]
    truth = json.loads((out / f"{source}.truth.json").read_text())
    lines = []
    for line in (out / f"{source}.toml").read_text().splitlines():
        if line.startswith("# Synthetic"):
            line = (f"# Synthetic wheel measurement '{name}' (studies/measured/make_datasets.py DERIVED): the data of "
                    f"'{source}' with the bed's bulk density measured")
        elif line.startswith("name = "):
            line = f'name = "{name}"'
        lines.append(line)
    lines += ["", "[states]"]
    values = {"bed_bulk_density_kgm3": round(float(truth["bed"]["bulk_density_kgm3"]))}
    lines += [f'{k} = {{ value = {float(values[k])!r}, sd = "{sd}" }}' for k, sd in states.items()]
    side = out / f"{name}.toml"
    side.write_text("\n".join(lines) + "\n")
    tpath = out / f"{name}.truth.json"
    tpath.write_text(json.dumps({**truth, "name": name, "derived_from": source, "states": values}, indent=2) + "\n")
    return side, tpath


def realisation(name: str) -> dict:
    """The generator-only soil realisation of dataset ``name``: its own bed seed, the split sizes."""
    return {"bed": {"seed": DATA_SEED0 + list(DATASETS).index(name)}, "grains": {"size": DATA_SIZES}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", type=Path, default=REPO / "runs" / "measured_datasets", help="DEM run cache")
    ap.add_argument("--only", default=None, help="comma-separated dataset names")
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--out", type=Path, default=HERE)
    args = ap.parse_args(argv)
    names = args.only.split(",") if args.only else [*DATASETS, *DERIVED]
    names += [d for d, (src, _) in DERIVED.items() if src in names and d not in names]  # a source's derived follow it
    ev = Evaluator(args.cache, jobs=args.jobs, log=print)
    bases = {"wheel": read_study_dict(HERE / "base_wheel.toml"), "triaxial": read_study_dict(HERE / "base_triaxial.toml"),
             "slip_curve": read_study_dict(HERE / "base_testbed.toml")}
    for name in names:
        if name in DERIVED:
            side, _ = write_derived(name, args.out)
            print(f"{name}: from {DERIVED[name][0]} -> {side.name}", flush=True)
            continue
        spec = dict(DATASETS[name])
        kind = spec.pop("kind")
        t0 = time.monotonic()
        if kind == "slip_curve":
            res = synthesize_slip_curve(bases[kind], args.out, name, conditions=SLIP_CONDITIONS, noise=SLIP_NOISE,
                                        points=SLIP_POINTS, free=FREE, evaluator=ev, realisation=realisation(name), **spec)
            print(f"{name}: {res['rows']} points -> {res['sidecar'].name}, {res['csv'].name} "
                  f"({time.monotonic() - t0:.0f} s)", flush=True)
            continue
        res = synthesize(
            bases[kind], kind, args.out, name,
            conditions=WHEEL_CONDITIONS if kind == "wheel" else TRIAX_CONDITIONS,
            noise=WHEEL_NOISE if kind == "wheel" else TRIAX_NOISE,
            free=FREE, evaluator=ev, compare=WHEEL_COMPARE if kind == "wheel" else None,
            realisation=realisation(name), **spec,
        )
        print(f"{name}: {res['rows']} rows -> {res['sidecar'].name}, {res['csv'].name} ({time.monotonic() - t0:.0f} s)",
              flush=True)
    print(f"DEM runs: {ev.counts}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
