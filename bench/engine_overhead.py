"""What the wheel-dig (and triaxial) decks cost per particle per step over the engine's own limit.

The limit is a *bare bed*: the same restart, contact model, time step, neighbour settings and
ranks, with the box walls, gravity and ``nve/sphere`` only (no mesh, no variables, no prints),
just ``run N``. Each deck variant differs from the rendered deck in one thing, so the ratios
attribute the overhead: output (fix print, thermo), the arm proxy atom and its neighbour
exclusion, the wheel mesh (gmsh at ``mesh_size_m`` and 3x it, and the package's extruded
wheel STL of the same envelope), the neighbour skin, a static mesh (mesh contact without
movers or per-step variables). Every case runs ``--repeats`` times, interleaved; the figure is
the median of per-round ratios to the bare bed of the same round (target <= 1.10), on both
clocks: LIGGGHTS' loop (wall) time and rank 0's CPU time over the timed run.

The whitelist probe runs a one-grain deck per contact-model string and counts LIGGGHTS'
"not located in any whitelist" warnings; the whitelist cost compares a whitelisted model with
a non-whitelisted one of identical physics (``cohesion sjkr2`` at zero energy density switches
``hertz tangential history`` to the unoptimised path) on the same bed. The triaxial deck's
shear phase is compared with its own specimen held by fixed primitive walls.

Run: ``.venv/bin/python bench/engine_overhead.py [--quick|--full]``
"""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

from regomech.study.models import Study  # noqa: E402

TARGET = 1.10
# the wheel starts touching the bed (0.5 mm gap instead of 2 mm) so that a short warm-up
# reaches contact and the timed segment is digging, not falling
BENCH_WHEEL: dict[str, Any] = {"wheel": {"start_gap_m": 0.0005}}

# ------------------------------------------------------------------ studies and beds


def choose_bed(mode: str) -> tuple[dict[str, Any], Path, str]:
    """(study dict, bed directory, description) for the mode."""
    if mode in ("default", "full"):
        found = C.reference_bed_if_present()
        if found is not None:
            return found[0], found[1], "reference fill runs/mer_wheel_jsc1a/fill"
        ref = C.reference_dict()
        st = C.study(ref)
        if mode == "full":
            bed_dir = C.ensure_bed(st, ranks=2)
            return ref, bed_dir, "reference study bed, filled by the bench (calibrated)"
        d = C.reduced_reference(0.34, 0.20, 0.06, "overhead_bed")
        bed_dir = C.ensure_bed(C.study(d), ranks=1)
        return d, bed_dir, ("reference fill absent: reduced bed 0.34 x 0.20 x 0.06 m of the reference grains "
                            "(uncalibrated)")
    d = C.read_study_dict(C.STUDIES / "quickstart.toml")
    d["name"] = "overhead_quick"
    bed_dir = C.ensure_bed(C.study(d), ranks=1)
    return d, bed_dir, "quickstart bed and wheel (quick mode)"


# ------------------------------------------------------------------ decks

Edit = Callable[[str], str]


def drop_lines(prefix: str) -> Edit:
    def edit(text: str) -> str:
        out = [ln for ln in text.splitlines() if not ln.startswith(prefix)]
        if len(out) == len(text.splitlines()):
            raise ValueError(f"no line starts with {prefix!r}")
        return "\n".join(out) + "\n"
    return edit


def set_skin(skin: float) -> Edit:
    def edit(text: str) -> str:
        new, n = re.subn(r"(?m)^neighbor\s+\S+\s+bin", f"neighbor      {skin!r} bin", text)
        if n != 1:
            raise ValueError("no neighbor line")
        return new
    return edit


def static_mesh(text: str) -> str:
    """Mesh contact only: no movers, no arm force, no per-step variables, no fix print."""
    for p in ("fix arm ", "fix spin ", "fix car ", "fix pforce ", "fix ts "):
        if any(ln.startswith(p) for ln in text.splitlines()):
            text = drop_lines(p)(text)
    return text


