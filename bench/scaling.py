"""Wall time per simulated second and peak memory of the settled-bed + wheel deck vs grain count.

Beds of the quickstart grains (4 and 5 mm spheres, epsd2 rolling resistance) and the
quickstart wheel (10 cm, 12 grousers) are filled at several sizes: depth 0.05 m, footprint
L = 2 W scaled to the grain count. On each bed the package's wheel deck runs a short settle
(untimed) and a timed dig segment; the figure is loop time / simulated time of that segment
(wall seconds per simulated second) and the engine's peak RSS (``ru_maxrss`` of each rank via
``os.wait4``). The bare bed (restart + walls + gravity, no wheel) is measured alongside.
Exponents are log-log least-squares fits over the sizes.

Run: ``.venv/bin/python bench/scaling.py [--quick|--full]``
"""
from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import numpy as np  # noqa: E402

DEPTH_M = 0.05
SIZES = {"quick": [2000, 4000, 8000], "default": [2000, 5000, 10000, 20000],
         "full": [2000, 5000, 10000, 20000, 50000, 100000]}


def bed_dict(n_target: int) -> dict[str, Any]:
    from regomech.experiments.fill import POUR_SOLID_FRACTION, _grain_count

    d = C.read_study_dict(C.STUDIES / "quickstart.toml")
    st = C.study(d)
    g = st.grains
    per_m3 = _grain_count(g, POUR_SOLID_FRACTION["sphere"] * g.density_kgm3)  # grains per m3 of bed
    area = n_target / (per_m3 * DEPTH_M)
    w = math.sqrt(area / 2.0)
    length, width = 2.0 * w, w
    # the quickstart wheel needs L > 0.152 m and W > 0.07 m
    length, width = max(length, 0.16), max(width, 0.08)
    d["name"] = f"scaling_{n_target}"
    d["bed"] = {**d["bed"], "length_m": round(length, 4), "width_m": round(width, 4), "fill_height_m": DEPTH_M,
                "box_height_m": 0.2, "settle_max_s": 2.0}
    d["engine"] = {"ranks": 1}
    return d


def fit(x: list[float], y: list[float]) -> dict[str, float]:
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    if len(lx) < 2:
        return {"exponent": float("nan"), "prefactor": float("nan"), "r2": float("nan")}
    a, b = np.polyfit(lx, ly, 1)
    pred = a * lx + b
    ss = float(((ly - pred) ** 2).sum())
    st = float(((ly - ly.mean()) ** 2).sum())
    return {"exponent": float(a), "prefactor": float(math.exp(b)), "r2": 1.0 - ss / st if st else float("nan")}


