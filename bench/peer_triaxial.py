"""Peer comparison: the same servo triaxial test in Yade and in regomech (LIGGGHTS).

Both codes shear the *same* specimen: the grains regomech's triaxial deck pours (the study's
discrete radii and mass fractions, loose cloud at the study's initial solid fraction, the same
seeds, so the same cloud at every sigma3) are dumped once after insertion and handed to Yade
as explicit spheres. Contact: Hertz-Mindlin with Coulomb friction and no rolling resistance in
both (regomech ``contact.rolling_model = "off"``; Yade ``Ip2_FrictMat_FrictMat_MindlinPhys`` +
``Law2_ScGeom_MindlinPhys_Mindlin``, ``includeMoment`` off), E = 5 MPa, nu = 0.3,
restitution 0.3, friction 0.5, density 2900, frictionless walls, no gravity, no Cundall
damping (``NewtonIntegrator(damping=0)``), regomech's auto time step (0.15 Rayleigh times of
the smallest grain) read from the plan and used as Yade's ``O.dt``, the same neighbour skin
(``verletDist``), 1 rank / 1 thread (``yade -j1``).

Protocol (regomech/triaxial.py, reproduced in Yade's TriaxialStressController the way
``examples/triax-tutorial/script-session1.py`` does it, with ``internalCompaction=False``):
isotropic consolidation at sigma3 by all six walls with grain friction 0 for
``consolidation_s``, friction 0.5 restored and a rest at sigma3 (``REST_FRACTION`` of it), then
shear at a constant engineering axial strain rate (0.1 /s) with the four lateral walls held at
sigma3 (Yade ``stressMask = 3``, ``goal3`` = axial strain rate, rescaled to H0/H at every
record so the platens move at rate H0/2 as in regomech). Same step counts in both codes.

Figures: wall (and CPU) time of the shear phase only, per particle per step, in both codes
(regomech: LIGGGHTS' ``Loop time`` of the shear ``run``, rank 0's CPU over that ``run``; Yade:
wall clock and process CPU time around ``O.run(shear_steps)``), their ratio Yade/regomech per
interleaved round; peak friction angle per test, phi = asin((s1 - s3)/(s1 + s3)) at the peak
deviator (c = 0), from wall forces over current face areas (both codes through
``regomech.experiments.triaxial.shear_curve``), and a Mohr-Coulomb fit (``regomech.analysis.mohr_coulomb``) per code
when two or more sigma3 ran.

If ``yade`` is not on PATH the script installs Debian's package when it runs as root
(``apt-get install -y --no-install-recommends yade``), otherwise it stops and names the command.

Yade's sphere-sphere geometry is built with ``avoidGranularRatcheting=False`` so that the relative
velocity at a contact uses the contact-point arms r - delta/2 like LIGGGHTS (Yade's default, True,
uses the full radii); the default and ``--full`` modes add one untimed Yade run per sigma3 with
Yade's default to show what that choice does to the friction angle (``--no-variant`` skips it).

Run: ``.venv/bin/python bench/peer_triaxial.py [--quick|--full] [--repeats N] [--yade-en] [--no-variant]``
"""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from regomech.analysis.mohr_coulomb import extract_states, fit_states  # noqa: E402
from regomech.experiments.triaxial import (  # noqa: E402
    HISTORY_COLUMNS,
    _parse_screen,
    _write_cell,
    plan_cell,
    read_history,
    shear_curve,
)

PEER = C.OUT / "peer"
YADE_STRESS_DAMPING = 0.25  # TriaxialStressController's default
APT_CMD = ["apt-get", "install", "-y", "--no-install-recommends", "yade"]
INSERT_WARN = (r"^WARNING: .*[Ii]nsert",)

MODES: dict[str, dict[str, Any]] = {
    # pressures run, specimen width, max axial strain, consolidation time, interleaved rounds
    "quick": {"run_pressures": [10000.0], "study_pressures": [10000.0, 20000.0], "width_m": 0.06,
              "max_axial_strain": 0.04, "consolidation_s": 0.15, "repeats": 1},
    "default": {"run_pressures": [5000.0, 20000.0], "study_pressures": [5000.0, 20000.0], "width_m": 0.10,
                "max_axial_strain": 0.15, "consolidation_s": 0.3, "repeats": 3},
    "full": {"run_pressures": [2500.0, 5000.0, 10000.0, 20000.0],
             "study_pressures": [2500.0, 5000.0, 10000.0, 20000.0], "width_m": 0.10,
             "max_axial_strain": 0.25, "consolidation_s": 0.3, "repeats": 2},
}


