"""Which measured convergence check covers each shipped study's automatic step (no engine run).

Issue #11 asks that no default step give an answer that moves more than 2 % when halved, "for
any shipped study". The full-scale studies (the MER wheel in 100 um-scale stand-ins, the
single-wheel testbed) cost hours a run here, so their steps are not run as ensembles; the
ensembles of bench/convergence.py run test-scale stand-ins of each experiment instead. This
script makes that argument checkable: for every study under ``studies/`` (and the loop's base
studies, ``studies/measured/base_*.toml``) and every experiment
it runs, it prints the automatic step's decision (regomech.study.timestep.decide_timestep):
which bound governs, dt / t_R (Rayleigh time) and dt / t_H (Hertz collision time at the
experiment's peak overlap), and the peak overlap; then the stand-in measured for that kind of
experiment, with the same ratios.

An explicit integrator's error in a contact is set by the step relative to the contact's time
scales, so a shipped experiment is **covered** when the stand-in ran at a step at least as coarse
against both: dt / t_R and dt / t_H of the stand-in not below the shipped study's (within 1 %).
"Not covered" rows are the ones the issue's "done when" still needs another argument or run for.
The stand-in is the same experiment kind and contact model only: the fill ensembles for every
fill, the wheel dig for the dig and the time-scaling arm, the test-scale testbed for the testbed,
and the triaxial rig and cylinder for every cell. Stand-ins sit on the formula's corners
(0.15 t_R = 0.05 t_H for the dig, 0.25 t_R = 0.05 t_H for the fill, reached by gravity), the
coarsest step the package accepts for their kind (regomech.study.timestep.CONVERGED_FRACTIONS);
the last table says which stand-in covers each experiment's accepted limit.

Run: ``.venv/bin/python bench/step_coverage.py`` (writes results/step_coverage.json).
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import convergence as cv  # noqa: E402

from regomech.study.sweep import load_sweep  # noqa: E402
from regomech.study.models import Study  # noqa: E402
from regomech.study.timestep import CONVERGED_FRACTIONS, decide_timestep, study_experiments  # noqa: E402

#: experiment kind of each experiment a study runs (the time-scaling arm is the dig's deck)
KIND = {"fill": "fill", "wheel": "wheel", "time_scaling": "wheel", "testbed": "testbed", "triaxial": "triaxial"}
#: how close a shipped ratio may come above the stand-in's and still count as covered
TOLERANCE = 1.01


@dataclass(frozen=True)
class StandIn:
    """One measured convergence check: the ensemble (bench/convergence.py ENSEMBLES name) with
    its ``--set`` settings, and the results key that holds its comparisons. ``kind`` is also the
    experiment whose step it halves."""

    kind: str
    label: str
    ensemble: str
    settings: tuple[str, ...]
    key: str

    def study(self) -> Study:
        ex = cv.ENSEMBLES[self.ensemble]
        return (cv.with_settings(ex, list(self.settings)) if self.settings else ex).base("default")


STAND_INS = (
    StandIn("fill", "quickstart bed (fill ensemble)", "fill", (), "fill"),
    StandIn("fill", "quickstart bed at 38 m/s2: 0.15 t_R = 0.05 t_H (fill ensemble)", "fill", ("gravity=38",),
            "fill_set-gravity38"),
    StandIn("fill", "quickstart bed at 1.78 m/s2, rayleigh_fraction 0.25: 0.25 t_R = 0.05 t_H (fill ensemble)", "fill",
            ("timestep.rayleigh_fraction=0.25", "gravity=1.78"), "fill_set-rayleigh_fraction0.25-gravity1.78"),
    StandIn("fill", "the same, rolling resistance off (fill ensemble)", "fill",
            ("timestep.rayleigh_fraction=0.25", "contact.rolling_friction=0", 'contact.rolling_model="off"', "gravity=1.78"),
            "fill_set-rayleigh_fraction0.25-rolling_friction0-rolling_modeloff-gravity1.78"),
    StandIn("wheel", "quickstart dig (wheel ensemble)", "wheel", (), "wheel"),
    StandIn("wheel", "quickstart dig at 3.07 m/s2: 0.15 t_R = 0.05 t_H (wheel ensemble)", "wheel",
            ("gravity=3.07",), "wheel_set-gravity3.07"),
    StandIn("testbed", "test-scale testbed, beds 21 + 22 pooled", "testbed", (), "testbed_pooled"),
    StandIn("triaxial", "soft rig 10-40 kPa (paired ensemble)", "rig_ensemble", (), "rig_ensemble"),
    StandIn("triaxial", "shipped cylinder (paired ensemble)", "cylinder_ensemble", (), "cylinder_ensemble"),
    # the loop's base studies as they ship: their own steps, halved
    StandIn("wheel", "the loop's base wheel dig (base_wheel ensemble)", "base_wheel", (), "base_wheel"),
    StandIn("testbed", "the loop's base testbed (base_testbed ensemble)", "base_testbed", (), "base_testbed"),
    StandIn("triaxial", "the loop's base cell, 2-6 kPa (base_triaxial paired ensemble)", "base_triaxial", (),
            "base_triaxial"),
)


def evidence(si: StandIn, ensembles: dict[str, Any]) -> tuple[str, bool]:
    """What the stand-in's record says about halving its automatic step (1 x against 0.5 x), and
    whether every quantity it records is within the band."""
    rec = ensembles.get(si.key)
    if not rec:
        return "not recorded yet", False
    comps = rec["comparisons"].get("1-0.5", [])
    within = [c for c in comps if c["verdict"].startswith("within")]
    n = min((c.get("n_dt", 0) for c in comps), default=0)
    rest = [f"{c['label']}: {c['verdict']}" for c in comps if not c["verdict"].startswith("within")]
    head = f"{len(within)} of {len(comps)} quantities within" + (f" (N = {n})" if n else "")
    return head + ("; " + "; ".join(rest) if rest else ""), bool(comps) and len(within) == len(comps)


def recorded_step(rec: dict[str, Any] | None) -> float | None:
    """The step the stand-in's 1 x runs were recorded at (None: no runs under its key, as for a
    pooled key): the evidence is for that step, whatever the package's automatic step is now."""
    steps = {r["dt_s"] for r in (rec or {}).get("runs", []) if r.get("factor") == 1.0 and r.get("error") is None}
    if len(steps) > 1:
        raise ValueError(f"runs recorded at {len(steps)} different 1 x steps: {sorted(steps)}")
    return steps.pop() if steps else None


