"""Is the automatic time step (``timestep.rayleigh_fraction`` x the Rayleigh time, default 0.15,
refused above 0.25) stable, and as large as it can safely be?

Since issue #11 the automatic step is also bounded by 0.05 Hertz collision times at the
experiment's peak overlap (regomech.study.timestep), which for the quickstart wheel is 0.125 Rayleigh
times: here the collision fraction is set to its cap (0.07, about 0.17 Rayleigh times for this
wheel), so the fractions above that coincide. bench/convergence.py probes the automatic step
itself, per experiment; this script is kept for the Rayleigh-fraction history (session 1).

For each fraction the quickstart study (4 and 5 mm spheres, E = 5 MPa, epsd2; 0.30 x 0.10 x
0.05 m bed; 10 cm wheel of 1.5 kg on the 947 mm arm) is

1. filled at that step: kinetic energy when settled (vs the settling threshold), settling time,
   dangerous neighbour builds, largest grain-grain / grain-wall overlap in the final dump,
   bulk density (central-region grid sampling, regomech.experiments.fill);
2. dug with the wheel at that step on one common bed (filled at the smallest fraction, so the
   bed is identical and only the wheel's step differs): static phase (no spin) vertical force
   vs m g over its last half (force balance of the arm), then a spinning phase: mean torque
   and sinkage at the end, max overlap in the final dump, dangerous builds.

Differences are reported against the smallest fraction. Chaotic scatter (any perturbation
changes a granular run) is measured at the default fraction by a second fill with another
seed and a second dig with the wheel started 10 um higher; differences below about that
scatter are not step effects. ``--full`` also digs each fraction on its own bed.

Run: ``.venv/bin/python bench/timestep.py [--quick|--full]``
"""
from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from regomech.engine.liggghts import Engine  # noqa: E402
from regomech.io import read_dump, read_log  # noqa: E402

# up to the package's cap (MAX_RAYLEIGH_FRACTION = 0.25): a 0.3 probe, run when the cap was
# 0.3, is what lowered it (bench/README.md, bench/results/timestep.json)
FRACTIONS = {"quick": [0.1, 0.15, 0.25], "default": [0.05, 0.1, 0.15, 0.2, 0.25],
             "full": [0.05, 0.1, 0.15, 0.2, 0.25]}
DEFAULT_FRACTION = 0.15


class LenientEngine(Engine):
    """Keeps runs with dangerous builds (they are what this bench counts) instead of failing."""

    def run(self, deck, **kw):  # type: ignore[override]
        kw["allow_patterns"] = tuple(kw.get("allow_patterns", ())) + (r"Dangerous builds = [1-9]",)
        return super().run(deck, **kw)


def engine(ranks: int = 1) -> LenientEngine:
    e = C.make_engine(ranks, rusage=False)
    return LenientEngine(executable=e.executable, ranks=ranks, walltime_s=e.walltime_s)


def study_dict(frac: float, seed: int | None = None, wheel: dict[str, Any] | None = None,
               mode: str = "default") -> dict[str, Any]:
    d = C.read_study_dict(C.STUDIES / "quickstart.toml")
    d["name"] = f"timestep_{frac:g}".replace(".", "p") + (f"_s{seed}" if seed else "")
    # probes above the converged limits on purpose (that is what this bench measures): opted in
    d["timestep"] = {"mode": "auto", "rayleigh_fraction": frac, "collision_fraction": 0.07, "allow_unconverged": True}
    d["engine"] = {"ranks": 1}
    if seed:
        d["bed"] = {**d["bed"], "seed": seed}
    dig = {"quick": 0.2, "default": 0.3, "full": 0.4}[mode]
    settle = {"quick": 0.25, "default": 0.4, "full": 0.5}[mode]
    d["wheel"] = {**d["wheel"], "settle_s": settle, "dig_s": dig, "render": False, "output_every_s": 0.0025,
                  **(wheel or {})}
    return d