def write_case(case: dict[str, Any], base: dict[str, Any], bed_dir: Path, run_dir: Path, ranks: int,
               warm: int, n: int) -> Path:
    over = C.deep_merge(BENCH_WHEEL, case.get("study", {}))
    deck, _ = C.wheel_deck(base, bed_dir, run_dir, ranks, warm, n, over)
    text = deck.read_text()
    if case.get("bare"):
        text = C.bare_from_wheel(text, n, warm=100)
    for e in case.get("edits", []):
        text = e(text)
    deck.write_text(text)
    return deck


def mesh_triangles(st: Study) -> int:
    from regomech.experiments.wheel import wheel_mesh

    path, _, _ = wheel_mesh(st)
    data = path.read_bytes()
    return data.count(b"endfacet")


# ------------------------------------------------------------------ whitelist

WL_DECK = """atom_style granular
atom_modify map array
boundary f f f
newton off
communicate single vel yes
units si
region d block -0.05 0.05 -0.05 0.05 0 0.1 units box
create_box 2 d
neighbor 0.002 bin
neigh_modify delay 0
fix m1 all property/global youngsModulus peratomtype 5e6 5e6
fix m2 all property/global poissonsRatio peratomtype 0.3 0.3
fix m3 all property/global coefficientRestitution peratomtypepair 2 0.3 0.3 0.3 0.3
fix m4 all property/global coefficientFriction peratomtypepair 2 0.5 0.5 0.5 0.5
fix m5 all property/global coefficientRollingFriction peratomtypepair 2 0.1 0.1 0.1 0.1
fix m6 all property/global cohesionEnergyDensity peratomtypepair 2 0 0 0 0
fix m7 all property/global coefficientRollingViscousDamping peratomtypepair 2 0.1 0.1 0.1 0.1
fix m8 all property/global characteristicVelocity scalar 1.0
pair_style gran {model}
pair_coeff * *
timestep 1e-5
create_atoms 1 single 0 0 0.01 units box
set group all diameter 0.008 density 2900
fix w1 all wall/gran {model} primitive type 2 zplane 0.0
fix integr all nve/sphere
run 1
"""


def probe_whitelist(work: Path) -> list[dict[str, Any]]:
    """Which ``model ...`` strings this engine build runs optimised (no whitelist warning)."""
    exe = C.liggghts_executable()
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for normal in ("hertz", "hooke"):
        for tang in ("history", "no_history"):
            for coh in ("off", "sjkr", "sjkr2"):
                for roll in ("off", "cdt", "epsd", "epsd2", "epsd3"):
                    words = f"model {normal} tangential {tang}"
                    if coh != "off":
                        words += f" cohesion {coh}"
                    if roll != "off":
                        words += f" rolling_friction {roll}"
                    (work / "wl.in").write_text(WL_DECK.format(model=words))
                    p = subprocess.run([exe, "-in", "wl.in", "-log", "none"], cwd=work, capture_output=True,
                                       text=True, errors="replace", timeout=60, stdin=subprocess.DEVNULL)
                    out = p.stdout + p.stderr
                    n_warn = out.count("not located in any whitelist")
                    rows.append({"model": words, "normal": normal, "tangential": tang, "cohesion": coh,
                                 "rolling": roll, "whitelisted": n_warn == 0, "warnings": n_warn})
    return rows