def stand_in_ratios(ensembles: dict[str, Any]) -> list[tuple[StandIn, dict[str, Any]]]:
    """Each stand-in's step as recorded (else as the package decides it now), against its times."""
    return [(si, ratios(si.study(), si.kind, recorded_step(ensembles.get(si.key)))) for si in STAND_INS]


def contact_model(st: Study) -> str:
    """What the step's adequacy depends on besides the two times: grain shapes, rolling model,
    cohesion (a stand-in covers only studies with the same)."""
    shapes = sorted({g.shape.kind for g in st.layer_grains()})
    rolling = sorted({c.rolling_model for c in st.layer_contacts()})
    cohesive = any(c.cohesion_energy_density_Jm3 > 0 for c in st.layer_contacts())
    return f"{'/'.join(shapes)}, rolling {'/'.join(rolling)}{', SJKR cohesion' if cohesive else ''}"


def ratios(st: Study, experiment: str, dt_s: float | None = None) -> dict[str, Any]:
    """The step (the automatic one, or ``dt_s`` when given: a stand-in's recorded step) against
    the experiment's Rayleigh and Hertz collision times."""
    d = decide_timestep(st, experiment)
    dt = d.dt_s if dt_s is None else dt_s
    governs = d.governs if abs(dt - d.dt_s) <= 1e-9 * d.dt_s else f"recorded (automatic now {d.dt_s:.3g} s, {d.governs})"
    return {"dt_s": dt, "governs": governs, "dt_over_rayleigh": dt / d.rayleigh_time_s,
            "dt_over_collision": dt / d.collision_time_s, "peak_overlap_ratio": d.peak_overlap_ratio,
            "stress_peak_Pa": d.stress_peak_Pa, "contact_model": contact_model(st)}


def shipped_studies() -> list[Path]:
    """Every study a user runs as shipped: studies/*.toml and the loop's base studies
    (studies/measured/base_*.toml; the rest of studies/measured are datasets and loop specs)."""
    return sorted(C.STUDIES.glob("*.toml")) + sorted((C.STUDIES / "measured").glob("base_*.toml"))


def covering(measured: list[tuple[StandIn, dict[str, Any]]], kind: str, model: str | None, r_ratio: float,
             h_ratio: float) -> list[str]:
    """The stand-ins of ``kind`` (and contact ``model``, unless None) that ran at a step at least
    as coarse as (r_ratio t_R, h_ratio t_H) against both times."""
    return [si.label for si, m in measured if si.kind == kind and (model is None or m["contact_model"] == model)
            and m["dt_over_rayleigh"] * TOLERANCE >= r_ratio and m["dt_over_collision"] * TOLERANCE >= h_ratio]