def overlaps(dump: Path, box: Any, soil_types: int = 1) -> dict[str, float]:
    df = read_dump(dump)
    df = df[(df["step"] == df["step"].max()) & (df["type"] <= soil_types)]
    xyz = df[["x_m", "y_m", "z_m"]].to_numpy()
    r = df["radius_m"].to_numpy()
    tree = cKDTree(xyz)
    pairs = tree.query_pairs(2.0 * float(r.max()), output_type="ndarray")
    d = np.linalg.norm(xyz[pairs[:, 0]] - xyz[pairs[:, 1]], axis=1)
    ov = r[pairs[:, 0]] + r[pairs[:, 1]] - d
    rel = ov / np.minimum(r[pairs[:, 0]], r[pairs[:, 1]])
    contact = rel > 0
    walls = np.concatenate([r - xyz[:, 2], r - (xyz[:, 0] - box.xlo), r - (box.xhi - xyz[:, 0]),
                            r - (xyz[:, 1] - box.ylo), r - (box.yhi - xyz[:, 1])]) / np.tile(r, 5)
    return {"max_overlap_rel": float(rel.max()) if len(rel) else 0.0,
            "mean_overlap_rel": float(rel[contact].mean()) if contact.any() else 0.0,
            "p99_overlap_rel": float(np.quantile(rel[contact], 0.99)) if contact.any() else 0.0,
            "max_wall_overlap_rel": float(max(walls.max(), 0.0)),
            "contacts_per_grain": float(2 * contact.sum() / len(r))}


def dangerous(log: Path) -> tuple[int, int]:
    lg = read_log(log)
    return sum(x or 0 for x in lg.dangerous_builds), sum(x or 0 for x in lg.neighbor_builds)


def settle_chunks(screen: Path) -> int:
    return sum(1 for ln in screen.read_text(errors="replace").splitlines() if ln.startswith("SETTLE "))


def fill_record(frac: float, seed: int | None, mode: str) -> dict[str, Any]:
    from regomech.experiments.decks import bed_box
    from regomech.experiments.fill import load_bed

    d = study_dict(frac, seed, mode=mode)
    st = C.study(d)
    bed_dir = C.ensure_bed(st, ranks=1, engine=engine(1))
    bed = load_bed(bed_dir)
    dang, builds = dangerous(bed_dir / "log.liggghts")
    rec = {"fraction": frac, "seed": st.bed.seed, "dt_s": st.dt_s("fill"), "n_grains": bed["n_grains"],
           "ke_J": bed["kinetic_energy_J"], "ke_threshold_J": bed["settle_threshold_J"], "settled": bed["settled"],
           "ke_over_threshold": bed["kinetic_energy_J"] / bed["settle_threshold_J"],
           "settle_chunks": settle_chunks(bed_dir / "screen.txt"), "bulk_density_kgm3": bed["bulk_density_kgm3"],
           "surface_m": bed["surface_height_m"], "dangerous_builds": dang, "neighbor_builds": builds,
           "fill_wall_s": bed.get("wall_s"), "bed_dir": str(bed_dir)}
    rec.update({f"bed_{k}": v for k, v in overlaps(bed_dir / "bed_final.dump", bed_box(st)).items()})
    return rec