# ------------------------------------------------------------------ yade executable


def _yade_probe(exe: str) -> str:
    """Run a one-line headless script; return Yade's version or raise."""
    PEER.mkdir(parents=True, exist_ok=True)
    probe = PEER / "probe_version.py"
    probe.write_text("import yade.config\nprint('YADE_VERSION', yade.config.version)\n")
    env = _yade_env()
    r = subprocess.run([exe, "-j1", "-n", "-x", str(probe)], capture_output=True, text=True, timeout=300, env=env,
                       cwd=PEER)
    for ln in r.stdout.splitlines():
        if ln.startswith("YADE_VERSION"):
            return ln.split(None, 1)[1].strip()
    raise RuntimeError(f"`{exe} -j1 -n -x {probe}` did not run headless (rc {r.returncode}):\n"
                       f"{(r.stdout + r.stderr)[-1500:]}")


def _yade_env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("DISPLAY", None)
    env["OMP_NUM_THREADS"] = "1"
    return env


def ensure_yade() -> tuple[str, str]:
    """(path, version) of a working headless ``yade``; installs Debian's package as root."""
    exe = shutil.which("yade")
    if exe is None:
        if hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("apt-get"):
            env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
            print("  yade not on PATH: " + " ".join(APT_CMD), flush=True)
            if subprocess.run(APT_CMD, env=env).returncode != 0:
                subprocess.run(["apt-get", "update"], env=env, check=False)
                subprocess.run(APT_CMD, env=env, check=False)
            exe = shutil.which("yade")
        if exe is None:
            raise RuntimeError(
                "yade is not on PATH. Install Debian's package (bookworm: yade 2023.02a) with\n"
                "    sudo apt-get update && sudo apt-get install -y --no-install-recommends yade\n"
                "then rerun .venv/bin/python bench/peer_triaxial.py"
            )
    return exe, _yade_probe(exe)


# ------------------------------------------------------------------ the study


def bench_study(mode: str) -> Any:
    m = MODES[mode]
    return C.study(
        "triaxial_jsc1a",
        name=f"peer_triaxial_{mode}",
        contact={"rolling_model": "off", "rolling_friction": 0.0},
        triaxial={"confining_pressures_Pa": m["study_pressures"], "sample_width_m": m["width_m"],
                  "max_axial_strain": m["max_axial_strain"], "consolidation_s": m["consolidation_s"]},
    )


def _read_last_frame(path: Path) -> pd.DataFrame:
    """Last frame of a LIGGGHTS custom dump (columns from its ITEM: ATOMS line)."""
    lines = path.read_text().splitlines()
    starts = [i for i, ln in enumerate(lines) if ln.startswith("ITEM: TIMESTEP")]
    k = starts[-1]
    n = int(lines[k + 3])
    cols_i = next(i for i in range(k, len(lines)) if lines[i].startswith("ITEM: ATOMS"))
    cols = lines[cols_i].split()[2:]
    data = np.array([[float(x) for x in ln.split()] for ln in lines[cols_i + 1: cols_i + 1 + n]])
    return pd.DataFrame(data, columns=cols).sort_values("id").reset_index(drop=True)


def _with_cloud_dump(text: str, cut: bool) -> str:
    """Dump the poured cloud on the insertion step (``run 1``); ``cut``: stop the deck there."""
    lines = text.splitlines()
    k = lines.index("run 1")
    dump = ["dump dcloud all custom 1 cloud.dump id type x y z radius mass", "dump_modify dcloud sort id"]
    rest = ["undump dcloud"]
    if cut:
        tail = [ln for ln in lines[k + 1:] if ln.startswith("unfix ins") or ln.startswith('print "CELL_INSERTED')]
        return "\n".join(lines[:k] + dump + [lines[k]] + rest + tail) + "\n"
    return "\n".join(lines[:k] + dump + [lines[k]] + rest + lines[k + 1:]) + "\n"


