"""MPI speed-up of the reference wheel dig on 2 ranks against 1, and the decomposition choice.

The deck is the reference study's (studies/mer_wheel_jsc1a.toml) as the package renders it,
on the study's own fill (runs/mer_wheel_jsc1a/fill, about 29k grains) when present, else on a
reduced bed of the same grains filled here (said so in the output). A short settle segment
(untimed) is followed by a timed dig segment. Cases, interleaved and repeated:

- ``deck 1 rank``;
- ``deck 2 ranks auto``: the ``processors`` grid regomech chooses from the box shape
  (``regomech.experiments.materials.processor_grid``);
- ``deck 2 ranks other``: the other two-rank grid (``2 1 1`` <-> ``1 2 1``);
- ``bare 1 rank`` / ``bare 2 ranks auto``: the bare bed (restart, walls, gravity, nve only),
  the engine's own scaling limit for the same grains.

Speed-up = loop time on 1 rank / loop time on 2 ranks, per round (target >= 1.8).
Run: ``.venv/bin/python bench/mpi.py [--quick|--full]``
"""
from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

from regomech.experiments.decks import bed_box  # noqa: E402
from regomech.experiments.materials import processor_grid  # noqa: E402

TARGET = 1.8


def set_grid(text: str, grid: tuple[int, int, int]) -> str:
    new, n = re.subn(r"(?m)^processors\s+\d+\s+\d+\s+\d+", "processors   %d %d %d" % grid, text)
    if n != 1:
        raise ValueError("no processors line")
    return new


def main(argv: list[str] | None = None) -> int:
    p = C.mode_from_argv(argv, __doc__.splitlines()[0])
    args = p.parse_args(argv)
    mode = "quick" if args.quick else "full" if args.full else "default"
    mach = C.machine()
    print(f"mpi ({mode}) on {C.machine_line(mach)}", flush=True)
    found = C.reference_bed_if_present() if mode != "quick" else None
    if found is not None:
        base, bed_dir = found
        bed_desc = "reference fill runs/mer_wheel_jsc1a/fill"
    else:
        if mode == "quick":
            base = C.reduced_reference(0.34, 0.20, 0.06, "overhead_bed")
            bed_desc = "quick mode: reduced bed 0.34 x 0.20 x 0.06 m of the reference grains"
        else:
            base = C.reduced_reference(0.50, 0.26, 0.06, "mpi_bed")
            bed_desc = ("reference fill absent: a 0.50 x 0.26 x 0.06 m bed of the reference grains "
                        "(same footprint, 60 % of the depth, uncalibrated)")
        bed_dir = C.ensure_bed(C.study(base), ranks=2)
    st = C.study(base)
    n_grains = C.bed_grains(bed_dir)
    box = bed_box(st)
    auto = processor_grid(2, box.xhi - box.xlo, box.yhi - box.ylo)
    other = (auto[1], auto[0], 1)
    n = {"quick": 400, "default": 2000, "full": 4000}[mode]
    warm = {"quick": 200, "default": 400, "full": 600}[mode]
    repeats = args.repeats or {"quick": 2, "default": 3, "full": 3}[mode]
    print(f"bed: {bed_desc}; {n_grains} grains; box {box.xhi - box.xlo:.3g} x {box.yhi - box.ylo:.3g} m; "
          f"auto grid {auto}, other {other}; {warm} settle + {n} timed dig steps; {repeats} repeats", flush=True)
    cases = {
        "deck 1 rank": (1, None, False),
        "deck 2 ranks auto": (2, auto, False),
        "deck 2 ranks other": (2, other, False),
        "bare 1 rank": (1, None, True),
        "bare 2 ranks auto": (2, auto, True),
    }
    root = C.OUT / "mpi"

    def one(name: str, r: int) -> dict[str, Any]:
        ranks, grid, bare = cases[name]
        d = root / re.sub(r"\W+", "_", name)
        deck, _ = C.wheel_deck(base, bed_dir, d, ranks, warm, n, {"wheel": {"start_gap_m": 0.0005}})
        text = deck.read_text()
        if grid is not None:
            text = set_grid(text, grid)
        if bare:
            text = C.bare_from_wheel(text, n, warm=100)
        deck.write_text(text)
        return C.run_deck(deck, ranks, timed_steps=n, n_particles=n_grains)

    runs = C.interleave(list(cases), repeats, one)
    speed = {
        "deck 2 ranks auto": C.paired_ratios(runs, "deck 1 rank", "deck 2 ranks auto", key="loop_s"),
        "deck 2 ranks other": C.paired_ratios(runs, "deck 1 rank", "deck 2 ranks other", key="loop_s"),
        "bare 2 ranks auto": C.paired_ratios(runs, "bare 1 rank", "bare 2 ranks auto", key="loop_s"),
    }
    auto_vs_other = C.paired_ratios(runs, "deck 2 ranks other", "deck 2 ranks auto", key="loop_s")
    rows = []
    for name in cases:
        rec = runs[name]
        rows.append({"case": name, "grid": "x".join(map(str, cases[name][1] or (1, 1, 1))),
                     "loop": C.stats(r.get("loop_s") for r in rec)["median"],
                     "us": C.stats(r.get("us_per_particle_step") for r in rec)["median"],
                     "speedup": speed.get(name, {}).get("median", 1.0 if "1 rank" in name else None),
                     "sp_min": speed.get(name, {}).get("min"), "sp_max": speed.get(name, {}).get("max"),
                     "comm_pct": C.stats(100 * r["breakdown_s"].get("comm_s", float("nan")) / r["loop_s"]
                                         for r in rec if "loop_s" in r)["median"],
                     "cpu_share": C.stats(r.get("cpu_share") for r in rec)["median"],
                     "load": C.stats(r["load_before"][0] for r in rec)["median"]})
    print()
    print(C.table(rows, [("case", "case", ""), ("grid", "processors", ""), ("loop", "loop s (median)", ".2f"),
                         ("us", "us/particle/step", ".3f"), ("speedup", "speed-up vs 1 rank", ".2f"),
                         ("sp_min", "min", ".2f"), ("sp_max", "max", ".2f"), ("comm_pct", "Comm %", ".0f"),
                         ("cpu_share", "rank-0 CPU / wall", ".2f"), ("load", "load avg (median)", ".2f")]))
    print(f"\nauto grid {auto} vs other {other}: other/auto loop-time ratio {auto_vs_other['median']:.3f} "
          f"(min {auto_vs_other['min']:.3f}, max {auto_vs_other['max']:.3f}); "
          f"speed-up target {TARGET}: {'met' if speed['deck 2 ranks auto']['median'] >= TARGET else 'NOT met'}")
    res = {"mode": mode, "machine": mach, "bed": bed_desc, "n_grains": n_grains, "timed_steps": n, "warmup_steps": warm,
           "repeats": repeats, "auto_grid": auto, "other_grid": other, "speedup": speed,
           "other_over_auto_loop_time": auto_vs_other, "target": TARGET,
           "target_met": speed["deck 2 ranks auto"]["median"] >= TARGET, "rows": rows, "runs": runs,
           "loadavg_at_end": C.loadavg()}
    C.write_results("mpi", res, mode)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
