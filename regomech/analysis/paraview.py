"""ParaView time series of a wheel or testbed run written with ``output.dump_every_s > 0``.

``export_paraview(run_dir)`` reads the run's particle movie dump (``movie/*.bin`` or
``movie/*.dump``) and the wheel-mesh dumps written at the same steps (``movie/wheel_<step>.stl``)
and writes ``run_dir/paraview/``: one grain file per frame (points with ``radius_m``,
``velocity_ms``, ``speed_ms`` and ``layer`` = atom type), one wheel-surface file per frame,
and ``run.pvd``, the collection ParaView opens as a time series (time in seconds from the
run's first frame, from the step and the run's time step). The files are VTK XML
unstructured grids (``.vtu``, written with meshio) rather than poly data (``.vtp``): meshio
reads and writes .vtu but not .vtp, and ParaView shows either the same way (grains as
"Point Gaussian" scaled by ``radius_m``).
"""
from __future__ import annotations

import re
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from regomech.errors import ParseError
from regomech.io import iter_dump_frames
from regomech.io.stl import read_stl
from regomech.util import write_json_atomic, write_text_atomic

OUT_DIR = "paraview"
PVD_NAME = "run.pvd"
_STL_STEP = re.compile(r"wheel_(\d+)\.stl$")


def _movie_dump(run_dir: Path) -> Path:
    movie = run_dir / "movie"
    found = sorted(p for p in movie.glob("*") if p.suffix in (".bin", ".dump"))
    if not found:
        raise ParseError(f"{run_dir}: no movie/*.bin or movie/*.dump: run with output.dump_every_s > 0 to export it")
    return found[0]


def _dt_s(run_dir: Path) -> float | None:
    deck = next((p for p in run_dir.glob("*.in")), None)
    if deck is None:
        return None
    for line in deck.read_text().splitlines():
        w = line.split()
        if len(w) >= 2 and w[0] == "timestep":
            return float(w[1])
    return None


def export_paraview(run_dir: str | Path, out_dir: str | Path | None = None) -> Path:
    """Write the grain and wheel frames and ``run.pvd``; return the .pvd's path."""
    import meshio

    run_dir = Path(run_dir)
    out = Path(out_dir) if out_dir is not None else run_dir / OUT_DIR
    out.mkdir(parents=True, exist_ok=True)
    stls = {int(m.group(1)): p for p in (run_dir / "movie").glob("wheel_*.stl") if (m := _STL_STEP.search(p.name))}
    dt = _dt_s(run_dir)
    entries: list[tuple[float, str, int]] = []
    first_step: int | None = None
    frames = 0
    for frame in iter_dump_frames(_movie_dump(run_dir)):
        atoms = frame.atoms
        first_step = frame.step if first_step is None else first_step
        t = (frame.step - first_step) * dt if dt is not None else float(frame.step)
        pts = atoms[["x_m", "y_m", "z_m"]].to_numpy(dtype=np.float64)
        vel = atoms[["vx_ms", "vy_ms", "vz_ms"]].to_numpy(dtype=np.float64)
        data = {"radius_m": atoms["radius_m"].to_numpy(dtype=np.float64), "velocity_ms": vel,
                "speed_ms": np.linalg.norm(vel, axis=1)}
        if "type" in atoms.columns:
            data["layer"] = atoms["type"].to_numpy(dtype=np.int32)
        if "id" in atoms.columns:
            data["id"] = atoms["id"].to_numpy(dtype=np.int64)
        name = f"grains_{frame.step:010d}.vtu"
        cells = [("vertex", np.arange(len(pts), dtype=np.int64).reshape(-1, 1))]
        meshio.write(out / name, meshio.Mesh(pts, cells, point_data=data), file_format="vtu")
        entries.append((t, name, 0))
        if frame.step in stls:
            wheel = read_stl(stls[frame.step])
            wname = f"wheel_{frame.step:010d}.vtu"
            meshio.write(out / wname, meshio.Mesh(wheel.points, [("triangle", wheel.cells_dict["triangle"])]), file_format="vtu")
            entries.append((t, wname, 1))
        frames += 1
    if frames == 0:
        raise ParseError(f"{run_dir}: the movie dump has no complete frame")
    lines = ['<?xml version="1.0"?>', '<VTKFile type="Collection" version="0.1">', "  <Collection>"]
    for t, name, part in entries:
        lines.append(f'    <DataSet timestep="{t:.10g}" part="{part}" file={quoteattr(name)}/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    pvd = out / PVD_NAME
    write_text_atomic(pvd, "\n".join(lines))
    write_json_atomic(out / "frames.json", {
        "frames": frames, "wheel_frames": sum(1 for e in entries if e[2] == 1), "dt_s": dt, "first_step": first_step})
    return pvd
