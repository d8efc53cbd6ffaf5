"""Helpers shared by the bench scripts: machine record, cached beds, timed engine runs, tables.

Every figure the benches report is a *ratio* of cases measured in the same invocation,
interleaved and repeated (the machine is shared and absolute timings are noisy), together
with the machine it ran on. Engine runs go through :class:`regomech.engine.liggghts.Engine` with a
small wrapper executable that records each rank's CPU time and peak RSS (``os.wait4``),
so the wall time (LIGGGHTS' ``Loop time``) and the CPU time of the same run are both kept.
"""
from __future__ import annotations

import json
import math
import os
import platform
import re
import shutil
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from regomech.study.models import Study  # noqa: E402
from regomech.study.load import read_study_dict, study_from_dict  # noqa: E402
from regomech.engine.liggghts import Engine  # noqa: E402
from regomech.errors import EngineError  # noqa: E402
from regomech.io import read_log  # noqa: E402

BENCH = REPO / "bench"
OUT = BENCH / "out"  # scratch: beds, runs, generated files (git-ignored)
RESULTS = BENCH / "results"  # small JSON figures (committed)
STUDIES = REPO / "studies"
# generated wheel meshes go to the bench's scratch directory, not the package's cache
os.environ.setdefault("REGOMECH_MESH_DIR", str(OUT / "meshes"))

# ------------------------------------------------------------------ machine record


