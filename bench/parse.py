"""Parsing throughput of regomech.io on big files that real LIGGGHTS runs wrote.

Inputs (generated once into bench/out/parse/, reused while they exist):

- ``bed.dump``: a settled bed dumped every 5 steps with 16 columns (id type x y z vx vy vz
  fx fy fz omegax omegay omegaz radius mass) until the file passes ``--mb`` (default 100 MB);
- ``log.liggghts`` and ``avetime.txt``: a small pour (a few hundred grains) run with
  ``thermo 1`` (24 columns, ``%20.15g``) and a ``fix ave/time 1 1 1`` of 32 values written every
  step, until both files pass ``--mb``.

Rates (MB/s of file bytes, warm page cache, median of interleaved repeats):

- the limit: a plain read of the same bytes (``open().read()`` and ``np.fromfile(uint8)``);
- a text-to-float reference: pyarrow's CSV reader on the same rows (what a C parser attains);
- regomech: ``read_dump``, ``iter_dump_frames`` (all frames), ``read_log``, ``read_ave_time``;
  and ``read_dump`` / ``iter_dump_frames`` on ``bed.bin``, the same frames written by LIGGGHTS
  in its binary format (the package's default for time-series dumps, ``output.dump_format``);
- PyGran's reader (``pygran-analysis``, installed into a temporary venv under bench/out/) and a
  straightforward per-line Python parser written here (for log and ave/time, which PyGran
  does not read).

Peak memory of iterating frames vs reading the whole dump is measured in fresh subprocesses:
``ru_maxrss`` (includes the file pages mapped by mmap), the peak anonymous RSS sampled per
frame (``RssAnon``), and tracemalloc's peak.

Targets: regomech >= 10x PyGran and >= 1/3 of the plain-read rate. Against PyGran the binary
readers are compared in rows per second (PyGran reads the text dump of the same frames).
Run: ``.venv/bin/python bench/parse.py [--quick|--full]``
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import time
import venv
from pathlib import Path
from typing import Any, Callable

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import numpy as np  # noqa: E402

WORK = C.OUT / "parse"
DUMP_COLUMNS = "id type x y z vx vy vz fx fy fz omegax omegay omegaz radius mass"
PYGRAN_VENV = C.OUT / "pygran-venv"

# ------------------------------------------------------------------ inputs


def _bed() -> tuple[dict[str, Any], Path]:
    found = C.reference_bed_if_present()
    if found is not None:
        return found
    d = C.reduced_reference(0.34, 0.20, 0.06, "overhead_bed")
    return d, C.ensure_bed(C.study(d), ranks=1)


def make_dump(target_mb: float) -> Path:
    """The text dump (and the same frames in bed.bin, with its bed.bin.columns)."""
    path = _make_dump(target_mb)
    # a binary dump names no columns: regomech reads them from <file>.columns (written after
    # the run, whose directory the deck writer may have recreated)
    path.with_suffix(".bin.columns").write_text(DUMP_COLUMNS + "\n")
    return path


def _make_dump(target_mb: float) -> Path:
    path = WORK / "dump" / "bed.dump"
    if path.is_file() and path.stat().st_size >= target_mb * 1e6 and path.with_suffix(".bin").is_file():
        return path
    base, bed_dir = _bed()
    n = C.bed_grains(bed_dir)
    bytes_per_frame = n * 175.0  # about 11 characters per value at %g
    frames = int(math.ceil(1.05 * target_mb * 1e6 / bytes_per_frame))
    for _attempt in range(3):
        run_dir = WORK / "dump"
        deck, _ = C.wheel_deck(base, bed_dir, run_dir, 1, 10, 20)
        text = C.bare_from_wheel(deck.read_text(), 5 * frames, warm=0, extra=[
            f"dump dbed all custom 5 bed.dump {DUMP_COLUMNS}", "dump_modify dbed sort id",
            # the same frames in LIGGGHTS' binary dump format (file name ending in .bin)
            f"dump dbin all custom 5 bed.bin {DUMP_COLUMNS}", "dump_modify dbin sort id"])
        deck.write_text(text)
        print(f"  writing a {frames}-frame dump of {n} grains ...", flush=True)
        C.make_engine(1, rusage=False).run(deck)
        size = path.stat().st_size
        if size >= target_mb * 1e6:
            return path
        frames = int(math.ceil(frames * 1.1 * target_mb * 1e6 / size))
    raise RuntimeError("could not make the dump large enough")


LOG_DECK = """# bench: a small pour with thermo every step and fix ave/time every step
atom_style   granular
atom_modify  map array
boundary     f f f
newton       off
communicate  single vel yes
units        si
region       domain block -0.05 0.05 -0.05 0.05 0.0 0.3 units box
create_box   2 domain
pair_style gran model hertz tangential history
pair_coeff * *
timestep     2e-5
neighbor     0.002 bin
neigh_modify delay 0 every 1 check yes
fix m1 all property/global youngsModulus peratomtype 5e6 5e6
fix m2 all property/global poissonsRatio peratomtype 0.3 0.3
fix m3 all property/global coefficientRestitution peratomtypepair 2 0.3 0.3 0.3 0.3
fix m4 all property/global coefficientFriction peratomtypepair 2 0.5 0.5 0.5 0.0
fix gravi all gravity 9.81 vector 0.0 0.0 -1.0
fix wz all wall/gran model hertz tangential history primitive type 2 zplane 0.0
fix wx1 all wall/gran model hertz tangential history primitive type 2 xplane -0.05
fix wx2 all wall/gran model hertz tangential history primitive type 2 xplane 0.05
fix wy1 all wall/gran model hertz tangential history primitive type 2 yplane -0.05
fix wy2 all wall/gran model hertz tangential history primitive type 2 yplane 0.05
lattice      sc 0.011
region       cloud block -0.04 0.04 -0.04 0.04 0.01 0.12 units box
create_atoms 1 region cloud
set          group all diameter 0.008 density 2600
fix integr all nve/sphere
{variables}
fix avt all ave/time 1 1 1 {avevalues} file avetime.txt
thermo_style custom step atoms ke cpu {thermovalues}
thermo_modify lost ignore norm no format float %20.15g
thermo       1
run          {steps1}
run          {steps2}
"""


def make_log(target_mb: float) -> tuple[Path, Path]:
    run_dir = WORK / "log"
    log, ave = run_dir / "log.liggghts", run_dir / "avetime.txt"
    if log.is_file() and ave.is_file() and min(log.stat().st_size, ave.stat().st_size) >= target_mb * 1e6:
        return log, ave
    exprs = ["ke", "count(all)", "mass(all)", "xcm(all,x)", "xcm(all,y)", "xcm(all,z)", "vcm(all,x)",
             "vcm(all,y)", "vcm(all,z)", "bound(all,zmin)", "bound(all,zmax)", "bound(all,xmax)",
             "fcm(all,z)", "step*dt", "x[1]", "z[1]", "vz[1]", "x[2]", "z[2]", "vz[2]"]
    names = [f"q{i}" for i in range(len(exprs))]
    variables = "\n".join(f"variable {n} equal {e}" for n, e in zip(names, exprs))
    ave_names = names + [f"r{i}" for i in range(12)]
    variables += "\n" + "\n".join(f"variable r{i} equal v_q{i % len(names)}*1.{i:02d}" for i in range(12))
    steps = int(1.08 * target_mb * 1e6 / 290.0)  # ave/time rows ~294 B, thermo rows ~483 B
    run_dir.mkdir(parents=True, exist_ok=True)
    deck = run_dir / "log.in"
    for _attempt in range(3):
        deck.write_text(LOG_DECK.format(variables=variables, avevalues=" ".join(f"v_{n}" for n in ave_names),
                                        thermovalues=" ".join(f"v_{n}" for n in names),
                                        steps1=steps // 2, steps2=steps - steps // 2))
        print(f"  writing a {steps}-step log and ave/time file ...", flush=True)
        C.make_engine(1, rusage=False).run(deck)
        small = min(log.stat().st_size, ave.stat().st_size)
        if small >= target_mb * 1e6:
            break
        steps = int(steps * 1.05 * target_mb * 1e6 / small)
    return log, ave


# ------------------------------------------------------------------ readers


def plain_read(path: Path) -> int:
    with open(path, "rb") as fh:
        return len(fh.read())


def fromfile_read(path: Path) -> int:
    return int(np.fromfile(path, dtype=np.uint8).size)


def arrow_rows(path: Path) -> int:
    """Text-to-float reference: pyarrow's multithreaded C CSV reader on the same file, keeping
    the rows with the data's field count (dump headers and comments are skipped)."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    data = path.read_bytes()
    head = data[:200_000].split(b"\n")
    skip = 0
    if head[0].startswith(b"ITEM:"):
        cols = next(ln for ln in head if ln.startswith(b"ITEM: ATOMS")).split()[2:]
        first = head[head.index(next(ln for ln in head if ln.startswith(b"ITEM: ATOMS"))) + 1]
    else:
        while head[skip].startswith(b"#"):
            skip += 1
        first = head[skip]
        cols = first.split()
    ncol = len(cols)
    nfield = len(first.split(b" "))  # LIGGGHTS rows may end with a space: one empty field more
    names = [f"c{i}" for i in range(nfield)]
    t = pacsv.read_csv(
        pa.py_buffer(data),
        read_options=pacsv.ReadOptions(column_names=names, skip_rows=skip, block_size=16 << 20),
        parse_options=pacsv.ParseOptions(delimiter=" ", invalid_row_handler=lambda row: "skip"),
        convert_options=pacsv.ConvertOptions(column_types={f"c{i}": pa.float64() for i in range(ncol)},
                                             include_columns=names[:ncol]),
    )
    return t.num_rows