def wheel_record(frac: float, bed_dir: Path, tag: str, mode: str, wheel: dict[str, Any] | None = None) -> dict[str, Any]:
    from regomech.experiments import wheel as wheel_step
    from regomech.experiments.decks import bed_box
    from regomech.errors import EngineError

    d = study_dict(frac, wheel=wheel, mode=mode)
    st = C.study(d)
    out = C.OUT / "timestep" / tag
    try:
        summ = wheel_step.run(st, out, engine(1), None, bed_dir)
        err = None
    except EngineError as e:  # e.g. lost grains: keep what was measured
        summ, err = {}, str(e).splitlines()[0]
    run_dir = out / "wheel"
    rec: dict[str, Any] = {"fraction": frac, "tag": tag, "dt_s": st.dt_s("wheel"), "error": err}
    if (run_dir / "timeseries.csv").is_file():
        ts = pd.read_csv(run_dir / "timeseries.csv")
        settle = ts[ts["phase"] == "settle"]
        late = settle[settle["time_s"] >= settle["time_s"].iloc[0] + 0.5 * (settle["time_s"].iloc[-1] - settle["time_s"].iloc[0])]
        mg = st.wheel.effective_mass_kg * st.gravity_ms2
        dig = ts[ts["phase"] == "dig"]
        end = dig[dig["time_s"] >= dig["time_s"].iloc[-1] - 0.25 * (dig["time_s"].iloc[-1] - dig["time_s"].iloc[0])]
        # moment balance about the pivot over the same window: soil + weight = 0 at rest
        lx = (late["centre_x_m"] - late["pivot_x_m"]).to_numpy()
        lz = (late["centre_z_m"] - plan_pivot_z(st, run_dir)).to_numpy()
        m_soil = late["soil_torque_y_Nm"].to_numpy() + lz * late["force_x_N"].to_numpy() - lx * late["force_z_N"].to_numpy()
        m_w = mg * lx
        rec.update({
            "static_moment_residual": float(np.mean(m_soil + m_w) / (mg * st.wheel.arm_length_m)),
            "static_Fz_over_mg": float(late["force_z_N"].mean() / mg),
            "static_Fz_std_over_mg": float(late["force_z_N"].std() / mg),
            "static_sinkage_m": float(settle["sinkage_m"].iloc[-1]),
            "final_sinkage_m": float(ts["sinkage_m"].iloc[-1]),
            "torque_end_mean_Nm": float(end["torque_Nm"].mean()),
            "torque_dig_mean_Nm": float(dig["torque_Nm"].mean()),
            "arm_radius_max_rel_error": float(np.abs(ts["arm_radius_m"] / st.wheel.arm_length_m - 1).max()),
        })
    if (run_dir / "log.liggghts").is_file():
        rec["dangerous_builds"], rec["neighbor_builds"] = dangerous(run_dir / "log.liggghts")
        lg = read_log(run_dir / "log.liggghts")
        rec["loop_s"] = sum(x or 0 for x in lg.loop_time_s)
    if (run_dir / wheel_step.DUMP_NAME).is_file():
        rec.update({f"dig_{k}": v for k, v in overlaps(run_dir / wheel_step.DUMP_NAME, bed_box(st)).items()})
    rec["lost_grains"] = summ.get("lost_grains")
    return rec


def plan_pivot_z(st: Any, run_dir: Path) -> float:
    """Pivot height of the rendered deck (``variable pz equal ...``)."""
    for ln in (run_dir / "wheel.in").read_text().splitlines():
        if ln.startswith("variable pz "):
            return float(ln.split()[-1])
    raise RuntimeError("no pivot height in the deck")


