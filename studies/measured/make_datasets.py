"""Make the synthetic measured datasets shipped in studies/measured/ (regomech.testing.synthetic).

    .venv/bin/python studies/measured/make_datasets.py [--cache DIR] [--only NAME[,NAME]] [--jobs N]

Each dataset is the model (base_wheel.toml or base_triaxial.toml, the same bed seed the loop
uses) with an effect switched on that the sidecar does not declare, plus realistic sampling,
jitter, noise and quantisation. The sidecar (NAME.toml) holds only the declared test conditions,
the noise (except where noted) and the free parameter with its bounds; NAME.truth.json records
what was injected (read by the tests, never by the loop).

Datasets:
  wheel_plain        no effect (friction 0.47); no [noise]: the loop estimates it from the signal
  (the others: grain friction 0.45)
  wheel_rig_torque   apparatus: a rig friction torque of 0.1 N m on the torque channel
  wheel_compaction   a denser bed: poured at friction 0.05 instead of the contact friction
  wheel_cohesion     SJKR cohesion 3e5 J/m3 (1.5e5 is below what this small bed resolves)
  wheel_rolling      rolling friction 0.25 (the same soil as triax_rolling)
  triax_plain        no effect (friction 0.47)
  triax_rolling      rolling friction 0.25 (angular grains)
  triax_cohesion     SJKR cohesion 3e5 J/m3 (the same soil as wheel_cohesion)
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
from regomech.testing.synthetic import synthesize  # noqa: E402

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
WHEEL_NOISE = {"torque_Nm": 0.01, "sinkage_m": 0.0002}
# 0.1 s bins: ~2/3 of a grouser period of this wheel (2 pi / (10 x 4 rad/s)), so a bin averages most of
# the grain-scale torque fluctuation that no two DEM realisations share
WHEEL_COMPARE = {"bin_s": 0.1}
TRIAX_NOISE = {"deviator_stress_Pa": 30.0, "volumetric_strain": 0.0002}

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
    "triax_plain": dict(kind="triaxial", truth={"contact.friction": 0.47}, effects={}, seed=21,
                        description="synthetic triaxial tests, no injected effect"),
    "triax_rolling": dict(kind="triaxial", truth={"contact.friction": 0.45},
                          effects={"rolling_resistance": {"rolling_friction": 0.25}}, seed=22,
                          description="synthetic triaxial tests with an undeclared effect"),
    "triax_cohesion": dict(kind="triaxial", truth={"contact.friction": 0.45},
                           effects={"cohesion": {"energy_density_Jm3": 3.0e5}}, seed=23,
                           description="synthetic triaxial tests with an undeclared effect"),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", type=Path, default=REPO / "runs" / "measured_datasets", help="DEM run cache")
    ap.add_argument("--only", default=None, help="comma-separated dataset names")
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--out", type=Path, default=HERE)
    args = ap.parse_args(argv)
    names = args.only.split(",") if args.only else list(DATASETS)
    ev = Evaluator(args.cache, jobs=args.jobs, log=print)
    bases = {"wheel": read_study_dict(HERE / "base_wheel.toml"), "triaxial": read_study_dict(HERE / "base_triaxial.toml")}
    for name in names:
        spec = dict(DATASETS[name])
        kind = spec.pop("kind")
        t0 = time.monotonic()
        res = synthesize(
            bases[kind], kind, args.out, name,
            conditions=WHEEL_CONDITIONS if kind == "wheel" else TRIAX_CONDITIONS,
            noise=WHEEL_NOISE if kind == "wheel" else TRIAX_NOISE,
            free=FREE, evaluator=ev, compare=WHEEL_COMPARE if kind == "wheel" else None, **spec,
        )
        print(f"{name}: {res['rows']} rows -> {res['sidecar'].name}, {res['csv'].name} ({time.monotonic() - t0:.0f} s)")
    print(f"DEM runs: {ev.counts}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