def whitelist_cost(base: dict[str, Any], bed_dir: Path, run_root: Path, ranks: int, n: int,
                   repeats: int) -> dict[str, Any]:
    """Bare bed, same grains, from a data file: whitelisted model vs the same physics unoptimised.

    The restart pins the contact model, so the bed is re-created from its final dump with
    ``read_data`` and relaxed 200 steps (untimed) before the timed run.
    """
    from regomech.io import read_dump

    st = C.study(base)
    dump = read_dump(bed_dir / "bed_final.dump")
    dump = dump[dump["step"] == dump["step"].max()]
    n_types = int(dump["type"].max())
    from regomech.experiments.decks import bed_box, neighbor_skin_m

    box = bed_box(st)
    data = [f"bench data file from {bed_dir.name}/bed_final.dump", "", f"{len(dump)} atoms", f"{max(n_types, 2)} atom types",
            f"{box.xlo!r} {box.xhi!r} xlo xhi", f"{box.ylo!r} {box.yhi!r} ylo yhi", f"0.0 {box.ztop!r} zlo zhi", "",
            "Atoms", ""]
    rho = st.grains.density_kgm3
    for i, r in enumerate(dump.itertuples(index=False), start=1):
        data.append(f"{i} {int(r.type)} {2 * r.radius_m!r} {rho!r} {r.x_m!r} {r.y_m!r} {r.z_m!r}")
    run_root.mkdir(parents=True, exist_ok=True)
    (run_root / "bed.data").write_text("\n".join(data) + "\n")
    E, nu, e, mu = st.contact.youngs_modulus_Pa, st.contact.poisson_ratio, st.contact.restitution, st.contact.friction
    muw = st.contact.wall_friction
    rr = st.contact.rolling_friction if st.contact.rolling_friction > 0 else 0.1
    cases = {
        # whitelisted (optimised) in this build, see the probe
        "hertz_history": ("model hertz tangential history", False),
        # identical physics (cohesion energy density 0), not whitelisted: the unoptimised path
        "hertz_history_sjkr2_zero": ("model hertz tangential history cohesion sjkr2", True),
        # the study's model (not whitelisted) and its nearest whitelisted neighbour (cdt rolling)
        "hertz_history_epsd2": ("model hertz tangential history rolling_friction epsd2", False),
        "hertz_history_cdt": ("model hertz tangential history rolling_friction cdt", False),
    }
    skin = neighbor_skin_m(st)
    dt = st.dt_s("wheel")

    def deck_text(model: str, cohesion: bool) -> str:
        lines = ["atom_style granular", "atom_modify map array", "boundary f f f", "newton off",
                 "communicate single vel yes", "units si",
                 "processors " + " ".join(str(p) for p in _grid(ranks, box)),
                 "read_data bed.data", f"pair_style gran {model}", "pair_coeff * *", f"timestep {dt!r}",
                 f"neighbor {skin!r} bin", "neigh_modify delay 0 every 1 check yes",
                 f"fix m1 all property/global youngsModulus peratomtype {E!r} {E!r}",
                 f"fix m2 all property/global poissonsRatio peratomtype {nu!r} {nu!r}",
                 f"fix m3 all property/global coefficientRestitution peratomtypepair 2 {e!r} {e!r} {e!r} {e!r}",
                 f"fix m4 all property/global coefficientFriction peratomtypepair 2 {mu!r} {muw!r} {muw!r} 0.0",
                 f"fix m5 all property/global coefficientRollingFriction peratomtypepair 2 {rr!r} {rr!r} {rr!r} 0.0"]
        if cohesion:
            lines.append("fix m6 all property/global cohesionEnergyDensity peratomtypepair 2 0.0 0.0 0.0 0.0")
        lines.append(f"fix gravi all gravity {st.gravity_ms2!r} vector 0.0 0.0 -1.0")
        for name, plane, pos in (("wx1", "xplane", box.xlo), ("wx2", "xplane", box.xhi), ("wy1", "yplane", box.ylo),
                                 ("wy2", "yplane", box.yhi), ("wz1", "zplane", 0.0)):
            lines.append(f"fix {name} all wall/gran {model} primitive type 2 {plane} {pos!r}")
        lines += ["fix integr all nve/sphere", "thermo_style custom step atoms ke cpu", f"thermo {n}",
                  "thermo_modify lost ignore norm no", "run 200", f"run {n}"]
        return "\n".join(lines) + "\n"

    def one(case: str, r: int) -> dict[str, Any]:
        model, coh = cases[case]
        d = run_root / case
        d.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(run_root / "bed.data", d / "bed.data")
        (d / "bare.in").write_text(deck_text(model, coh))
        rec = C.run_deck(d / "bare.in", ranks, timed_steps=n, n_particles=len(dump))
        return rec

    runs = C.interleave(list(cases), repeats, one)
    out = {"cases": {c: {"model": cases[c][0], "us_per_particle_step": C.stats(r.get("us_per_particle_step") for r in runs[c]),
                         "cpu_s": C.stats(r.get("cpu_s") for r in runs[c])} for c in cases},
           "ratios": {
               label: {"wall": C.paired_ratios(runs, a, b), "cpu": C.paired_ratios(runs, a, b, key="cpu_us_per_particle_step")}
               for label, a, b in (
                   ("unoptimised / optimised, same physics (sjkr2 at zero energy / hertz history)",
                    "hertz_history_sjkr2_zero", "hertz_history"),
                   ("epsd2 (unoptimised) / cdt (optimised)", "hertz_history_epsd2", "hertz_history_cdt"),
                   ("epsd2 (unoptimised) / no rolling resistance (optimised)", "hertz_history_epsd2", "hertz_history"),
               )
           },
           "n_particles": len(dump), "steps": n, "runs": runs}
    return out