def loadavg() -> list[float]:
    try:
        return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return [float("nan")] * 3


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> dict[str, Any]:
    """What the figures ran on: cores, CPU model, memory, load at start, engine version."""
    mem_kb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem_kb = int(line.split()[1])
    except OSError:
        pass
    try:
        version = make_engine(1).version()
    except EngineError as err:
        version = f"unavailable ({err})"
    return {
        "nproc": os.cpu_count(),
        "affinity_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "cpu_model": cpu_model(),
        "mem_total_GiB": round(mem_kb / 2**20, 1) if mem_kb else None,
        "loadavg_at_start": loadavg(),
        "liggghts": version,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def machine_line(m: Mapping[str, Any]) -> str:
    la = ", ".join(f"{x:.2f}" for x in m["loadavg_at_start"])
    return f"{m['nproc']} cores ({m['cpu_model']}), {m['mem_total_GiB']} GiB, load average at start {la}, LIGGGHTS {m['liggghts']}"


# ------------------------------------------------------------------ studies


def deep_merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


def study(base: str | dict[str, Any], **overrides: Any) -> Study:
    """A study from a TOML in ``studies/`` (name without suffix) or a dict, deep-merged with overrides."""
    data = read_study_dict(STUDIES / f"{base}.toml") if isinstance(base, str) else dict(base)
    return study_from_dict(deep_merge(data, overrides), source=f"bench:{base if isinstance(base, str) else 'dict'}")


# ------------------------------------------------------------------ engine with rusage

_WRAPPER = '''#!{python}
"""bench wrapper: run LIGGGHTS, record this rank's CPU time and peak RSS (os.wait4)."""
import json, os, subprocess, sys, time
t0 = time.monotonic()
p = subprocess.Popen([{exe!r}] + sys.argv[1:])
_, status, ru = os.wait4(p.pid, 0)
rc = os.waitstatus_to_exitcode(status)
if "-h" not in sys.argv[1:]:
    rec = {{"pid": p.pid, "utime_s": ru.ru_utime, "stime_s": ru.ru_stime, "maxrss_kB": ru.ru_maxrss,
            "wall_s": time.monotonic() - t0, "rc": rc,
            "rank": os.environ.get("OMPI_COMM_WORLD_RANK", "0")}}
    with open("rusage.%d.json" % p.pid, "w") as fh:
        json.dump(rec, fh)
sys.exit(rc if rc >= 0 else 128 - rc)
'''


def liggghts_executable() -> str:
    exe = os.environ.get("REGOMECH_LIGGGHTS") or shutil.which("liggghts") or "/usr/bin/liggghts"
    return exe


def wrapper_path() -> Path:
    """An executable that runs LIGGGHTS and records rusage; rewritten if the engine path changes."""
    path = OUT / "bin" / "liggghts-rusage"
    text = _WRAPPER.format(python=sys.executable, exe=liggghts_executable())
    if not path.is_file() or path.read_text() != text:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        path.chmod(0o755)
    return path


def make_engine(ranks: int, rusage: bool = True, walltime_s: float = 3 * 3600.0) -> Engine:
    exe = str(wrapper_path()) if rusage else liggghts_executable()
    return Engine(executable=exe, ranks=ranks, walltime_s=walltime_s)


# ------------------------------------------------------------------ beds (cached fills)


def ensure_bed(st: Study, ranks: int = 1, quiet: bool = False, engine: Engine | None = None) -> Path:
    """A finished fill of ``st`` under bench/out/beds/<name>_<fill_key>/fill, made once and reused."""
    from regomech.experiments.fill import fill_key, load_bed, run_fill

    key = fill_key(st)
    base = OUT / "beds" / f"{st.name}_{key}"
    bed_dir = base / "fill"
    try:
        bed = load_bed(bed_dir)
        if bed.get("fill_key") == key:
            return bed_dir
    except EngineError:
        pass
    if not quiet:
        print(f"  filling bed {base.name} ({ranks} rank{'s' if ranks > 1 else ''}) ...", flush=True)
    t0 = time.monotonic()
    run_fill(st, base, engine or make_engine(ranks, rusage=False))
    if not quiet:
        b = load_bed(bed_dir)
        print(f"  bed {base.name}: {b['n_grains']} grains, {b['bulk_density_kgm3']:.0f} kg/m3, "
              f"filled in {time.monotonic() - t0:.0f} s", flush=True)
    return bed_dir


def link_restart(run_dir: Path, bed_dir: Path, name: str = "bed.restart") -> None:
    link = run_dir / name
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to((Path(bed_dir) / name).resolve())


# ------------------------------------------------------------------ log extras

_LOOP = re.compile(r"^Loop time of\s+(\S+)\s+on\s+(\d+)\s+procs?\s+for\s+(\d+)\s+steps")
_PART = re.compile(r"^(Pair|Neigh|Comm|Outpt|Modify|Other)\s+time \(%\) = (\S+) \((\S+)\)")


def loop_breakdowns(log: Path) -> list[dict[str, float]]:
    """Per ``run``: the timing breakdown (seconds) that follows each ``Loop time`` line."""
    out: list[dict[str, float]] = []
    cur: dict[str, float] | None = None
    for line in Path(log).read_text(errors="replace").splitlines():
        m = _LOOP.match(line)
        if m:
            cur = {"loop_s": float(m.group(1)), "n_steps": int(m.group(3))}
            out.append(cur)
            continue
        m = _PART.match(line)
        if m and cur is not None:
            cur[m.group(1).lower() + "_s"] = float(m.group(2))
    return out


# ------------------------------------------------------------------ timed runs


def run_deck(
    deck: Path,
    ranks: int,
    *,
    timed_steps: int | None = None,
    n_particles: int | None = None,
    check: bool = True,
    allow: Sequence[str] = (),
    walltime_s: float = 3 * 3600.0,
) -> dict[str, Any]:
    """Run ``deck`` (its directory is the run directory) and time the run section of
    ``timed_steps`` steps (the last such ``run``; default: the longest).

    Returns loop wall time, microseconds per particle per step, the timing breakdown,
    per-rank CPU time and peak RSS, neighbour/dangerous builds and load averages.
    With ``check=False`` an engine run that reports problems (dangerous builds, lost atoms)
    is kept and its figures returned with ``problems`` set.
    """
    deck = Path(deck)
    for old in [*deck.parent.glob("rusage.*.json"), *deck.parent.glob("cpu_mark*.stat")]:
        old.unlink()
    if timed_steps is not None:
        deck.write_text(mark_cpu(deck.read_text(), timed_steps))
    eng = make_engine(ranks, walltime_s=walltime_s)
    la0 = loadavg()
    t0 = time.monotonic()
    problem = None
    try:
        eng.run(deck, allow_patterns=allow)
    except EngineError as err:
        if check or not (deck.parent / "log.liggghts").is_file():
            raise
        problem = str(err).splitlines()[0]
    wall = time.monotonic() - t0
    log = read_log(deck.parent / "log.liggghts")
    idx = [i for i, n in enumerate(log.n_steps) if n is not None]
    if not idx:
        raise EngineError(f"{deck}: no completed run in the log")
    if timed_steps is not None:
        match = [i for i in idx if log.n_steps[i] == timed_steps]
        if not match:
            raise EngineError(f"{deck}: no run of {timed_steps} steps in the log (runs: {log.n_steps})")
        k = match[-1]
    else:
        k = max(idx, key=lambda i: log.n_steps[i] or 0)
    bd = loop_breakdowns(deck.parent / "log.liggghts")
    # the breakdown list and read_log's runs line up on completed runs (same Loop lines)
    loops = [b for b in bd]
    brk = {}
    for b in loops:
        if abs(b["loop_s"] - (log.loop_time_s[k] or -1)) <= 1e-9 * max(1.0, b["loop_s"]) and b["n_steps"] == log.n_steps[k]:
            brk = b
    n_atoms = log.n_atoms[k] or 0
    npart = n_particles or n_atoms
    steps = log.n_steps[k] or 0
    loop_s = float(log.loop_time_s[k] or float("nan"))
    seg_cpu = segment_cpu_s(deck.parent)
    ranks_ru = []
    for f in sorted(deck.parent.glob("rusage.*.json")):
        try:
            ranks_ru.append(json.loads(f.read_text()))
        except (OSError, ValueError):
            pass
    return {
        "deck": str(deck.relative_to(REPO)) if deck.is_relative_to(REPO) else str(deck),
        "ranks": ranks,
        "steps": steps,
        "n_atoms": n_atoms,
        "n_particles": npart,
        "loop_s": loop_s,
        "us_per_particle_step": 1e6 * loop_s / (npart * steps) if npart and steps else float("nan"),
        "breakdown_s": {k2: v for k2, v in brk.items() if k2.endswith("_s") and k2 != "loop_s"},
        "neighbor_builds": log.neighbor_builds[k],
        "dangerous_builds": log.dangerous_builds[k],
        "process_wall_s": wall,
        "cpu_s": sum(r["utime_s"] + r["stime_s"] for r in ranks_ru) if ranks_ru else None,
        # CPU time of rank 0 during the timed run only (read from /proc at its start and end):
        # insensitive to time the process spent descheduled on a shared machine
        "segment_cpu_s": seg_cpu,
        "cpu_us_per_particle_step": 1e6 * seg_cpu / (npart * steps) if seg_cpu and npart and steps else None,
        "cpu_share": seg_cpu / loop_s if seg_cpu and loop_s else None,
        "maxrss_MiB": max(r["maxrss_kB"] for r in ranks_ru) / 1024 if ranks_ru else None,
        "maxrss_sum_MiB": sum(r["maxrss_kB"] for r in ranks_ru) / 1024 if ranks_ru else None,
        "load_before": la0,
        "load_after": loadavg(),
        "problem": problem,
    }


_MARK = 'shell cat "/proc/$PPID/stat" > cpu_mark{k}.stat'


def mark_cpu(text: str, n: int) -> str:
    """Bracket the last ``run n`` with shell commands that copy the engine's /proc stat (rank 0)."""
    if "cpu_mark0.stat" in text:
        return text
    lines = text.splitlines()
    idx = [i for i, ln in enumerate(lines) if ln.strip() == f"run {n}"]
    if not idx:
        return text
    k = idx[-1]
    lines = lines[:k] + [_MARK.format(k=0), lines[k], _MARK.format(k=1)] + lines[k + 1:]
    return "\n".join(lines) + "\n"


def _proc_cpu(path: Path) -> float | None:
    try:
        rest = path.read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(rest[11]) + int(rest[12])) / os.sysconf("SC_CLK_TCK")


