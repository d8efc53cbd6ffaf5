"""Young's modulus against contact overlap and time step (no engine: regomech.study.timestep' formulas).

For the quickstart's grains (r = 4-5 mm, 2900 kg/m3, nu 0.3) at the stresses the shipped studies
meet: the bed floor (0.1 m of soil, 1.7 kPa), under the MER wheel (9.4 kPa), and the triaxial
cell at sigma3 = 10 and 40 kPa. The time step is the automatic one of a 40 kPa cell and of the
wheel dig; cost is steps per simulated second relative to E = 5 MPa. README's "Choosing Young's
modulus" table is this script's output. Run: ``.venv/bin/python bench/stiffness_table.py``
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regomech.analysis import contact  # noqa: E402
from regomech.study.load import study_from_dict  # noqa: E402

MODULI = [5e6, 2e7, 5e7, 2e8, 1e9]
# the cell's mean stress in shear is 5/3 sigma3 (regomech.study.timestep.stress_scale)
STRESSES = {"bed floor 1.7 kPa": 1.7e3, "MER wheel 9.4 kPa": 9.35e3, "cell sigma3 10 kPa": 1e4 * 5 / 3,
            "cell sigma3 40 kPa": 4e4 * 5 / 3}


def study(e: float):
    return study_from_dict({
        "steps": ["fill", "wheel", "triaxial"], "overlap": {"max_ratio": 0.25},
        "grains": {"density_kgm3": 2900.0, "size": {"kind": "discrete", "radii_m": [0.004, 0.005], "mass_fractions": [0.5, 0.5]}},
        "contact": {"youngs_modulus_Pa": e, "poisson_ratio": 0.3},
        "wheel": {"effective_mass_kg": 11.0, "geometry": {"diameter_m": 0.26, "width_m": 0.16}},
        "bed": {"length_m": 0.6, "width_m": 0.3, "fill_height_m": 0.1},
        "triaxial": {"confining_pressures_Pa": [10e3, 40e3]},
    })


def main() -> int:
    head = ["E (Pa)"] + [f"overlap, {k}" for k in STRESSES] + ["dt wheel (s)", "dt cell 40 kPa (s)", "steps vs 5 MPa (wheel, cell)"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    base_w = base_c = None
    for e in MODULI:
        st = study(e)
        dt_w, dt_c = st.dt_s("wheel"), st.dt_s("triaxial")
        base_w, base_c = base_w or dt_w, base_c or dt_c
        cells = [f"{contact.overlap_ratio(s, e, 0.3):.1%}" for s in STRESSES.values()]
        print(f"| {e:.0e} | " + " | ".join(cells) + f" | {dt_w:.2e} | {dt_c:.2e} | {base_w / dt_w:.1f}x, {base_c / dt_c:.1f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