def rel(a: float, b: float) -> float:
    return (a - b) / b if b else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = C.mode_from_argv(argv, __doc__.splitlines()[0])
    args = p.parse_args(argv)
    mode = "quick" if args.quick else "full" if args.full else "default"
    fracs = FRACTIONS[mode]
    mach = C.machine()
    st0 = C.study(study_dict(fracs[0]))
    print(f"timestep ({mode}) on {C.machine_line(mach)}; Rayleigh time {st0.rayleigh_time_s():.4g} s; "
          f"fractions {fracs}", flush=True)
    fills = [fill_record(f, None, mode) for f in fracs]
    rep_fill = fill_record(DEFAULT_FRACTION, 7331, mode) if mode != "quick" else None
    ref = fills[0]
    for r in fills:
        r["density_vs_smallest"] = rel(r["bulk_density_kgm3"], ref["bulk_density_kgm3"])
    print()
    print(C.table(fills + ([{**rep_fill, "fraction": f"{DEFAULT_FRACTION} (seed 7331)",
                             "density_vs_smallest": rel(rep_fill["bulk_density_kgm3"], ref["bulk_density_kgm3"])}]
                           if rep_fill else []),
                  [("fraction", "fraction", ""), ("dt_s", "dt (s)", ".3g"), ("n_grains", "grains", "d"),
                   ("settle_chunks", "settle chunks (0.05 s)", "d"), ("ke_over_threshold", "KE / threshold", ".3f"),
                   ("dangerous_builds", "dangerous builds", "d"), ("bed_max_overlap_rel", "max overlap / r", ".4f"),
                   ("bed_p99_overlap_rel", "p99 overlap / r", ".4f"), ("bed_max_wall_overlap_rel", "max wall overlap / r", ".4f"),
                   ("bulk_density_kgm3", "bulk density", ".1f"), ("density_vs_smallest", "vs smallest", "+.4f")]))
    # wheel digs on the common bed (the smallest fraction's)
    common = Path(ref["bed_dir"])
    digs = [wheel_record(f, common, f"common_{f:g}", mode) for f in fracs]
    noise = wheel_record(DEFAULT_FRACTION, common, f"common_{DEFAULT_FRACTION:g}_gap", mode,
                         wheel={"start_gap_m": 0.00201}) if mode != "quick" else None
    base = digs[0]
    for r in digs + ([noise] if noise else []):
        for k in ("final_sinkage_m", "torque_end_mean_Nm", "torque_dig_mean_Nm", "static_sinkage_m"):
            if k in r and k in base:
                r[f"{k}_vs_smallest"] = rel(r[k], base[k])
    print()
    cols = [("fraction", "fraction", ""), ("dt_s", "dt (s)", ".3g"), ("static_Fz_over_mg", "static Fz / mg", ".4f"),
            ("static_moment_residual", "net moment / (m g L)", "+.4f"),
            ("static_sinkage_m", "static sinkage (m)", ".4f"), ("final_sinkage_m", "final sinkage (m)", ".4f"),
            ("final_sinkage_m_vs_smallest", "vs smallest", "+.3f"), ("torque_dig_mean_Nm", "mean dig torque (N m)", ".4f"),
            ("torque_dig_mean_Nm_vs_smallest", "vs smallest", "+.3f"), ("dangerous_builds", "dangerous builds", "d"),
            ("dig_p99_overlap_rel", "p99 overlap / r", ".4f"), ("dig_max_overlap_rel", "max overlap / r", ".4f"),
            ("lost_grains", "lost", "")]
    print(C.table(digs + ([{**noise, "fraction": f"{DEFAULT_FRACTION} (gap +10 um)"}] if noise else []), cols))
    own = []
    if mode == "full":
        own = [wheel_record(r["fraction"], Path(r["bed_dir"]), f"own_{r['fraction']:g}", mode) for r in fills]
        b0 = own[0]
        for r in own:
            for k in ("final_sinkage_m", "torque_dig_mean_Nm"):
                if k in r and k in b0:
                    r[f"{k}_vs_smallest"] = rel(r[k], b0[k])
        print("\nwheel on each fraction's own bed:")
        print(C.table(own, cols))
    # ---- verdict per fraction
    have_default = DEFAULT_FRACTION in fracs
    dig_default = digs[fracs.index(DEFAULT_FRACTION)] if have_default else {}
    sc_sink = (abs(noise.get("final_sinkage_m_vs_smallest", 0) - dig_default.get("final_sinkage_m_vs_smallest", 0))
               if noise and have_default else float("nan"))
    sc_torque = (abs(noise.get("torque_dig_mean_Nm_vs_smallest", 0) - dig_default.get("torque_dig_mean_Nm_vs_smallest", 0))
                 if noise and have_default else float("nan"))
    sc_rho = (abs(rel(rep_fill["bulk_density_kgm3"], fills[fracs.index(DEFAULT_FRACTION)]["bulk_density_kgm3"]))
              if rep_fill and have_default else float("nan"))
    tol = {"density": max(0.01, 2 * (sc_rho if math.isfinite(sc_rho) else 0)),
           "sinkage": max(0.10, 2 * (sc_sink if math.isfinite(sc_sink) else 0)),
           "torque": max(0.10, 2 * (sc_torque if math.isfinite(sc_torque) else 0)),
           "static_Fz_vs_smallest": 0.02, "p99_overlap_growth": 1.5}
    verdict = []
    for fr, fd in zip(fills, digs):
        reasons = []
        if fr["dangerous_builds"] or fd.get("dangerous_builds"):
            reasons.append("dangerous builds")
        if not fr["settled"]:
            reasons.append("bed did not settle within settle_max_s")
        if fr["bed_p99_overlap_rel"] > tol["p99_overlap_growth"] * ref["bed_p99_overlap_rel"]:
            reasons.append("bed overlap grew")
        if fd.get("dig_p99_overlap_rel") and base.get("dig_p99_overlap_rel") and \
                fd["dig_p99_overlap_rel"] > tol["p99_overlap_growth"] * base["dig_p99_overlap_rel"]:
            reasons.append("dig overlap grew")
        if abs(fr["density_vs_smallest"]) > tol["density"]:
            reasons.append("bulk density moved")
        if "static_Fz_over_mg" in fd and "static_Fz_over_mg" in base and \
                abs(fd["static_Fz_over_mg"] / base["static_Fz_over_mg"] - 1) > tol["static_Fz_vs_smallest"]:
            reasons.append("static vertical force moved")
        if abs(fd.get("static_sinkage_m_vs_smallest", 0)) > tol["sinkage"]:
            reasons.append("static sinkage moved")
        if abs(fd.get("final_sinkage_m_vs_smallest", 0)) > tol["sinkage"]:
            reasons.append("sinkage moved")
        if abs(fd.get("torque_dig_mean_Nm_vs_smallest", 0)) > tol["torque"]:
            reasons.append("torque moved")
        if fd.get("error"):
            reasons.append("dig failed: " + fd["error"])
        verdict.append({"fraction": fr["fraction"], "ok": not reasons, "reasons": reasons})
    ok = [v["fraction"] for v in verdict if v["ok"]]
    # largest fraction such that it and every smaller tested fraction pass
    largest = None
    for v in verdict:
        if not v["ok"]:
            break
        largest = v["fraction"]
    print("\nverdict vs the smallest step (tolerances: density %.3f, sinkage %.3f, torque %.3f, static Fz %.3f, "
          "p99 overlap growth x%.1f):" % (tol["density"], tol["sinkage"], tol["torque"], tol["static_Fz_vs_smallest"],
                                          tol["p99_overlap_growth"]))
    for v in verdict:
        print(f"  {v['fraction']:>5}: {'ok' if v['ok'] else 'NOT ok: ' + ', '.join(v['reasons'])}")
    rec_text = (f"largest fraction passing every check (with all smaller ones): {largest}; "
                f"default {DEFAULT_FRACTION} {'passes' if DEFAULT_FRACTION in ok else 'FAILS'}")
    print(rec_text)
    res = {"mode": mode, "machine": mach, "rayleigh_time_s": st0.rayleigh_time_s(), "fractions": fracs,
           "fills": fills, "fill_seed_replicate": rep_fill, "digs_common_bed": digs, "dig_gap_replicate": noise,
           "digs_own_bed": own, "scatter": {"density": sc_rho, "sinkage": sc_sink, "torque": sc_torque},
           "tolerances": tol, "verdict": verdict, "largest_passing": largest, "recommendation": rec_text,
           "loadavg_at_end": C.loadavg()}
    C.write_results("timestep", res, mode)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