def segment_cpu_s(run_dir: Path) -> float | None:
    a, b = _proc_cpu(run_dir / "cpu_mark0.stat"), _proc_cpu(run_dir / "cpu_mark1.stat")
    return b - a if a is not None and b is not None else None


def interleave(
    cases: Sequence[str], repeats: int, fn: Callable[[str, int], dict[str, Any]], verbose: bool = True
) -> dict[str, list[dict[str, Any]]]:
    """Run every case ``repeats`` times, interleaved (round r starts at case r mod n), so slow
    phases of a shared machine fall on all cases alike."""
    out: dict[str, list[dict[str, Any]]] = {c: [] for c in cases}
    n = len(cases)
    for r in range(repeats):
        order = [cases[(r + i) % n] for i in range(n)]
        for c in order:
            la = loadavg()
            try:
                rec = fn(c, r)
            except Exception as err:  # keep the other cases: record the failure
                rec = {"error": f"{type(err).__name__}: {str(err).splitlines()[0][:300]}", "load_before": la}
                print(f"  [{r + 1}/{repeats}] {c:<28} FAILED: {rec['error']}", flush=True)
                out[c].append(rec)
                continue
            out[c].append(rec)
            if verbose:
                us = rec.get("us_per_particle_step", float("nan"))
                cpu = rec.get("cpu_us_per_particle_step") or float("nan")
                print(f"  [{r + 1}/{repeats}] {c:<28} loop {rec.get('loop_s', float('nan')):8.2f} s  "
                      f"{us:6.3f} us/particle/step (wall)  {cpu:6.3f} (cpu)  load {rec['load_before'][0]:.2f}",
                      flush=True)
    return out