def binary_dump_rows(path: Path) -> int:
    """Reader of LIGGGHTS' binary ``dump custom`` (``*.bin``): per frame int64 step and atom count,
    int32 triclinic flag and 6 boundary flags, 6 (or 9) float64 box values, int32 columns and
    chunk count, then per chunk an int32 length and that many float64. All frames are
    concatenated into one float64 array (as read_dump builds one table)."""
    buf = np.fromfile(path, dtype=np.uint8)
    mv = memoryview(buf)
    pos, parts = 0, []
    size = len(buf)
    while pos < size:
        tri = int(np.frombuffer(mv[pos + 16:pos + 20], dtype=np.int32)[0])
        pos += 16 + 4 + 24 + (72 if tri else 48)
        ncol, nchunk = (int(x) for x in np.frombuffer(mv[pos:pos + 8], dtype=np.int32))
        pos += 8
        for _ in range(nchunk):
            n = int(np.frombuffer(mv[pos:pos + 4], dtype=np.int32)[0])
            pos += 4
            parts.append(np.frombuffer(mv[pos:pos + 8 * n], dtype=np.float64).reshape(-1, ncol))
            pos += 8 * n
    arr = np.concatenate(parts)
    return int(arr.shape[0])


def regomech_read_dump(path: Path) -> int:
    from regomech.io import read_dump

    return len(read_dump(path))