def _grid(ranks: int, box: Any) -> tuple[int, int, int]:
    from regomech.experiments.materials import processor_grid

    return processor_grid(ranks, box.xhi - box.xlo, box.yhi - box.ylo)


# ------------------------------------------------------------------ triaxial


def triaxial_overhead(base: dict[str, Any], run_root: Path, ranks: int, repeats: int, n_cap: int) -> dict[str, Any]:
    """Shear phase of the triaxial deck vs the same specimen held by fixed primitive walls."""
    try:
        from regomech.experiments.triaxial import _write_cell, plan_cell
    except Exception as err:  # module absent or mid-edit
        return {"skipped": f"regomech.experiments.triaxial not importable: {type(err).__name__}: {err}"}
    st = C.study(C.deep_merge(base, {"steps": ["fill", "triaxial"]}))
    s3 = st.triaxial.confining_pressures_Pa[0]
    try:
        plan = plan_cell(st, 1, s3, ranks)
    except Exception as err:
        return {"skipped": f"plan_cell failed: {type(err).__name__}: {err}"}
    n_full = plan.shear_steps
    n = min(n_full, n_cap)

    def shorten(text: str) -> str:
        lines = text.splitlines()
        k = max(i for i, ln in enumerate(lines) if ln.strip() == f"run {n_full}")
        lines[k] = f"run {n}"
        return "\n".join(lines) + "\n"

    # 1. the deck as rendered, cut at the start of shear, with a dump of the specimen there
    prep = run_root / "prep"
    if prep.exists():
        shutil.rmtree(prep)
    deck = _write_cell(plan, prep)[0]
    text = deck.read_text()
    lines = text.splitlines()
    k = max(i for i, ln in enumerate(lines) if ln.strip() == f"run {n_full}")
    dump_cmds = ["dump dshear all custom 1 shear0.dump id type x y z vx vy vz omegax omegay omegaz radius mass",
                 "dump_modify dshear sort id", "run 0", "undump dshear",
                 'print "WALLS $(v_Xp) $(v_Xm) $(v_Yp) $(v_Ym) $(v_Zp) $(v_Zm)"']
    deck.write_text("\n".join(lines[:k] + dump_cmds) + "\n")
    try:
        C.make_engine(ranks).run(deck, allow_patterns=(r"^WARNING: .*[Ii]nsert",))
    except Exception as err:
        return {"skipped": f"triaxial deck failed: {type(err).__name__}: {str(err)[:300]}"}
    walls = None
    for ln in (prep / "screen.txt").read_text(errors="replace").splitlines():
        if ln.startswith("WALLS "):
            walls = [float(x) for x in ln.split()[1:]]
    from regomech.io import read_dump

    sp = read_dump(prep / "shear0.dump")
    n_grains = int(len(sp))
    header_end = next(i for i, ln in enumerate(text.splitlines()) if ln.startswith("region   domain") or ln.startswith("region domain"))
    head = text.splitlines()[:header_end]
    dom = plan.deck.text
    m = re.search(r"region\s+domain block (\S+) (\S+) (\S+) (\S+) (\S+) (\S+)", dom)
    assert m is not None
    lo_hi = [float(x) for x in m.groups()]
    data = ["bench specimen at the start of shear", "", f"{n_grains} atoms", "2 atom types",
            f"{lo_hi[0]!r} {lo_hi[1]!r} xlo xhi", f"{lo_hi[2]!r} {lo_hi[3]!r} ylo yhi", f"{lo_hi[4]!r} {lo_hi[5]!r} zlo zhi",
            "", "Atoms", ""]
    rho = st.grains.density_kgm3
    for i, r in enumerate(sp.itertuples(index=False), start=1):
        data.append(f"{i} {int(r.type)} {2 * r.radius_m!r} {rho!r} {r.x_m!r} {r.y_m!r} {r.z_m!r}")
    vel = ["", "Velocities", ""]
    for i, r in enumerate(sp.itertuples(index=False), start=1):
        vel.append(f"{i} {r.vx_ms!r} {r.vy_ms!r} {r.vz_ms!r} {r.omegax_rads!r} {r.omegay_rads!r} {r.omegaz_rads!r}")
    bare_dir = run_root / "bare"
    bare_dir.mkdir(parents=True, exist_ok=True)
    (bare_dir / "specimen.data").write_text("\n".join(data + vel) + "\n")
    body = [ln for ln in text.splitlines() if ln.startswith(("pair_style", "pair_coeff", "timestep", "neighbor", "neigh_modify",
                                                             "fix m1 ", "fix m2 ", "fix m3 ", "fix m4 ", "fix m5 ", "fix m6 ",
                                                             "fix gravi "))]
    # materials: the first definition of each (consolidation friction re-definitions come later)
    seen, mats = set(), []
    for ln in body:
        key = ln.split()[1] if ln.startswith("fix ") else ln.split()[0]
        if key in seen:
            continue
        seen.add(key)
        mats.append(ln)
    wall_model = re.search(r"wall/gran (model .*?) mesh", text)
    wm = wall_model.group(1) if wall_model else "model hertz tangential history"
    prim = []
    if walls is None:
        return {"skipped": "triaxial deck printed no WALLS line"}
    for name, plane, pos in (("wxp", "xplane", walls[0]), ("wxm", "xplane", walls[1]), ("wyp", "yplane", walls[2]),
                             ("wym", "yplane", walls[3]), ("wzp", "zplane", walls[4]), ("wzm", "zplane", walls[5])):
        prim.append(f"fix {name} all wall/gran {wm} primitive type 2 {plane} {pos!r}")
    bare = [ln for ln in head if not ln.startswith("#")] + ["read_data specimen.data"] + mats + prim + [
        "fix integr all nve/sphere", "thermo_style custom step atoms ke cpu", f"thermo {n}",
        "thermo_modify lost ignore norm no", f"run {n}"]
    (bare_dir / "bare.in").write_text("\n".join(bare) + "\n")
    # 2. timed: the full deck (shear phase) and the bare specimen, interleaved
    def one(case: str, r: int) -> dict[str, Any]:
        if case == "bare_specimen":
            return C.run_deck(bare_dir / "bare.in", ranks, timed_steps=n, n_particles=n_grains)
        d = run_root / "deck"
        if d.exists():
            shutil.rmtree(d)
        dk = _write_cell(plan, d)[0]
        dk.write_text(shorten(dk.read_text()))
        return C.run_deck(dk, ranks, timed_steps=n, n_particles=n_grains, allow=(r"^WARNING: .*[Ii]nsert",))

    runs = C.interleave(["bare_specimen", "triaxial_deck"], repeats, one)
    return {"sigma3_Pa": s3, "n_grains": n_grains, "shear_steps": n, "shear_steps_in_study": n_full,
            "ratio_deck_over_bare": C.paired_ratios(runs, "triaxial_deck", "bare_specimen"),
            "cpu_ratio_deck_over_bare": C.paired_ratios(runs, "triaxial_deck", "bare_specimen", key="cpu_us_per_particle_step"),
            "us_per_particle_step": {c: C.stats(r.get("us_per_particle_step") for r in runs[c]) for c in runs},
            "note": "bare = the specimen at the start of shear (read_data, velocities kept, contact history lost) "
                    "held by six fixed primitive walls at the servo walls' positions; no servo, no variables, no prints",
            "runs": runs}


