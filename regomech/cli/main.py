"""Command-line study runner. The only module that prints or sets exit codes."""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from regomech import __version__
from regomech.study.load import load_study
from regomech.engine.liggghts import Engine, ProgressCallback
from regomech.errors import ConfigError, EngineError, RegomechError
from regomech.util import ensure_output_dir

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_CONFIG = 2
EXIT_ENGINE = 3


def _progress_factory(quiet: bool):  # type: ignore[no-untyped-def]
    if quiet:
        return None
    from tqdm import tqdm

    bars: dict[str, Any] = {}

    def factory(step: str) -> ProgressCallback:
        def update(done: int, total: int) -> None:
            bar = bars.get(step)
            if bar is None:
                bar = bars[step] = tqdm(total=total, desc=step, unit="step", file=sys.stderr, dynamic_ncols=True)
            if total > bar.total:
                bar.total = total
            bar.n = done
            bar.refresh()

        return update

    return factory


def _engine(study_engine: Any, ranks: int | None) -> Engine:
    return Engine.from_config(study_engine, ranks=ranks)


def cmd_run(args: argparse.Namespace) -> int:
    from regomech.experiments.pipeline import run_study_exclusive

    import signal

    def _sigterm(signum: int, frame: Any) -> None:  # noqa: ARG001 - handler signature
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _sigterm)  # unwind like Ctrl-C: the engine is stopped too
    from regomech.experiments.cost import check_cost, estimate_cost

    from regomech.experiments.geometry_checks import check_study_geometry

    study = load_study(args.study)
    check_study_geometry(study)  # a bad STL or a wheel too large for the bed, before any engine run
    engine = _engine(study.engine, args.ranks)
    cost = estimate_cost(study, engine.ranks)
    if not args.no_cost_limits:
        check_cost(cost, what=str(args.study))
    if not args.quiet:
        print(f"estimated cost: {cost.summary()}", flush=True)
    engine.version()  # the executable is LIGGGHTS, before anything is written
    ensure_output_dir(Path(args.out))
    results = run_study_exclusive(study, Path(args.out), engine, _progress_factory(args.quiet), resume=args.resume)
    if not args.quiet:
        for step, summary in results.items():
            print(f"{step}: {_one_line(step, summary)}")
        print(f"outputs in {args.out}")
    return EXIT_OK


def _one_line(step: str, summary: dict[str, Any]) -> str:
    if step == "fill":
        return (
            f"{summary['n_grains']} grains, lost {summary['lost_grains']}, bulk density "
            f"{summary['bulk_density_kgm3']:.1f} kg/m3, porosity {summary['porosity']:.3f}, "
            f"surface {summary['surface_height_m'] * 1000:.1f} mm"
        )
    keys = [k for k in summary if isinstance(summary[k], (int, float))][:6]
    return ", ".join(f"{k}={summary[k]:.4g}" for k in keys)


def cmd_render(args: argparse.Namespace) -> int:
    from regomech.experiments.pipeline import render_study

    from regomech.experiments.cost import estimate_cost

    from regomech.experiments.geometry_checks import check_study_geometry

    study = load_study(args.study)
    check_study_geometry(study)
    ensure_output_dir(Path(args.out))
    paths = render_study(study, Path(args.out), args.ranks)
    for p in paths:
        print(p)
    print(f"estimated cost: {estimate_cost(study, args.ranks).summary()}")
    return EXIT_OK