def prepare_cloud(st: Any, s3: float) -> tuple[pd.DataFrame, Any]:
    """Pour regomech's specimen once (insertion step only) and return its grains."""
    plan = plan_cell(st, 1, s3, 1)
    run_dir = PEER / st.name / "cloud"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    deck = _write_cell(plan, run_dir)[0]
    deck.write_text(_with_cloud_dump(deck.read_text(), cut=True))
    C.make_engine(1, rusage=False).run(deck, allow_patterns=INSERT_WARN)
    return _read_last_frame(run_dir / "cloud.dump"), plan


# ------------------------------------------------------------------ regomech side


def peak_of(curve: pd.DataFrame) -> dict[str, float]:
    q = curve["deviator_stress_Pa"].to_numpy()
    i = int(np.argmax(q))
    s1 = float(curve["sigma1_Pa"].iloc[i])
    s3 = float(curve["sigma3_meas_Pa"].iloc[i])
    return {
        "peak_deviator_Pa": float(q[i]),
        "peak_axial_strain": float(curve["axial_strain"].iloc[i]),
        "sigma1_at_peak_Pa": s1,
        "sigma3_at_peak_Pa": s3,
        "phi_peak_deg": math.degrees(math.asin((s1 - s3) / (s1 + s3))),
        "final_axial_strain": float(curve["axial_strain"].iloc[-1]),
        "lateral_stress_error_mean": float(curve["lateral_stress_error"].iloc[1:].mean()),
        "consolidated_solid_fraction": float(1.0 / (1.0 + curve["void_ratio"].iloc[0])),
        "q_over_p_peak": float(q[i] / curve["mean_stress_Pa"].iloc[i]),
    }


def coarse_curve(curve: pd.DataFrame, step: float = 0.01) -> list[list[float]]:
    """(axial strain, deviator kPa, volumetric strain) every ``step`` of strain, for the JSON."""
    eps = curve["axial_strain"].to_numpy()
    out, nxt = [], 0.0
    for i, e in enumerate(eps):
        if e >= nxt - 1e-12:
            out.append([round(float(e), 4), round(float(curve["deviator_stress_Pa"].iloc[i]) / 1e3, 4),
                        round(float(curve["volumetric_strain"].iloc[i]), 5)])
            nxt += step
    return out


def regomech_cell(st: Any, idx: int, s3: float, run_dir: Path, cloud: pd.DataFrame) -> tuple[dict[str, Any], pd.DataFrame]:
    plan = plan_cell(st, idx, s3, 1)
    if run_dir.exists():
        shutil.rmtree(run_dir)
    deck = _write_cell(plan, run_dir)[0]
    deck.write_text(_with_cloud_dump(deck.read_text(), cut=False))
    rec = C.run_deck(deck, 1, timed_steps=plan.shear_steps, allow=INSERT_WARN)
    screen = _parse_screen(run_dir / "screen.txt")
    hist = read_history(plan, run_dir)
    solid = screen["mass_kg"] / st.grains.density_kgm3
    curve = shear_curve(hist, plan, st, solid)
    mine = _read_last_frame(run_dir / "cloud.dump")
    same = (len(mine) == len(cloud)
            and np.allclose(mine[["x", "y", "z", "radius"]].to_numpy(), cloud[["x", "y", "z", "radius"]].to_numpy(),
                            rtol=0, atol=1e-12))
    rec.update({
        "code": "regomech",
        "sigma3_Pa": s3,
        "n_grains": int(screen["final_n"]),
        "inserted_grains": int(screen["inserted"]),
        "dt_s": plan.dt_s,
        "steps": {"consolidation": plan.consolidation_steps, "rest": plan.rest_steps, "shear": plan.shear_steps,
                  "print_every": plan.print_every},
        "shear_wall_s": rec["loop_s"],
        "shear_cpu_s": rec["segment_cpu_s"],
        "same_cloud_as_yade": bool(same),
        "consolidated": screen["consolidated"],
        **peak_of(curve),
        "curve": coarse_curve(curve),
    })
    return rec, curve


# ------------------------------------------------------------------ yade side


def liggghts_beta(e: float) -> float:
    """Damping ratio LIGGGHTS' hertz model uses, in Yade's c = 2 beta sqrt(m k_tangent) form:
    gamma_n = 2 sqrt(5/6) |ln e| / sqrt(ln^2 e + pi^2) sqrt(m S_n), S_n = tangent normal stiffness."""
    le = math.log(e)
    return math.sqrt(5.0 / 6.0) * (-le) / math.sqrt(le * le + math.pi * math.pi)