def regomech_iter_frames(path: Path) -> int:
    from regomech.io import iter_dump_frames

    n = 0
    for f in iter_dump_frames(path):
        n += f.n_atoms
    return n


def regomech_read_log(path: Path) -> int:
    from regomech.io import read_log

    return sum(len(r) for r in read_log(path).runs)


def regomech_read_ave_time(path: Path) -> int:
    from regomech.io import read_ave_time

    return len(read_ave_time(path))


def perline_dump(path: Path) -> int:
    """A straightforward per-line Python dump parser (the usual hand-written reader)."""
    rows = 0
    frames = []
    with open(path) as fh:
        while True:
            line = fh.readline()
            if not line:
                break
            if line.startswith("ITEM: TIMESTEP"):
                step = int(fh.readline())
                fh.readline()
                n = int(fh.readline())
                for _ in range(4):
                    fh.readline()
                cols = fh.readline().split()[2:]
                data = [[float(v) for v in fh.readline().split()] for _ in range(n)]
                frames.append((step, cols, np.array(data)))
                rows += n
                frames.clear()
    return rows


def perline_table(path: Path) -> int:
    """Per-line parser of a fix ave/time file: skip '#' lines, float() every field."""
    rows = []
    with open(path) as fh:
        for line in fh:
            if line.startswith("#"):
                continue
            rows.append([float(v) for v in line.split()])
    return len(np.array(rows))