def cmd_info(args: argparse.Namespace) -> int:
    from regomech.study.models import EngineConfig

    cfg = load_study(args.study).engine if args.study else EngineConfig()
    engine = _engine(cfg, args.ranks)
    info: dict[str, Any] = {"regomech": __version__}
    info["executable"] = engine.resolved_executable()
    info["liggghts_version"] = engine.version()
    info["ranks"] = engine.ranks
    from regomech.engine.settings import engine_settings, user_config_path

    info["engine_config"] = str(user_config_path())
    info["settings_from"] = dict(engine_settings().sources)
    try:
        import shutil

        info["mpirun"] = shutil.which(engine.mpirun) or f"{engine.mpirun} (not on PATH)"
    except Exception:  # pragma: no cover
        info["mpirun"] = None
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        for k, v in info.items():
            print(f"{k:18s} {v}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="regomech", description="LIGGGHTS terramechanics laboratory")
    p.add_argument("--version", action="version", version=f"regomech {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a study: fill, then its steps")
    r.add_argument("study", type=Path, help="study TOML file")
    r.add_argument("--out", required=True, type=Path, help="output directory")
    r.add_argument("--ranks", type=int, default=None, help="MPI ranks (overrides [engine] ranks)")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")
    r.add_argument("--resume", action="store_true", help="keep the steps a killed or earlier run of this same study finished")
    r.add_argument("--no-cost-limits", action="store_true",
                   help="run even above the cost caps (grains, steps, core hours, memory; see README Reliability)")
    r.set_defaults(func=cmd_run)

    d = sub.add_parser("render", help="write the decks of a study without running them")
    d.add_argument("study", type=Path)
    d.add_argument("--out", required=True, type=Path)
    d.add_argument("--ranks", type=int, default=None)
    d.set_defaults(func=cmd_render)

    i = sub.add_parser("info", help="show the engine found, its version and MPI")
    i.add_argument("study", type=Path, nargs="?", default=None, help="take [engine] from this study")
    i.add_argument("--ranks", type=int, default=None)
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=cmd_info)
    from regomech.cli.loop import add_subcommands as add_loop
    from regomech.cli.sweep import add_subcommands

    add_subcommands(sub)
    add_loop(sub)
    x = sub.add_parser(
        "export-paraview", help="write a ParaView time series (.pvd) of a wheel or testbed run's movie dumps"
    )
    x.add_argument("run_dir", type=Path, help="a step directory with movie/ (e.g. OUT/testbed or OUT/wheel)")
    x.add_argument("--out", type=Path, default=None, help="output folder (default RUN_DIR/paraview)")
    x.set_defaults(func=cmd_export_paraview)
    return p


def cmd_export_paraview(args: argparse.Namespace) -> int:
    """``regomech export-paraview RUN_DIR [--out DIR]``."""
    import json

    from regomech.analysis.paraview import export_paraview

    pvd = export_paraview(args.run_dir, args.out)
    info = json.loads((pvd.parent / "frames.json").read_text())
    print(f"{info['frames']} frame(s), {info['wheel_frames']} wheel frame(s) -> {pvd}  (open it in ParaView)")
    return 0


def _one_line_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                      file: object = None, line: str | None = None) -> None:
    """Library warnings (overlap, mesh resolution, empty outputs) as one line each, without source."""
    print(f"regomech: warning: {message}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    import os

    if not os.environ.get("DISPLAY"):
        # headless: let VTK (pyvista renders) use its off-screen OSMesa window directly
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkOSOpenGLRenderWindow")
    args = build_parser().parse_args(argv)
    if getattr(args, "ranks", None) is not None and not 1 <= args.ranks <= 4096:
        print(f"regomech: --ranks = {args.ranks} is out of range: 1-4096 MPI ranks", file=sys.stderr)
        return EXIT_CONFIG
    with warnings.catch_warnings():
        warnings.simplefilter("default")
        shown = warnings.showwarning
        warnings.showwarning = _one_line_warning
        try:
            return int(args.func(args))
        except ConfigError as err:
            print(f"regomech: {err}", file=sys.stderr)
            return EXIT_CONFIG
        except EngineError as err:
            print(f"regomech: {err}", file=sys.stderr)
            return EXIT_ENGINE
        except RegomechError as err:
            print(f"regomech: {err}", file=sys.stderr)
            return EXIT_ERROR
        except OSError as err:  # a file that cannot be read or written: one line, not a traceback
            where = f"{err.filename}: " if err.filename else ""
            print(f"regomech: {where}{err.strerror or err}", file=sys.stderr)
            return EXIT_ERROR
        except KeyboardInterrupt:
            print("regomech: interrupted", file=sys.stderr)
            return 130
        finally:
            warnings.showwarning = shown


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