YADE_SCRIPT = r'''# generated by bench/peer_triaxial.py: one servo triaxial test in Yade (headless)
# After examples/triax-tutorial/script-session1.py (TriaxialStressController, aabbWalls,
# internalCompaction=False), with Hertz-Mindlin contacts and regomech's protocol and step counts.
import json, math, sys, time
P = json.load(open(sys.argv[1]))
W, H = P["width_m"], P["height_m"]
O.materials.append(FrictMat(young=P["young_Pa"], poisson=P["poisson"], frictionAngle=math.atan(P["consolidation_friction"]),
                            density=P["density_kgm3"], label="grains"))
O.materials.append(FrictMat(young=P["wall_young_Pa"], poisson=P["poisson"], frictionAngle=0.0, density=0, label="walls"))
walls = aabbWalls([Vector3(-W / 2, -W / 2, -H / 2), Vector3(W / 2, W / 2, H / 2)], thickness=0, material="walls")
wallIds = O.bodies.append(walls)   # 0 x-, 1 x+, 2 y-, 3 y+, 4 z-, 5 z+ (TriaxialStressController's default ids)
sph = O.bodies.append([sphere((x, y, z), r, material="grains") for x, y, z, r in P["cloud"]])
s3 = P["sigma3_Pa"]
triax = TriaxialStressController(thickness=0, stressMask=7, internalCompaction=False, max_vel=P["yade_max_vel_ms"],
                                 stressDamping=P["stress_damping"], strainDamping=0.0, goal1=-s3, goal2=-s3, goal3=-s3, label="triax")
ip2 = Ip2_FrictMat_FrictMat_MindlinPhys(**P["ip2"])
rows = []
H0 = [None]
def record():
    f = [O.forces.f(i) for i in range(6)]
    x = [O.bodies[i].state.pos for i in range(6)]
    rows.append([O.iter, 3, x[1][0], x[0][0], x[3][1], x[2][1], x[5][2], x[4][2],
                 f[1][0], -f[0][0], f[3][1], -f[2][1], f[5][2], -f[4][2], len(sph), 0.0])
    if H0[0] is not None:   # constant engineering rate: platens at rate*H0/2 (Yade moves them at goal3*H/2)
        triax.goal3 = -P["rate_per_s"] * H0[0] / (x[5][2] - x[4][2])
O.engines = [
    ForceResetter(),
    InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Box_Aabb()], verletDist=P["skin_m"]),
    InteractionLoop([Ig2_Sphere_Sphere_ScGeom(avoidGranularRatcheting=P["avoid_ratcheting"]), Ig2_Box_Sphere_ScGeom()],
                    [ip2], [Law2_ScGeom_MindlinPhys_Mindlin()]),
    triax,
    PyRunner(iterPeriod=P["print_every"], command="record()", dead=True, label="rec"),
    NewtonIntegrator(damping=0.0),
]
O.dt = P["dt_s"]
out = {"yade_version": yade.config.version, "n_grains": len(sph), "dt_s": O.dt, "threads": getattr(O, "numThreads", None)}
def state():
    f = [O.forces.f(i) for i in range(6)]
    x = [O.bodies[i].state.pos for i in range(6)]
    lx, ly, lz = x[1][0] - x[0][0], x[3][1] - x[2][1], x[5][2] - x[4][2]
    return {"step": O.iter, "height_m": lz, "volume_m3": lx * ly * lz,
            "sigma_xx_Pa": 0.5 * (f[1][0] - f[0][0]) / (ly * lz), "sigma_yy_Pa": 0.5 * (f[3][1] - f[2][1]) / (lx * lz),
            "sigma_zz_Pa": 0.5 * (f[5][2] - f[4][2]) / (lx * ly), "n_interactions": O.interactions.countReal()}
t0, c0 = time.time(), time.process_time()
O.run(P["consolidation_steps"], True)
out["consolidation_end"] = state()
setContactFriction(math.atan(P["friction"]))   # grains only: walls (not dynamic) keep 0
O.run(P["rest_steps"], True)
out["consolidated"] = state()
out["prep_wall_s"], out["prep_cpu_s"] = time.time() - t0, time.process_time() - c0
# shear: lateral walls at sigma3, axial strain rate on z
H0[0] = out["consolidated"]["height_m"]
triax.stressMask = 3
triax.goal1 = triax.goal2 = -s3
triax.goal3 = -P["rate_per_s"]
rec.dead = False
rec.iterLast = O.iter - P["print_every"]   # first record at the first shear step
it0 = O.iter
t0, c0 = time.time(), time.process_time()
O.run(P["shear_steps"], True)
out["shear_wall_s"], out["shear_cpu_s"] = time.time() - t0, time.process_time() - c0
out["shear_steps"] = O.iter - it0
out["shear_start_step"] = it0
record()
out["final"] = state()
out["history"] = rows
# contact-law check: the first grain-wall and grain-grain Hertz coefficients against LIGGGHTS'
chk = {}
for i in O.interactions:
    if not i.isReal:
        continue
    key = "wall" if i.id1 < 6 or i.id2 < 6 else "grain"
    if key in chk:
        continue
    g = i.geom
    chk[key] = {"refR1": g.refR1, "refR2": g.refR2, "kno": i.phys.kno, "kso": i.phys.kso,
                "betan": i.phys.betan, "betas": i.phys.betas, "tan_friction": i.phys.tangensOfFrictionAngle}
    if len(chk) == 2:
        break
out["contact_check"] = chk
json.dump(out, open(P["out"], "w"))
print("YADE_DONE", out["shear_steps"], out["shear_wall_s"])
'''