# ------------------------------------------------------------------ main

def all_cases(base: dict[str, Any]) -> dict[str, dict[str, Any]]:
    st = C.study(base)
    rmin = min(g.min_radius_m() for g in st.layer_grains())
    mesh = st.wheel.geometry.mesh_size_m
    m2, m3 = round(2 * mesh, 6), round(3 * mesh, 6)
    coarse = {"wheel": {"geometry": {"mesh_size_m": m3, "mesher": "gmsh"}}}
    extruded3 = {"wheel": {"geometry": {"mesh_size_m": m3, "mesher": "extruded"}}}
    return {
        "bare": {"bare": True, "what": "restart + walls + gravity + nve/sphere, run N (the limit)"},
        "deck": {"what": "wheel deck as rendered (package defaults)"},
        "no_fix_print": {"edits": [drop_lines("fix ts ")], "what": "deck without the time-series fix print"},
        "thermo_10": {"study": {"output": {"thermo_every": 10}}, "what": "thermo every 10 steps (default 1000)"},
        "no_exclude": {"edits": [drop_lines("neigh_modify exclude")],
                       "what": "deck without 'neigh_modify exclude group proxy all'"},
        "quasi_static_arm": {"study": {"wheel": {"arm_model": "quasi_static"}},
                             "what": "arm_model quasi_static: no proxy atom, no exclusion"},
        "static_mesh": {"edits": [static_mesh], "what": "mesh + wall/gran only: no movers, arm force, variables or print"},
        f"mesh_{m2:g}": {"study": {"wheel": {"geometry": {"mesh_size_m": m2, "mesher": "gmsh"}}},
                         "what": f"gmsh mesh, mesh_size_m {m2:g} (the study's: {mesh:g})"},
        f"mesh_{m3:g}": {"study": coarse, "what": f"gmsh mesh, mesh_size_m {m3:g}"},
        f"static_mesh_{m3:g}": {"study": coarse, "edits": [static_mesh], "what": f"static gmsh mesh, mesh_size_m {m3:g}"},
        "skin_1.0r_bare": {"bare": True, "edits": [set_skin(1.0 * rmin)], "what": "bare bed, skin = r_min"},
        "skin_1.0r_deck": {"edits": [set_skin(1.0 * rmin)], "what": "deck, skin = r_min (default 0.5 r_min)"},
        "skin_0.25r_bare": {"bare": True, "edits": [set_skin(0.25 * rmin)], "what": "bare bed, skin = 0.25 r_min"},
        "skin_0.25r_deck": {"edits": [set_skin(0.25 * rmin)], "what": "deck, skin = 0.25 r_min"},
        "extruded_mesh": {"study": {"wheel": {"geometry": {"mesher": "extruded"}}},
                          "what": f"package's extruded mesher at the study's mesh_size_m {mesh:g}"},
        f"extruded_{m3:g}": {"study": extruded3,
                             "what": f"package's extruded mesher, mesh_size_m {m3:g} (the package default)"},
        f"static_extruded_{m3:g}": {"study": extruded3, "edits": [static_mesh],
                                    "what": f"static extruded mesh {m3:g}: no movers, arm force, variables or print"},
        "combined": {"study": extruded3, "edits": [drop_lines("fix ts ")],
                     "what": f"extruded mesh {m3:g} + no fix print"},
    }