def perline_log(path: Path) -> int:
    """Per-line log parser: rows between a 'Step ...' header and 'Loop time' become floats."""
    runs, cur = [], None
    with open(path, errors="replace") as fh:
        for line in fh:
            if cur is None:
                if line.lstrip().startswith("Step"):
                    cur = []
                continue
            if line.startswith("Loop time"):
                runs.append(np.array(cur))
                cur = None
                continue
            try:
                cur.append([float(v) for v in line.split()])
            except ValueError:
                pass
    return sum(len(r) for r in runs)


# ------------------------------------------------------------------ PyGran


def pygran_python() -> tuple[str | None, str]:
    """Python of a venv with pygran-analysis (created under bench/out on first use)."""
    py = PYGRAN_VENV / "bin" / "python"
    if not py.is_file():
        print("  installing pygran-analysis into a temporary venv (bench/out/pygran-venv) ...", flush=True)
        venv.create(PYGRAN_VENV, with_pip=True)
        p = subprocess.run([str(py), "-m", "pip", "install", "-q", "pygran-analysis"], capture_output=True, text=True)
        if p.returncode != 0:
            return None, "pip install pygran-analysis failed: " + (p.stderr or p.stdout)[-400:]
    p = subprocess.run([str(py), "-c", "import pygran_analysis, sys; print(pygran_analysis.__version__, sys.version.split()[0])"],
                       capture_output=True, text=True)
    if p.returncode != 0:
        return None, "pygran_analysis does not import: " + p.stderr[-400:]
    return str(py), "pygran-analysis " + p.stdout.strip().replace(" ", " on Python ")


PYGRAN_SCRIPT = """
import sys, time
from pygran_analysis import System
t0 = time.perf_counter()
s = System(Particles=sys.argv[1])
rows, frames = int(s.Particles.natoms), 1
while True:
    t1 = time.perf_counter()
    try:
        s.next()
    except StopIteration:
        break
    rows += int(s.Particles.natoms)
    frames += 1
# the clock stops before the call that hits the end of the file (PyGran then rewinds and
# re-reads frame 0, which is not part of reading the file once)
print(rows, frames, t1 - t0)
"""