def yade_cell(exe: str, st: Any, idx: int, s3: float, run_dir: Path, cloud: pd.DataFrame, use_en: bool,
              avoid_ratcheting: bool = False) -> tuple[dict[str, Any], pd.DataFrame]:
    from regomech.experiments.decks import neighbor_skin_m
    from regomech.experiments.triaxial import cell_study

    plan = plan_cell(st, idx, s3, 1)
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    c = st.contact
    e = c.restitution
    beta = liggghts_beta(e)
    ip2 = {"en": e, "es": e} if use_en else {"betan": beta, "betas": beta}
    params = {
        "width_m": plan.width_m, "height_m": plan.height_m, "sigma3_Pa": s3,
        "young_Pa": c.youngs_modulus_Pa, "poisson": c.poisson_ratio, "density_kgm3": st.grains.density_kgm3,
        # Yade's box-sphere contact takes R* = r/2 (refR1 = the sphere's radius), LIGGGHTS' wall R* = r:
        # a wall modulus (1 + sqrt 2) E gives Yade's wall contact LIGGGHTS' Hertz coefficient
        # 4/3 E*/(...) sqrt(R*) (checked in the output's contact_check); walls are frictionless,
        # so their shear stiffness does not matter.
        "wall_young_Pa": (1.0 + math.sqrt(2.0)) * c.youngs_modulus_Pa,
        "friction": c.friction, "consolidation_friction": st.triaxial.consolidation_friction or 0.0,
        "ip2": ip2, "dt_s": plan.dt_s, "skin_m": neighbor_skin_m(cell_study(st)),
        # Yade's wall step is low-pass filtered, d_k = (1 - stressDamping) t_k + 0.8 d_{k-1} with |t_k| <= max_vel dt,
        # so a saturated wall moves at (1 - stressDamping)/0.2 max_vel: scale max_vel so that it is regomech's vel_max
        "yade_max_vel_ms": st.triaxial.servo.vel_max_ms * (1.0 - 0.8) / (1.0 - YADE_STRESS_DAMPING),
        "rate_per_s": st.triaxial.axial_strain_rate_per_s,
        "consolidation_steps": plan.consolidation_steps, "rest_steps": plan.rest_steps,
        "shear_steps": plan.shear_steps, "print_every": plan.print_every,
        "stress_damping": YADE_STRESS_DAMPING,
        # False: the relative velocity at a contact uses the contact-point arms r - delta/2, as
        # LIGGGHTS does (surface model default) and as Yade's Mindlin law does for its torques;
        # Yade's default (True) uses the full radii for the velocity only
        "avoid_ratcheting": avoid_ratcheting,
        "cloud": cloud[["x", "y", "z", "radius"]].to_numpy().tolist(),
        "out": str(run_dir / "yade_out.json"),
    }
    (run_dir / "params.json").write_text(json.dumps(params))
    script = run_dir / "triax_yade.py"
    script.write_text(YADE_SCRIPT)
    la0 = C.loadavg()
    t0 = time.monotonic()
    with open(run_dir / "yade_screen.txt", "w") as fh:
        r = subprocess.run([exe, "-j1", "-n", "-x", str(script), str(run_dir / "params.json")], stdout=fh,
                           stderr=subprocess.STDOUT, cwd=run_dir, env=_yade_env(), timeout=3 * 3600)
    wall = time.monotonic() - t0
    if r.returncode != 0 or not (run_dir / "yade_out.json").is_file():
        tail = (run_dir / "yade_screen.txt").read_text(errors="replace")[-1500:]
        raise RuntimeError(f"yade failed (rc {r.returncode}) in {run_dir}:\n{tail}")
    out = json.loads((run_dir / "yade_out.json").read_text())
    hist = pd.DataFrame(out.pop("history"), columns=list(HISTORY_COLUMNS))
    hist = hist.drop_duplicates("step", keep="first").reset_index(drop=True)
    solid = float(np.sum(4.0 / 3.0 * math.pi * cloud["radius"].to_numpy() ** 3))
    curve = shear_curve(hist, plan, st, solid)
    n, steps = out["n_grains"], out["shear_steps"]
    rec = {
        "code": "yade",
        "sigma3_Pa": s3,
        "n_grains": n,
        "dt_s": out["dt_s"],
        "steps": {"consolidation": plan.consolidation_steps, "rest": plan.rest_steps, "shear": steps,
                  "print_every": plan.print_every},
        "loop_s": out["shear_wall_s"],
        "shear_wall_s": out["shear_wall_s"],
        "shear_cpu_s": out["shear_cpu_s"],
        "us_per_particle_step": 1e6 * out["shear_wall_s"] / (n * steps),
        "cpu_us_per_particle_step": 1e6 * out["shear_cpu_s"] / (n * steps),
        "cpu_share": out["shear_cpu_s"] / out["shear_wall_s"],
        "prep_wall_s": out["prep_wall_s"],
        "process_wall_s": wall,
        "yade_version": out["yade_version"],
        "threads": out["threads"],
        "ip2": ip2,
        "avoid_granular_ratcheting": avoid_ratcheting,
        "wall_young_Pa": params["wall_young_Pa"],
        "contact_check": out["contact_check"],
        "consolidated": out["consolidated"],
        "consolidation_end": out["consolidation_end"],
        "load_before": la0,
        "load_after": C.loadavg(),
        **peak_of(curve),
        "curve": coarse_curve(curve),
    }
    return rec, curve