MODE_CASES = {
    "quick": ["bare", "deck", "static_mesh", "mesh_{m3}", "extruded_{m3}"],
    "default": ["bare", "deck", "static_mesh", "mesh_{m3}", "extruded_mesh", "extruded_{m3}", "static_extruded_{m3}",
                "no_fix_print", "quasi_static_arm"],
    "full": ["bare", "deck", "static_mesh", "mesh_{m2}", "mesh_{m3}", "static_mesh_{m3}", "extruded_mesh",
             "extruded_{m3}", "static_extruded_{m3}", "no_fix_print", "thermo_10", "no_exclude", "quasi_static_arm",
             "skin_1.0r_bare", "skin_1.0r_deck", "skin_0.25r_bare", "skin_0.25r_deck", "combined"],
}


def cases_for(mode: str, base: dict[str, Any], only: str | None) -> dict[str, dict[str, Any]]:
    allc = all_cases(base)
    mesh = C.study(base).wheel.geometry.mesh_size_m
    names = [n.format(m2=f"{round(2 * mesh, 6):g}", m3=f"{round(3 * mesh, 6):g}") for n in MODE_CASES[mode]]
    if only:
        names = ["bare"] + [n for n in only.split(",") if n != "bare"]
    return {n: allc[n] for n in names}


