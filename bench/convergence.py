"""Is each experiment's automatic time step converged? Quantities of interest against the step.

The automatic step (regomech.study.timestep: the smaller of 0.15 Rayleigh times and 0.05 Hertz
collision times at the experiment's peak overlap) is run at factors x {1.4, 1, 0.5, 0.25} (the
1.4x probe is above the default, to show the margin; explicit steps are set on a validated study
with ``model_copy``, so probes above the caps still run). Differences are against the smallest step.

- triaxial: the soft-grain rig of issue #11 (3-4 mm spheres, E = 5 MPa, Hertz-Mindlin, friction
  0.5, no rolling resistance, 720 grains), sigma3 = 10, 20 and 40 kPa: q at 5 % axial strain,
  peak q (to 6 %), void ratio after consolidation;
- wheel: the quickstart wheel (10 cm, 1.5 kg on the 947 mm arm, 3 rad/s, 0.8 s dig) on one
  common bed: mean dig torque, final sinkage; plus two replicates at the automatic step with the
  wheel started 10 and 20 um higher, whose spread is the chaotic scatter.

"converged" means within 2 % of the smallest step (the issue's band); a factor whose run and
every smaller one pass is safe. Run: ``.venv/bin/python bench/convergence.py [--quick]``
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import pandas as pd  # noqa: E402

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


def triaxial_rows(factors: list[float], pressures: list[float]) -> list[dict[str, Any]]:
    base = C.study({**RIG, "triaxial": {**RIG["triaxial"], "confining_pressures_Pa": pressures}})
    auto = base.dt_s("triaxial")
    rows = []
    for f in factors:
        st = at_step(base, f * auto)
        out = C.OUT / "convergence" / f"triaxial_{f:g}"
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
            rows.append({"experiment": "triaxial", "factor": f, "dt_s": f * auto, "sigma3_Pa": float(s3),
                         "q5_Pa": float(g.loc[i5, "deviator_stress_Pa"]), "qpeak_Pa": float(g["deviator_stress_Pa"].max()),
                         "void_ratio_consolidated": float(g["void_ratio"].iloc[0]), "error": err})
    return rows


#: start-gap perturbations (m) of the replicates at the automatic step: any perturbation changes
#: a granular run, so their spread is the chaotic scatter a step effect must be told from
GAP_REPLICATES = (1e-5, 2e-5)


def wheel_rows(factors: list[float], mode: str) -> list[dict[str, Any]]:
    d = C.read_study_dict(C.STUDIES / "quickstart.toml")
    d["engine"] = {"ranks": 1}
    d["steps"] = ["fill", "wheel"]
    d["wheel"] = {**d["wheel"], "settle_s": 0.3, "dig_s": 0.3 if mode == "quick" else 0.8, "render": False}
    base = C.study(d)
    bed_dir = C.ensure_bed(base, ranks=1, engine=C.make_engine(1, rusage=False))
    auto = base.dt_s("wheel")
    runs = [(f, 0.0) for f in factors] + [(1.0, g) for g in (GAP_REPLICATES if mode != "quick" else GAP_REPLICATES[:1])]
    rows = []
    for f, gap in runs:
        st = at_step(base, f * auto)
        if gap:
            st = st.model_copy(update={"wheel": st.wheel.model_copy(update={"start_gap_m": st.wheel.start_gap_m + gap})})
        out = C.OUT / "convergence" / (f"wheel_{f:g}" + (f"_gap{gap * 1e6:g}um" if gap else ""))
        err = None
        try:
            s = wheel_step.run(st, out, C.make_engine(1, rusage=False), None, bed_dir)
        except EngineError as e:
            err, s = str(e).splitlines()[0], {}
        rows.append({"experiment": "wheel", "factor": f, "replicate_gap_um": gap * 1e6, "dt_s": f * auto,
                     "torque_Nm": s.get("steady_torque_mean_Nm"), "final_sinkage_m": s.get("final_sinkage_m"),
                     "mean_overlap": (s.get("overlap") or {}).get("mean_overlap_ratio"), "error": err})
    return rows


def chaos_scatter(rows: list[dict[str, Any]], key: str) -> float:
    """Largest relative difference between the automatic-step run and its perturbed replicates."""
    ref = next(r for r in rows if r["factor"] == 1.0 and not r.get("replicate_gap_um"))
    reps = [r for r in rows if r.get("replicate_gap_um") and r.get(key) is not None]
    if ref.get(key) is None or not reps:
        return float("nan")
    return max(abs(rel(r[key], ref[key])) for r in reps)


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


def testbed_rows(factors: list[float], mode: str) -> list[dict[str, Any]]:
    from regomech.experiments import testbed as tb_step

    base = C.study(TESTBED)
    bed_dir = C.ensure_bed(base, ranks=1, engine=C.make_engine(1, rusage=False))
    auto = base.dt_s("testbed")
    runs = [(f, 0.0) for f in factors] + [(1.0, g) for g in (GAP_REPLICATES if mode != "quick" else GAP_REPLICATES[:1])]
    rows = []
    for f, gap in runs:
        st = at_step(base, f * auto)
        if gap:
            st = st.model_copy(update={"testbed": st.testbed.model_copy(update={"start_gap_m": st.testbed.start_gap_m + gap})})
        out = C.OUT / "convergence" / (f"testbed_{f:g}" + (f"_gap{gap * 1e6:g}um" if gap else ""))
        err = None
        try:
            summ = tb_step.run(st, out, C.make_engine(1, rusage=False), None, bed_dir)
        except EngineError as e:
            err, summ = str(e).splitlines()[0], {}
        ch = (summ.get("channels") or {})
        rows.append({"experiment": "testbed", "factor": f, "replicate_gap_um": gap * 1e6, "dt_s": f * auto,
                     "drawbar_pull_N": (ch.get("drawbar_pull_N") or {}).get("mean"),
                     "torque_Nm": (ch.get("torque_Nm") or {}).get("mean"),
                     "sinkage_m": (ch.get("sinkage_m") or {}).get("mean"), "steady": summ.get("steady"), "error": err})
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


def main(argv: list[str] | None = None) -> int:
    p = C.mode_from_argv(argv, __doc__.splitlines()[0])
    p.add_argument("--only", choices=("triaxial", "wheel", "testbed"), help="run one experiment; keep the others' recorded rows")
    args = p.parse_args(argv)
    mode = "quick" if args.quick else "default"
    factors = FACTORS[mode]
    mach = C.machine()
    print(f"convergence ({mode}) on {C.machine_line(mach)}; factors of the automatic step {factors}", flush=True)
    pressures = [10000.0, 40000.0] if mode == "quick" else [10000.0, 20000.0, 40000.0]
    recorded = C.RESULTS / f"convergence{'_quick' if mode == 'quick' else ''}.json"
    old = json.loads(recorded.read_text()) if args.only and recorded.is_file() else {}
    tri = old.get("triaxial", []) if args.only in ("wheel", "testbed") else triaxial_rows(factors, pressures)
    mark(tri, ["q5_Pa", "qpeak_Pa", "void_ratio_consolidated"], "sigma3_Pa")
    print(C.table(tri, [("sigma3_Pa", "sigma3 (Pa)", ".0f"), ("factor", "x auto", ""), ("dt_s", "dt (s)", ".3g"),
                        ("q5_Pa", "q at 5 % (Pa)", ".0f"), ("q5_Pa_vs_smallest", "vs smallest", "+.3f"),
                        ("qpeak_Pa", "peak q (Pa)", ".0f"), ("qpeak_Pa_vs_smallest", "vs smallest", "+.3f"),
                        ("void_ratio_consolidated", "e after consolidation", ".4f"),
                        ("void_ratio_consolidated_vs_smallest", "vs smallest", "+.4f"), ("converged", "within 2 %", "")]))
    wh = old.get("wheel", []) if args.only in ("triaxial", "testbed") else wheel_rows(factors, mode)
    steps_only = [r for r in wh if not r.get("replicate_gap_um")]
    mark(steps_only, ["torque_Nm", "final_sinkage_m"], None)
    scatter = {k: chaos_scatter(wh, k) for k in ("torque_Nm", "final_sinkage_m")}
    print(C.table(wh, [("factor", "x auto", ""), ("replicate_gap_um", "start gap + (um)", ".0f"),
                       ("dt_s", "dt (s)", ".3g"), ("torque_Nm", "dig torque (N m)", ".4f"),
                       ("torque_Nm_vs_smallest", "vs smallest", "+.3f"), ("final_sinkage_m", "final sinkage (m)", ".4f"),
                       ("final_sinkage_m_vs_smallest", "vs smallest", "+.3f"), ("mean_overlap", "mean overlap / r", ".4f"),
                       ("converged", "within 2 %", "")]))
    print(f"wheel chaotic scatter (start gap +{', +'.join(f'{g * 1e6:g}' for g in GAP_REPLICATES)} um at the "
          f"automatic step): torque {scatter['torque_Nm']:.1%}, sinkage {scatter['final_sinkage_m']:.1%}")
    tbr = old.get("testbed", []) if args.only in ("triaxial", "wheel") else testbed_rows(factors, mode)
    tb_steps = [r for r in tbr if not r.get("replicate_gap_um")]
    mark(tb_steps, ["drawbar_pull_N", "torque_Nm", "sinkage_m"], None)
    tb_scatter = {k: chaos_scatter(tbr, k) for k in ("drawbar_pull_N", "torque_Nm", "sinkage_m")} if tbr else {}
    if tbr:
        print(C.table(tbr, [("factor", "x auto", ""), ("replicate_gap_um", "start gap + (um)", ".0f"), ("dt_s", "dt (s)", ".3g"),
                            ("drawbar_pull_N", "DP (N)", ".3f"), ("drawbar_pull_N_vs_smallest", "vs smallest", "+.3f"),
                            ("torque_Nm", "torque (N m)", ".4f"), ("torque_Nm_vs_smallest", "vs smallest", "+.3f"),
                            ("sinkage_m", "sinkage (m)", ".4f"), ("sinkage_m_vs_smallest", "vs smallest", "+.3f"),
                            ("steady", "steady", "")]))
        print("testbed chaotic scatter: " + ", ".join(f"{k} {v:.1%}" for k, v in tb_scatter.items()))
    verdict = {}
    for name, rows in (("triaxial", tri), ("wheel", steps_only), ("testbed", tb_steps)):
        if not rows:
            continue
        bad = sorted({r["factor"] for r in rows if not r.get("converged")})
        verdict[name] = {"not_converged_factors": bad, "auto_converged": 1.0 not in bad and 0.5 not in bad}
        print(f"{name}: automatic step {'converged' if verdict[name]['auto_converged'] else 'NOT converged'} "
              f"within {BAND:.0%} (factors outside the band: {bad or 'none'})")
    verdict["wheel"]["chaotic_scatter"] = scatter
    if "testbed" in verdict:
        verdict["testbed"]["chaotic_scatter"] = tb_scatter
    C.write_results("convergence", {"mode": mode, "machine": mach, "band": BAND, "factors": factors,
                                    "triaxial": tri, "wheel": wh, "testbed": tbr, "verdict": verdict, "loadavg_at_end": C.loadavg()}, mode)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