def stats(values: Iterable[float]) -> dict[str, float]:
    v = [float(x) for x in values if isinstance(x, (int, float)) and math.isfinite(float(x))]
    if not v:
        return {"median": float("nan"), "min": float("nan"), "max": float("nan"), "n": 0, "spread": float("nan")}
    med = statistics.median(v)
    return {"median": med, "min": min(v), "max": max(v), "n": len(v),
            "spread": (max(v) - min(v)) / med if med else float("nan")}


def paired_ratios(
    runs: Mapping[str, list[dict[str, Any]]], case: str, ref: str, key: str = "us_per_particle_step"
) -> dict[str, float]:
    """Ratio case/ref computed per round (each round's two runs were close in time), summarised."""
    a, b = runs[case], runs[ref]
    rat = [x[key] / y[key] for x, y in zip(a, b) if x.get(key) and y.get(key)]
    return stats(rat)


# ------------------------------------------------------------------ output


def fmt(v: Any, spec: str = ".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        return format(v, spec)
    return str(v)


def table(rows: Sequence[Mapping[str, Any]], columns: Sequence[tuple[str, str, str]]) -> str:
    """A Markdown table; ``columns`` are (key, header, format spec)."""
    head = "| " + " | ".join(h for _, h, _ in columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    lines = [head, sep]
    for r in rows:
        lines.append("| " + " | ".join(fmt(r.get(k), s) for k, _, s in columns) + " |")
    return "\n".join(lines)


def write_results(name: str, data: Mapping[str, Any], mode: str | None = None) -> Path:
    """Write ``bench/results/<name>.json`` (``<name>_quick.json`` for ``mode == "quick"``).

    With a ``mode`` (the scripts' closing call) the path written is also printed.
    """
    from regomech.util import write_json_atomic

    path = RESULTS / f"{name}{'_quick' if mode == 'quick' else ''}.json"
    write_json_atomic(path, data)
    if mode is not None:
        print(f"\nwrote {path.relative_to(REPO)}", flush=True)
    return path


def mode_from_argv(argv: Sequence[str] | None = None, description: str = "") -> Any:
    import argparse

    p = argparse.ArgumentParser(description=description)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="about 1-2 minutes: small sizes, fewer repeats")
    g.add_argument("--full", action="store_true", help="bigger sizes and more repeats")
    p.add_argument("--repeats", type=int, default=None, help="override the number of interleaved repeats")
    return p


# ------------------------------------------------------------------ wheel decks and bare beds


def bare_from_wheel(text: str, n: int, warm: int = 100, extra: Sequence[str] = ()) -> str:
    """A rendered wheel deck cut after the integrator (restart, pair, materials, gravity, walls,
    nve/sphere), then ``run warm`` and ``run n``: the engine's limit for the bed's physics.
    ``extra`` lines (dumps, fixes) go before the runs."""
    lines = text.splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.startswith("fix integr"))
    head = lines[: k + 1]
    head += [
        "# --- bare bed: the engine's limit for this physics (no mesh, no variables, no prints)",
        "thermo_style custom step atoms ke cpu",
        f"thermo       {max(n, 1)}",
        "thermo_modify lost ignore norm no",
        *extra,
    ]
    if warm:
        head.append(f"run {warm}")
    head.append(f"run {n}")
    return "\n".join(head) + "\n"