def results_name(mode: str, args: Any) -> str:
    tag = args.tag if args.tag is not None else ("_only" if args.only else "")
    return "engine_overhead" + ("_quick" if mode == "quick" else "") + tag


def main(argv: list[str] | None = None) -> int:
    p = C.mode_from_argv(argv, __doc__.splitlines()[0])
    p.add_argument("--ranks", type=int, default=1)
    p.add_argument("--no-triaxial", action="store_true")
    p.add_argument("--no-whitelist", action="store_true")
    p.add_argument("--only", default=None, help="comma-separated case names (bare is always run)")
    p.add_argument("--tag", default=None, help="results file suffix (default: none; '_only' with --only)")
    args = p.parse_args(argv)
    mode = "quick" if args.quick else "full" if args.full else "default"
    mach = C.machine()
    print(f"engine_overhead ({mode}) on {C.machine_line(mach)}", flush=True)
    base, bed_dir, bed_desc = choose_bed(mode)
    st = C.study(base)
    n_grains = C.bed_grains(bed_dir)
    n = {"quick": 300, "default": 400, "full": 1000}[mode]
    warm = {"quick": 200, "default": 250, "full": 600}[mode]
    repeats = args.repeats or {"quick": 2, "default": 3, "full": 4}[mode]
    print(f"bed: {bed_desc}; {n_grains} grains; dt {st.dt_s('wheel'):.4g} s; {n} timed steps after {warm} warm-up; "
          f"{repeats} interleaved repeats; {args.ranks} rank(s)", flush=True)
    cases = cases_for(mode, base, args.only)
    root = C.OUT / "engine_overhead"
    tri_counts = {}
    for name, case in cases.items():
        cst = C.study(C.deep_merge(base, case.get("study", {})))
        tri_counts[name] = mesh_triangles(cst)

    def one(name: str, r: int) -> dict[str, Any]:
        d = root / "runs" / name
        deck = write_case(cases[name], base, bed_dir, d, args.ranks, warm, n)
        return C.run_deck(deck, args.ranks, timed_steps=n, n_particles=n_grains)

    t0 = time.monotonic()
    runs = C.interleave(list(cases), repeats, one)
    rows = []
    for name, case in cases.items():
        own = {"skin_1.0r_deck": "skin_1.0r_bare", "skin_0.25r_deck": "skin_0.25r_bare"}.get(name, "bare")
        if own not in runs:
            own = "bare"
        rat = C.paired_ratios(runs, name, "bare")
        crat = C.paired_ratios(runs, name, "bare", key="cpu_us_per_particle_step")
        rows.append({
            "case": name, "what": case["what"],
            "us": C.stats(r.get("us_per_particle_step") for r in runs[name])["median"],
            "cpu_us": C.stats(r.get("cpu_us_per_particle_step") for r in runs[name])["median"],
            "ratio": rat["median"], "ratio_min": rat["min"], "ratio_max": rat["max"],
            "cpu_ratio": crat["median"], "cpu_ratio_min": crat["min"], "cpu_ratio_max": crat["max"],
            "cpu_ratio_own_bare": C.paired_ratios(runs, name, own, key="cpu_us_per_particle_step")["median"],
            "cpu_share": C.stats(r.get("cpu_share") for r in runs[name])["median"],
            "triangles": 0 if case.get("bare") else tri_counts[name],
            "neigh_builds": C.stats(r.get("neighbor_builds") for r in runs[name])["median"],
            "within_target_cpu": bool(crat["median"] <= TARGET) if not case.get("bare") else None,
            "within_target_wall": bool(rat["median"] <= TARGET) if not case.get("bare") else None,
        })
    cols = [("case", "case", ""), ("triangles", "wheel triangles", "d"),
            ("cpu_us", "CPU us/particle/step", ".3f"), ("cpu_ratio", "CPU ratio to bare", ".3f"),
            ("cpu_ratio_min", "min", ".3f"), ("cpu_ratio_max", "max", ".3f"),
            ("us", "wall us/particle/step", ".3f"), ("ratio", "wall ratio to bare", ".3f"),
            ("ratio_min", "min", ".3f"), ("ratio_max", "max", ".3f"),
            ("cpu_share", "CPU/wall", ".2f"), ("neigh_builds", "neigh builds", ".0f")]
    if any(k.startswith("skin_") for k in cases):
        cols.insert(6, ("cpu_ratio_own_bare", "CPU ratio to same-skin bare", ".3f"))
    print()
    print(C.table(rows, cols))
    result: dict[str, Any] = {
        "mode": mode, "machine": mach, "bed": bed_desc, "bed_dir": str(bed_dir), "n_grains": n_grains,
        "dt_s": st.dt_s("wheel"), "timed_steps": n, "warmup_steps": warm, "repeats": repeats, "ranks": args.ranks,
        "target_ratio": TARGET, "cases": rows, "elapsed_s": time.monotonic() - t0,
        "loadavg_at_end": C.loadavg(),
    }
    # ---- whitelist probe and cost
    if args.no_whitelist:
        result["runs"] = runs
        path = C.write_results(results_name(mode, args), result)
        print(f"\nwrote {path.relative_to(C.REPO)}")
        return 0
    print("\nwhitelist probe (this build) ...", flush=True)
    wl = probe_whitelist(root / "whitelist")
    hertz_ok = [r["model"] for r in wl if r["whitelisted"] and r["normal"] == "hertz"]
    print("whitelisted hertz models:", *hertz_ok, sep="\n  ")
    from regomech.experiments.decks import gran_model_words
    from regomech.experiments.materials import material_tables

    study_model = " ".join(gran_model_words(material_tables(st)))
    result["whitelist"] = {"probe": wl, "hertz_whitelisted": hertz_ok, "study_model": study_model,
                           "study_model_whitelisted": any(r["whitelisted"] and r["model"] == study_model for r in wl)}
    print(f"study model '{study_model}' whitelisted: {result['whitelist']['study_model_whitelisted']}")
    if True:
        print("whitelist cost (bare bed from a data file) ...", flush=True)
        wc = whitelist_cost(base, bed_dir, root / "wlcost", args.ranks, n, max(repeats, {"quick": 2}.get(mode, 5)))
        for k, v in wc["ratios"].items():
            print(f"  {k}: CPU {v['cpu']['median']:.3f} (min {v['cpu']['min']:.3f}, max {v['cpu']['max']:.3f}); "
                  f"wall {v['wall']['median']:.3f} (min {v['wall']['min']:.3f}, max {v['wall']['max']:.3f})")
        result["whitelist"]["cost"] = {k: v for k, v in wc.items() if k != "runs"}
        result["whitelist"]["cost_runs"] = wc["runs"]
    # ---- triaxial
    if not args.no_triaxial:
        print("\ntriaxial deck vs bare specimen ...", flush=True)
        tri = triaxial_overhead(base, root / "triaxial", args.ranks, repeats, {"quick": 500, "default": 2000, "full": 4000}[mode])
        if "skipped" in tri:
            print("  skipped:", tri["skipped"])
        else:
            r, c = tri["ratio_deck_over_bare"], tri["cpu_ratio_deck_over_bare"]
            print(f"  {tri['n_grains']} grains, shear {tri['shear_steps']} steps: deck/bare CPU {c['median']:.3f} "
                  f"(min {c['min']:.3f}, max {c['max']:.3f}); wall {r['median']:.3f} (min {r['min']:.3f}, max {r['max']:.3f})")
        result["triaxial"] = tri
    result["runs"] = runs
    path = C.write_results(results_name(mode, args), result)
    print(f"\nwrote {path.relative_to(C.REPO)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