def main(argv: list[str] | None = None) -> int:
    p = C.mode_from_argv(argv, __doc__.splitlines()[0])
    p.add_argument("--sizes", default=None, help="comma-separated target grain counts")
    p.add_argument("--fill-ranks", type=int, default=2, help="ranks used to fill the beds (not timed)")
    args = p.parse_args(argv)
    mode = "quick" if args.quick else "full" if args.full else "default"
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else SIZES[mode]
    repeats = args.repeats or {"quick": 1, "default": 2, "full": 2}[mode]
    n_dig = {"quick": 300, "default": 600, "full": 1000}[mode]
    warm = 200
    mach = C.machine()
    print(f"scaling ({mode}) on {C.machine_line(mach)}; sizes {sizes}", flush=True)
    beds = {}
    for n in sizes:
        d = bed_dict(n)
        beds[n] = (d, C.ensure_bed(C.study(d), ranks=args.fill_ranks))
    dt = C.study(bed_dict(sizes[0])).dt_s("wheel")
    cases = [f"{kind} {n}" for n in sizes for kind in ("wheel", "bare")]
    root = C.OUT / "scaling"

    def one(case: str, r: int) -> dict[str, Any]:
        kind, n_s = case.split()
        d, bed_dir = beds[int(n_s)]
        run_dir = root / f"{kind}_{n_s}"
        deck, _ = C.wheel_deck(d, bed_dir, run_dir, 1, warm, n_dig, {"wheel": {"start_gap_m": 0.0005}})
        if kind == "bare":
            deck.write_text(C.bare_from_wheel(deck.read_text(), n_dig, warm=100))
        rec = C.run_deck(deck, 1, timed_steps=n_dig, n_particles=C.bed_grains(bed_dir))
        rec["wall_per_sim_s"] = rec["loop_s"] / (n_dig * dt)
        seg = rec.get("segment_cpu_s")
        rec["cpu_per_sim_s"] = seg / (n_dig * dt) if seg else None
        return rec

    runs = C.interleave(cases, repeats, one)
    rows = []
    for n in sizes:
        g = C.bed_grains(beds[n][1])
        w, b = runs[f"wheel {n}"], runs[f"bare {n}"]
        rows.append({
            "target": n, "grains": g,
            "bed_m": f"{beds[n][0]['bed']['length_m']:.3g} x {beds[n][0]['bed']['width_m']:.3g}",
            "wall_per_sim": C.stats(r.get("wall_per_sim_s") for r in w)["median"],
            "bare_per_sim": C.stats(r.get("wall_per_sim_s") for r in b)["median"],
            "cpu_per_sim": C.stats(r.get("cpu_per_sim_s") for r in w)["median"],
            "cpu_bare_per_sim": C.stats(r.get("cpu_per_sim_s") for r in b)["median"],
            "cpu_ratio": C.paired_ratios(runs, f"wheel {n}", f"bare {n}", key="segment_cpu_s")["median"],
            "us": C.stats(r.get("us_per_particle_step") for r in w)["median"],
            "ratio": C.paired_ratios(runs, f"wheel {n}", f"bare {n}", key="loop_s")["median"],
            "rss": max(r.get("maxrss_MiB") or 0 for r in w), "rss_bare": max(r.get("maxrss_MiB") or 0 for r in b),
            "kB_per_grain": 1024 * max(r.get("maxrss_MiB") or 0 for r in w) / g,
        })
    grains = [r["grains"] for r in rows]
    fits = {"wall_per_sim_s (wheel deck)": fit(grains, [r["wall_per_sim"] for r in rows]),
            "wall_per_sim_s (bare bed)": fit(grains, [r["bare_per_sim"] for r in rows]),
            "cpu_per_sim_s (wheel deck)": fit(grains, [r["cpu_per_sim"] for r in rows]),
            "cpu_per_sim_s (bare bed)": fit(grains, [r["cpu_bare_per_sim"] for r in rows]),
            "peak_rss_MiB (wheel deck)": fit(grains, [r["rss"] for r in rows])}
    big = [r for r in rows if r["grains"] >= 5000]
    if len(big) >= 2:
        fits["wall_per_sim_s (wheel deck, >= 5k grains)"] = fit([r["grains"] for r in big], [r["wall_per_sim"] for r in big])
        fits["cpu_per_sim_s (wheel deck, >= 5k grains)"] = fit([r["grains"] for r in big], [r["cpu_per_sim"] for r in big])
    print()
    print(C.table(rows, [("grains", "grains", "d"), ("bed_m", "bed L x W (m)", ""),
                         ("wall_per_sim", "wall s / sim s (wheel)", ".1f"), ("bare_per_sim", "wall s / sim s (bare)", ".1f"),
                         ("cpu_per_sim", "CPU s / sim s (wheel)", ".1f"), ("cpu_bare_per_sim", "CPU s / sim s (bare)", ".1f"),
                         ("ratio", "wheel / bare (wall)", ".2f"), ("cpu_ratio", "wheel / bare (CPU)", ".2f"),
                         ("us", "us/particle/step (wheel)", ".3f"),
                         ("rss", "peak RSS MiB (wheel)", ".0f"), ("rss_bare", "peak RSS MiB (bare)", ".0f"),
                         ("kB_per_grain", "kB / grain", ".2f")]))
    print()
    for k, f in fits.items():
        print(f"  {k}: exponent {f['exponent']:.3f} (R^2 {f['r2']:.4f})")
    res = {"mode": mode, "machine": mach, "dt_s": dt, "timed_steps": n_dig, "warmup_steps": warm, "repeats": repeats,
           "depth_m": DEPTH_M, "rows": rows, "fits": fits, "runs": runs, "loadavg_at_end": C.loadavg()}
    C.write_results("scaling", res, mode)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