def wheel_deck(base: Mapping[str, Any], bed_dir: Path, run_dir: Path, ranks: int, warm: int, n: int,
               over: Mapping[str, Any] | None = None) -> tuple[Path, Any]:
    """Render the package's wheel deck for ``base`` + ``over`` with a settle phase of ``warm``
    steps and a dig of ``n`` steps into a fresh ``run_dir``; returns (deck path, plan)."""
    from regomech.experiments.fill import load_bed
    from regomech.experiments.wheel import plan_wheel, write_wheel_inputs

    dt = study(dict(base)).dt_s("wheel")
    d = deep_merge(dict(base), {"wheel": {"settle_s": warm * dt, "dig_s": n * dt, "render": False}})
    st = study(deep_merge(d, over or {}))
    plan = plan_wheel(st, load_bed(bed_dir), ranks)
    if plan.settle_steps != warm or plan.dig_steps != n:
        raise RuntimeError(f"wheel deck step counts {plan.settle_steps}/{plan.dig_steps}, wanted {warm}/{n}")
    if run_dir.exists():
        shutil.rmtree(run_dir)
    return write_wheel_inputs(plan, st, run_dir, bed_dir), plan


REFERENCE_FILL = REPO / "runs" / "mer_wheel_jsc1a" / "fill"


def reference_dict() -> dict[str, Any]:
    return read_study_dict(STUDIES / "mer_wheel_jsc1a.toml")


def reduced_reference(length: float, width: float, height: float, name: str) -> dict[str, Any]:
    """The reference study's grains, contact, wheel and step on a smaller bed poured as is
    (no density calibration: one fill instead of several)."""
    d = reference_dict()
    d["name"] = name
    d["bed"] = {**d["bed"], "length_m": length, "width_m": width, "fill_height_m": height,
                "box_height_m": 0.42, "settle_max_s": 2.0}
    d["bed"].pop("target_bulk_density_kgm3", None)
    d["bed"].pop("compaction", None)
    d["engine"] = {"ranks": 1}
    return d


def reference_bed_if_present() -> tuple[dict[str, Any], Path] | None:
    """The reference study's own fill (runs/mer_wheel_jsc1a/fill) when it matches the study."""
    from regomech.experiments.fill import fill_key, load_bed

    ref = reference_dict()
    try:
        bed = load_bed(REFERENCE_FILL)
    except EngineError:
        return None
    st = study(ref)
    if bed.get("fill_key") == fill_key(st):
        return ref, REFERENCE_FILL
    # the package may have gained study fields since the fill (a different key, the same bed):
    # accept the fill when every fill input it recorded equals the current study's
    from regomech.experiments.fill import fill_inputs

    try:
        old = json.loads((REFERENCE_FILL / "study.json").read_text())
    except (OSError, ValueError):
        return None
    old_inputs = {k: old.get(k) for k in ("gravity", "grains", "contact", "bed", "timestep")}
    old_inputs["ranks"] = old.get("engine", {}).get("ranks")
    return (ref, REFERENCE_FILL) if _subset_equal(old_inputs, fill_inputs(st)) else None


def _subset_equal(old: Any, new: Any) -> bool:
    """Every key of ``old`` is in ``new`` with an equal value (dicts compared recursively)."""
    if isinstance(old, dict) and isinstance(new, dict):
        return all(k in new and _subset_equal(v, new[k]) for k, v in old.items())
    return old == new


def bed_grains(bed_dir: Path) -> int:
    from regomech.experiments.fill import load_bed

    b = load_bed(bed_dir)
    return int(b.get("n_spheres", b["n_grains"]))