def pygran_dump(py: str, path: Path) -> tuple[int, float]:
    p = subprocess.run([py, "-c", PYGRAN_SCRIPT, str(path)], capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(p.stderr[-500:])
    rows, frames, t = p.stdout.split()[-3:]
    return int(rows), float(t)


# ------------------------------------------------------------------ memory

MEM_SCRIPT = """
import json, os, resource, sys, time, tracemalloc
sys.path.insert(0, {repo!r})
def status(key):
    for ln in open("/proc/self/status"):
        if ln.startswith(key):
            return int(ln.split()[1]) / 1024
    return float("nan")
def anon():
    return status("RssAnon")
import numpy, pandas
from regomech.io import iter_dump_frames, read_dump
base_anon = anon(); base_hwm = status("VmHWM")
mode, path = sys.argv[1], sys.argv[2]
tracemalloc.start()
peak_anon = base_anon
if mode == "iter":
    n = 0
    for f in iter_dump_frames(path):
        n += len(f.atoms)
        peak_anon = max(peak_anon, anon())
elif mode == "read":
    df = read_dump(path)
    n = len(df)
    peak_anon = max(peak_anon, anon())
else:
    n = 0
cur, peak = tracemalloc.get_traced_memory()
print(json.dumps({{"mode": mode, "rows": n, "baseline_anon_MiB": base_anon, "peak_anon_MiB": peak_anon,
                  "baseline_maxrss_MiB": base_hwm,
                  "vmhwm_MiB": status("VmHWM"),
                  "tracemalloc_peak_MiB": peak / 2**20}}))
"""


def half_dump(path: Path) -> Path:
    """The first half of the dump's frames (a file half the size, for the memory comparison)."""
    half = path.with_name("bed_half.dump")
    if half.is_file() and half.stat().st_mtime >= path.stat().st_mtime:
        return half
    data = path.read_bytes()
    starts = []
    pos = 0
    while True:
        k = data.find(b"ITEM: TIMESTEP", pos)
        if k < 0:
            break
        starts.append(k)
        pos = k + 1
    half.write_bytes(data[: starts[len(starts) // 2]])
    return half


def memory(path: Path) -> dict[str, Any]:
    out = {}
    for mode in ("baseline", "iter", "read"):
        p = subprocess.run([sys.executable, "-c", MEM_SCRIPT.format(repo=str(C.REPO)), mode, str(path)],
                           capture_output=True, text=True)
        if p.returncode != 0:
            raise RuntimeError(p.stderr[-500:])
        out[mode] = json.loads(p.stdout.strip().splitlines()[-1])
    return out


# ------------------------------------------------------------------ timing


def timed(fn: Callable[[Path], int], path: Path) -> tuple[float, int]:
    t0 = time.perf_counter()
    n = fn(path)
    return time.perf_counter() - t0, n


def main(argv: list[str] | None = None) -> int:
    p = C.mode_from_argv(argv, __doc__.splitlines()[0])
    p.add_argument("--mb", type=float, default=None, help="minimum size of each generated file in MB")
    p.add_argument("--no-pygran", action="store_true")
    args = p.parse_args(argv)
    mode = "quick" if args.quick else "full" if args.full else "default"
    target = args.mb or {"quick": 20.0, "default": 100.0, "full": 300.0}[mode]
    repeats = args.repeats or {"quick": 2, "default": 4, "full": 6}[mode]
    mach = C.machine()
    print(f"parse ({mode}) on {C.machine_line(mach)}", flush=True)
    dump = make_dump(target)
    log, ave = make_log(target)
    files = {"dump": dump, "log": log, "ave_time": ave}
    for k, f in files.items():
        print(f"  {k}: {f.relative_to(C.REPO)} {f.stat().st_size / 1e6:.1f} MB")
    readers: dict[str, dict[str, Callable[[Path], int]]] = {
        "dump": {"plain read": plain_read, "np.fromfile": fromfile_read, "pyarrow csv (rows)": arrow_rows,
                 "regomech read_dump": regomech_read_dump, "regomech iter_dump_frames": regomech_iter_frames},
        "log": {"plain read": plain_read, "np.fromfile": fromfile_read, "regomech read_log": regomech_read_log},
        "ave_time": {"plain read": plain_read, "np.fromfile": fromfile_read, "pyarrow csv (rows)": arrow_rows,
                     "regomech read_ave_time": regomech_read_ave_time},
    }
    once: dict[str, dict[str, Callable[[Path], int]]] = {
        "dump": {"per-line Python": perline_dump},
        "log": {"per-line Python": perline_log},
        "ave_time": {"per-line Python": perline_table},
    }
    results: dict[str, Any] = {}
    binfile = dump.with_suffix(".bin")
    if binfile.is_file():
        files["dump (binary .bin, same frames)"] = binfile
        readers["dump (binary .bin, same frames)"] = {
            "plain read": plain_read, "np.fromfile": fromfile_read, "numpy binary-dump reader": binary_dump_rows,
            "regomech read_dump (.bin)": regomech_read_dump, "regomech iter_dump_frames (.bin)": regomech_iter_frames}
        once["dump (binary .bin, same frames)"] = {}
    for kind, path in files.items():
        size_mb = path.stat().st_size / 1e6
        plain_read(path)  # warm the page cache
        # every reader runs in every round, the order rotated per round (interleaved); PyGran
        # runs in its own venv's Python and times itself (import excluded)
        allr: dict[str, Callable[[Path], tuple[float, int]]] = {
            name: (lambda f, fn=fn: timed(fn, f)) for name, fn in {**readers[kind], **once[kind]}.items()}
        if kind == "dump" and not args.no_pygran:
            py, desc = pygran_python()
            results["pygran"] = desc
            if py is not None:
                allr["PyGran (pygran-analysis)"] = lambda f, py=py: tuple(reversed(pygran_dump(py, f)))
        times = {name: [] for name in allr}
        rows = {}
        for r in range(repeats):
            names = list(allr)
            names = names[r % len(names):] + names[: r % len(names)]
            for name in names:
                try:
                    t, n = allr[name](path)
                except Exception as err:
                    what = f"{kind} {name}: {type(err).__name__}: {str(err)[:300]}"
                    results.setdefault("failures", []).append(what)
                    print(f"  FAILED {what}", flush=True)
                    continue
                times[name].append(t)
                rows[name] = n
        times = {k: v for k, v in times.items() if v}
        rates = {name: {**C.stats(size_mb / t for t in ts), "rows": rows[name],
                        "Mrows_per_s": C.stats(rows[name] / 1e6 / t for t in ts)["median"]} for name, ts in times.items()}
        results[kind] = {"file": str(path.relative_to(C.REPO)), "size_MB": size_mb, "rates_MBs": rates}
        print(f"\n{kind}: {size_mb:.1f} MB")
        table_rows = []
        plain = rates["plain read"]["median"]
        ours = [n for n in rates if n.startswith("regomech")]
        for name, s in rates.items():
            table_rows.append({"reader": name, "MBs": s["median"], "spread": s["spread"], "rows": s["rows"],
                               "Mrows": s["Mrows_per_s"] if "plain" not in name and "fromfile" not in name else None,
                               "of_plain": s["median"] / plain})
        print(C.table(table_rows, [("reader", "reader", ""), ("MBs", "MB/s (median)", ".1f"),
                                   ("spread", "spread", ".2f"), ("rows", "rows", "d"), ("Mrows", "M rows/s", ".3f"),
                                   ("of_plain", "/ plain read", ".3f")]))
        for o in ours:
            pool = rates
            if kind.startswith("dump (binary") and "dump" in results:
                pool = results["dump"]["rates_MBs"]  # PyGran reads the text dump of the same frames
            base = "PyGran (pygran-analysis)" if "PyGran (pygran-analysis)" in pool else "per-line Python"
            if base not in pool:
                continue
            # rows per second: the binary file holds the same frames in fewer bytes than the text
            sp = rates[o]["Mrows_per_s"] / pool[base]["Mrows_per_s"]
            results[kind].setdefault("targets", {})[o] = {
                f"x {base} (rows/s)": sp, "meets_10x": sp >= 10.0,
                "of_plain_read": rates[o]["median"] / plain, "meets_third_of_plain": rates[o]["median"] >= plain / 3,
                "of_np_fromfile": rates[o]["median"] / rates["np.fromfile"]["median"],
            }
            print(f"  {o}: {sp:.1f}x {base} (rows/s); {rates[o]['median'] / plain:.3f} of the plain read")
    print("\npeak memory, fresh subprocess per mode, on the dump and on its first half ...", flush=True)
    half = half_dump(dump)
    sources = {"full": dump, "half": half}
    if binfile.is_file():
        sources["binary"] = binfile
    mems = {k: memory(p) for k, p in sources.items()}
    results["memory"] = {k: {"file_MB": sources[k].stat().st_size / 1e6, **v} for k, v in mems.items()}
    mrows = []
    for (size_key, mode_) in [(a, b) for a in sources for b in ("baseline", "iter", "read")]:
        mem = mems[size_key]
        m = mem[mode_]
        if mode_ == "baseline" and size_key != "half":
            continue
        fsize = sources[size_key].stat().st_size / 1e6
        kind_ = "binary " if size_key == "binary" else ""
        mrows.append({"mode": {"baseline": "import only", "iter": f"iter_dump_frames, {fsize:.0f} MB {kind_}file",
                                "read": f"read_dump, {fsize:.0f} MB {kind_}file"}[mode_],
                      "anon": m["peak_anon_MiB"], "anon_delta": m["peak_anon_MiB"] - mem["baseline"]["peak_anon_MiB"],
                      "hwm": m["vmhwm_MiB"], "hwm_delta": m["vmhwm_MiB"] - mem["baseline"]["vmhwm_MiB"],
                      "tm": m["tracemalloc_peak_MiB"]})
    print(C.table(mrows, [("mode", "mode", ""), ("anon", "peak RssAnon MiB", ".0f"),
                          ("anon_delta", "RssAnon over baseline MiB", ".0f"), ("hwm", "VmHWM MiB (incl. mapped file pages)", ".0f"),
                          ("hwm_delta", "VmHWM over baseline MiB", ".0f"),
                          ("tm", "tracemalloc peak MiB", ".0f")]))
    results.update({"mode": mode, "machine": mach, "target_MB": target, "repeats": repeats,
                    "loadavg_at_end": C.loadavg()})
    C.write_results("parse", results, mode)
    if results.get("failures"):
        print(f"{len(results['failures'])} reader run(s) failed (listed above)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