# ------------------------------------------------------------------ main


def main(argv: list[str] | None = None) -> int:
    p = C.mode_from_argv(argv, __doc__.splitlines()[0])
    p.add_argument("--no-variant", action="store_true",
                   help="skip the single Yade run per sigma3 with Yade's default avoidGranularRatcheting=True")
    p.add_argument("--yade-en", action="store_true",
                   help="Yade damping from en/es (Thornton 2013 fit) instead of LIGGGHTS' restitution-to-damping formula")
    args = p.parse_args(argv)
    mode = "quick" if args.quick else "full" if args.full else "default"
    m = MODES[mode]
    repeats = args.repeats or m["repeats"]
    t_start = time.monotonic()
    machine = C.machine()
    exe, yver = ensure_yade()
    machine["yade"] = yver
    print(f"# peer_triaxial ({mode}): Yade {yver} vs regomech/LIGGGHTS\n\n{C.machine_line(machine)}, Yade {yver}\n",
          flush=True)
    st = bench_study(mode)
    pressures = m["run_pressures"]
    cloud, plan0 = prepare_cloud(st, pressures[0])
    print(f"  specimen: {len(cloud)} grains (expected {plan0.expected_grains}), dt {plan0.dt_s:.6g} s, "
          f"steps {plan0.consolidation_steps} + {plan0.rest_steps} + {plan0.shear_steps} (shear)", flush=True)

    curves: dict[str, dict[float, pd.DataFrame]] = {"regomech": {}, "yade": {}}
    cases = []
    for s3 in pressures:
        cases += [f"regomech s3={s3:g}", f"yade s3={s3:g}"]

    def fn(case: str, r: int) -> dict[str, Any]:
        code, s = case.split(" s3=")
        s3 = float(s)
        idx = pressures.index(s3) + 1
        run_dir = PEER / st.name / f"r{r}" / f"{code}_s{int(s3)}"
        if code == "regomech":
            rec, curve = regomech_cell(st, idx, s3, run_dir, cloud)
        else:
            rec, curve = yade_cell(exe, st, idx, s3, run_dir, cloud, args.yade_en)
        rec["round"] = r
        curves[code].setdefault(s3, curve)
        print(f"      {case}: {rec['n_grains']} grains, peak phi {rec['phi_peak_deg']:.2f} deg at "
              f"eps_a {rec['peak_axial_strain']:.3f}, consolidated solid fraction "
              f"{rec['consolidated_solid_fraction']:.3f}", flush=True)
        return rec

    runs = C.interleave(cases, repeats, fn)

    # one run per sigma3 of Yade with its default contact kinematics (friction angle only, not timed)
    variant: dict[str, Any] = {}
    if mode != "quick" and not args.no_variant:
        print("\n  variant: Yade with Ig2_Sphere_Sphere_ScGeom(avoidGranularRatcheting=True) (Yade's default)", flush=True)
        vcurves = {}
        for s3 in pressures:
            try:
                rec, curve = yade_cell(exe, st, pressures.index(s3) + 1, s3, PEER / st.name / f"variant_yade_ratchet_s{int(s3)}",
                                       cloud, args.yade_en, avoid_ratcheting=True)
            except Exception as err:  # keep the main figures
                variant[f"{s3:g}"] = {"error": f"{type(err).__name__}: {str(err)[:300]}"}
                continue
            variant[f"{s3:g}"] = rec
            vcurves[s3] = curve
            print(f"      yade (ratcheting fix on) s3={s3:g}: peak phi {rec['phi_peak_deg']:.2f} deg at eps_a "
                  f"{rec['peak_axial_strain']:.3f}, {rec['us_per_particle_step']:.3f} us/particle/step", flush=True)
        if len(vcurves) >= 2:
            states = extract_states(pd.concat(list(vcurves.values()), ignore_index=True))
            variant["mohr_coulomb_peak"] = {k: fit_states(states, "peak", k).to_dict() for k in ("free", "zero")}

    rows, ratio_rows = [], []
    for s3 in pressures:
        for code in ("regomech", "yade"):
            rr = [x for x in runs[f"{code} s3={s3:g}"] if "error" not in x]
            if not rr:
                rows.append({"code": code, "s3": s3 / 1e3, "error": runs[f"{code} s3={s3:g}"][0].get("error")})
                continue
            a = rr[0]
            rows.append({
                "code": code, "s3": s3 / 1e3, "grains": a["n_grains"], "dt": a["dt_s"], "steps": a["steps"]["shear"],
                "wall": C.stats(x["us_per_particle_step"] for x in rr)["median"],
                "cpu": C.stats(x.get("cpu_us_per_particle_step") for x in rr)["median"],
                "share": C.stats(x.get("cpu_share") for x in rr)["median"],
                "phi": a["phi_peak_deg"], "eps": a["peak_axial_strain"], "sf": a["consolidated_solid_fraction"],
                "lat": 100 * a["lateral_stress_error_mean"],
                "phi_spread": max(x["phi_peak_deg"] for x in rr) - min(x["phi_peak_deg"] for x in rr),
            })
        w = C.paired_ratios(runs, f"yade s3={s3:g}", f"regomech s3={s3:g}")
        cp = C.paired_ratios(runs, f"yade s3={s3:g}", f"regomech s3={s3:g}", key="cpu_us_per_particle_step")
        ratio_rows.append({"s3": s3 / 1e3, "wall": w["median"], "wmin": w["min"], "wmax": w["max"], "n": w["n"],
                           "cpu": cp["median"], "cmin": cp["min"], "cmax": cp["max"]})

    fits: dict[str, Any] = {}
    if len(pressures) >= 2:
        for code in ("regomech", "yade"):
            if len(curves[code]) < 2:
                continue
            states = extract_states(pd.concat(list(curves[code].values()), ignore_index=True))
            fits[code] = {mode_: fit_states(states, "peak", mode_).to_dict() for mode_ in ("free", "zero")}

    print("\n## Per test (shear phase timed; medians over rounds)\n")
    print(C.table(rows, [("code", "code", ""), ("s3", "sigma3 kPa", "g"), ("grains", "grains", "d"), ("dt", "dt s", ".4g"),
                         ("steps", "shear steps", "d"), ("wall", "wall us/particle/step", ".3f"),
                         ("cpu", "CPU us/particle/step", ".3f"), ("share", "CPU/wall", ".2f"),
                         ("phi", "peak phi deg", ".2f"), ("eps", "eps_a at peak", ".3f"),
                         ("sf", "solid fraction at shear start", ".3f"), ("lat", "mean lateral stress error %", "+.2f")]))
    vrows = [{"s3": float(k) / 1e3, "phi": v["phi_peak_deg"], "eps": v["peak_axial_strain"], "wall": v["us_per_particle_step"]}
             for k, v in variant.items() if k != "mohr_coulomb_peak" and "error" not in v]
    if vrows:
        print("\n## Variant: Yade with avoidGranularRatcheting=True (its default), one run each\n")
        print(C.table(vrows, [("s3", "sigma3 kPa", "g"), ("phi", "peak phi deg", ".2f"), ("eps", "eps_a at peak", ".3f"),
                              ("wall", "wall us/particle/step", ".3f")]))
    print("\n## Yade / regomech, time per particle-step (per-round ratios)\n")
    print(C.table(ratio_rows, [("s3", "sigma3 kPa", "g"), ("wall", "wall ratio", ".2f"), ("wmin", "min", ".2f"),
                               ("wmax", "max", ".2f"), ("cpu", "CPU ratio", ".2f"), ("cmin", "min", ".2f"),
                               ("cmax", "max", ".2f"), ("n", "rounds", "d")]))
    if fits:
        print("\n## Mohr-Coulomb fit of the peaks\n")
        frows = []
        items = list(fits.items())
        if "mohr_coulomb_peak" in variant:
            items.append(("yade, avoidGranularRatcheting=True", variant["mohr_coulomb_peak"]))
        for code, f in items:
            frows.append({"code": code, "phi": f["free"]["friction_angle_deg"], "c": f["free"]["cohesion_Pa"],
                          "phi0": f["zero"]["friction_angle_deg"], "r2": f["zero"]["r_squared"]})
        print(C.table(frows, [("code", "code", ""), ("phi", "phi deg (c free)", ".2f"), ("c", "c Pa", ".0f"),
                              ("phi0", "phi deg (c = 0)", ".2f"), ("r2", "R^2 (c = 0)", ".4f")]))

    result = {
        "machine": machine,
        "mode": mode,
        "repeats": repeats,
        "setup": {
            "study": "studies/triaxial_jsc1a.toml with contact.rolling_model = off, rolling_friction 0",
            "sample_width_m": m["width_m"], "max_axial_strain": m["max_axial_strain"],
            "consolidation_s": m["consolidation_s"], "pressures_Pa": pressures,
            "grains": len(cloud), "dt_s": plan0.dt_s,
            "steps": {"consolidation": plan0.consolidation_steps, "rest": plan0.rest_steps, "shear": plan0.shear_steps,
                      "print_every": plan0.print_every},
            "yade_damping": "en/es (Thornton 2013)" if args.yade_en else
            f"betan = betas = {liggghts_beta(st.contact.restitution):.6f} (LIGGGHTS' hertz damping for e = {st.contact.restitution})",
            "yade_wall_young_Pa": (1.0 + math.sqrt(2.0)) * st.contact.youngs_modulus_Pa,
        },
        "table": rows,
        "ratios_yade_over_regomech": ratio_rows,
        "mohr_coulomb_peak": fits,
        "variant_yade_avoid_granular_ratcheting": variant,
        "runs": runs,
        "total_wall_s": time.monotonic() - t_start,
    }
    path = C.write_results("peer_triaxial_quick" if mode == "quick" else
                           "peer_triaxial_full" if mode == "full" else "peer_triaxial", result)
    print(f"\nwrote {path.relative_to(C.REPO)} ({result['total_wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