def coverage(measured: list[tuple[StandIn, dict[str, Any]]], converged: dict[str, bool]) -> list[dict[str, Any]]:
    out = []
    for path in shipped_studies():
        plan = load_sweep(path)  # a sweep's every case (gravity and friction change the stresses)
        seen: set[tuple[str, float, float]] = set()
        for case in plan.cases:
            for exp in study_experiments(case.study):
                r = ratios(case.study, exp)
                # cases that differ only in what the step does not see (friction) are listed once
                seen_key = (exp, round(r["dt_over_rayleigh"], 4), round(r["dt_over_collision"], 4))
                if seen_key in seen:
                    continue
                seen.add(seen_key)
                cover = covering(measured, KIND[exp], r["contact_model"], r["dt_over_rayleigh"], r["dt_over_collision"])
                params = ", ".join(f"{k}={v}" for k, v in case.params.items())
                label = str(path.relative_to(C.STUDIES)) + (f" ({params})" if params else "")
                out.append({"study": label, "experiment": exp, **r, "covered_by": cover,
                            "covered_by_converged": [c for c in cover if converged.get(c)]})
    return out


def main() -> int:
    ens_path = C.RESULTS / "convergence_ensemble.json"
    ensembles = json.loads(ens_path.read_text()) if ens_path.is_file() else {}
    measured = stand_in_ratios(ensembles)
    found = {si.label: evidence(si, ensembles) for si, _ in measured}
    rows = coverage(measured, {label: ok for label, (_, ok) in found.items()})
    print("Measured stand-ins (halving the automatic step, bench/convergence.py):")
    print("| stand-in | experiment | grains and contact | dt (s) | governs | dt / t_R | dt / t_H | peak overlap | record |")
    print("|---|---|---|---:|---|---:|---:|---:|---|")
    stands = []
    for si, m in measured:
        ev, ok = found[si.label]
        stands.append({"label": si.label, "kind": si.kind, "results_key": si.key, "settings": list(si.settings), **m,
                       "evidence": ev, "all_within": ok})
        print(f"| {si.label} | {si.kind} | {m['contact_model']} | {m['dt_s']:.3g} | {m['governs']} | {m['dt_over_rayleigh']:.3f} | "
              f"{m['dt_over_collision']:.4f} | {100 * m['peak_overlap_ratio']:.1f} % | {ev} |")
    print("\nShipped studies (covered: a stand-in of the same kind and contact model ran at a step at least as coarse "
          "against both times; (open): that stand-in has a quantity not yet within its band):")
    print("| study | experiment | grains and contact | dt (s) | governs | dt / t_R | dt / t_H | peak overlap | covered by |")
    print("|---|---|---|---:|---|---:|---:|---:|---|")
    for r in rows:
        print(f"| {r['study']} | {r['experiment']} | {r['contact_model']} | {r['dt_s']:.3g} | {r['governs']} | "
              f"{r['dt_over_rayleigh']:.3f} | {r['dt_over_collision']:.4f} | {100 * r['peak_overlap_ratio']:.1f} % | "
              f"{'; '.join(c + ('' if c in r['covered_by_converged'] else ' (open)') for c in r['covered_by']) or '**not covered**'} |")
    done = [r for r in rows if r["covered_by_converged"]]
    print(f"\n{len(done)} of {len(rows)} shipped (study, experiment) steps are covered by a stand-in whose every "
          f"quantity is within its band; open: "
          f"{', '.join(sorted({r['experiment'] for r in rows if not r['covered_by_converged']})) or 'none'}")
    # the refusal limits: the coarsest step the package accepts without timestep.allow_unconverged
    print("\nAccepted limits (regomech.study.timestep.CONVERGED_FRACTIONS: automatic steps are held at them, a coarser "
          "explicit step is refused, unless the study opts in), against the stand-ins at least as coarse:")
    print("| experiment | contacts | accepted up to | stand-ins at least as coarse, same contact class |")
    print("|---|---|---|---|")
    limits = []
    for exp, by_class in CONVERGED_FRACTIONS.items():
        for cls, (conv_r, conv_h) in by_class.items():
            same = [(si, m) for si, m in measured if ("rolling off" in m["contact_model"]) == (cls == "no_rolling")]
            cover = covering(same, KIND[exp], None, conv_r, conv_h)
            ok = [c for c in cover if found[c][1]]
            limits.append({"experiment": exp, "contact_class": cls, "rayleigh_fraction": conv_r,
                           "collision_fraction": conv_h, "covered_by": cover, "covered_by_converged": ok})
            print(f"| {exp} | {cls.replace('_', ' ')} | min({conv_r:g} t_R, {conv_h:g} t_H) | "
                  f"{'; '.join(c + ('' if c in ok else ' (open)') for c in cover) or '**none**'} |")
    C.write_results("step_coverage", {"tolerance": TOLERANCE, "stand_ins": stands, "rows": rows,
                                      "accepted_limits": limits}, "default")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
