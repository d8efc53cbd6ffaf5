"""``regomech loop``: calibrate a model against a measurement, attribute the residual, report.

    regomech loop MEASURED.toml --study STUDY.toml --out DIR [--other OTHER.toml] [--other-study S.toml]
                  [--candidates a,b,...] [--jobs N] [--cache DIR] [--max-rounds N] [--no-predict] [-q]

Writes ``DIR/loop/summary.json``, ``DIR/loop/report.md`` and its plots; DEM runs are cached under
``DIR/loop/runs`` (or ``--cache``). See :mod:`regomech.calibration.loop` for the algorithm and
:mod:`regomech.calibration.measured` for the data format.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from regomech.calibration.effects import CATALOGUE


def cmd_loop(args: argparse.Namespace) -> int:
    from regomech.calibration.evaluator import Evaluator
    from regomech.calibration.loop import loop_from_files

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    candidates = None
    if args.candidates:
        candidates = [c.strip() for c in args.candidates.split(",") if c.strip()]
    if args.dry_run:
        return _dry_run(args, candidates)
    _check_inputs(args)  # [free] bounds and unit slips, before the run cache is made or a DEM run starts
    out = Path(args.out)
    cache = Path(args.cache) if args.cache else out / "loop" / "runs"
    ev = Evaluator(cache, jobs=args.jobs, log=log)
    summary = loop_from_files(
        Path(args.measured), Path(args.study), out, other_path=args.other, other_study_path=args.other_study,
        evaluator=ev, candidates=candidates, max_rounds=args.max_rounds, predict=not args.no_predict, log=log,
    )
    if not args.quiet:
        added = ", ".join(
            f"{e['name']} (" + ", ".join(f"{p}={v['value']:.4g}" for p, v in e["parameters"].items()) + ")"
            for e in summary["effects_added"]
        ) or "none"
        print(f"error {summary['baseline_error']:.4g} -> {summary['final_error']:.4g}; effects added: {added}; "
              f"{summary['dem_runs']} DEM run(s)")
        p = summary.get("prediction")
        if p and p.get("ok"):
            pred = ", ".join(f"{k}={v:.4g}" for k, v in (p.get("predicted") or {}).items() if isinstance(v, (int, float)))
            err = f"; error against the other measurement {p['error']['total']:.4g}" if p.get("error") else ""
            print(f"prediction of the {p['kind']} test: {pred}{err}")
        print(f"report: {out / 'loop' / 'report.md'}")
    return 0


def _check_inputs(args: argparse.Namespace) -> None:
    from regomech.study.load import read_study_dict
    from regomech.calibration.model import model_study_dict
    from regomech.calibration.checks import check_loop_inputs
    from regomech.calibration.measured import load_measured

    measured = load_measured(args.measured)
    check_loop_inputs(measured, model_study_dict(read_study_dict(args.study), measured))


def _dry_run(args: argparse.Namespace, candidates: list[str] | None) -> int:
    """Validate everything and print the first batch of DEM runs with their cost; run nothing."""
    from regomech.study.load import read_study_dict
    from regomech.calibration.loop import plan_loop
    from regomech.calibration.measured import load_measured

    measured = load_measured(args.measured)
    plan = plan_loop(measured, read_study_dict(args.study), candidates=candidates)
    if args.other is not None:
        load_measured(args.other)
    if args.other_study is not None:
        read_study_dict(args.other_study)
    print(f"loop {measured.kind} measurement {measured.name}: inputs valid; free "
          + (", ".join(f"{k} [{lo:g}, {hi:g}]" for k, (lo, hi) in plan["free"].items()) or "none")
          + f"; candidates {', '.join(plan['candidates']) or 'none'}")
    for note in plan["notes"]:
        print(f"note: {note}")
    for sk in plan["skipped_points"]:
        print(f"point skipped: slip {sk['slip']:g}, slip angle {sk['slip_angle_deg']:g} deg (line {sk['line']}): {sk['reason']}")
    print(f"batch 1: {len(plan['runs'])} DEM run(s), about {plan['core_hours']:.3g} core-hours in all:")
    for i, run in enumerate(plan["runs"]):
        params = ", ".join(f"{k}={v:.4g}" for k, v in run["params"].items()) or "-"
        pt = run.get("point")
        where = f" [slip {pt['slip']:g}, slip angle {pt['slip_angle_deg']:g} deg]" if pt else ""
        cost = run["cost"].summary() if run["cost"] is not None else "invalid, would fail: " + run["invalid"].splitlines()[-1].strip()
        print(f"  {i:3d}  {run['role']:24s} {params}{where}  ({cost})")
    print(f"later batches (confirmation fits, up to --max-rounds {args.max_rounds} effects, the prediction) "
          "depend on these results; nothing was run")
    return 0


def add_subcommands(subparsers: Any) -> None:
    """Add ``loop`` to the ``regomech`` parser."""
    p = subparsers.add_parser(
        "loop",
        help="calibrate against a measurement, find the effect the model lacks, report",
        description="Calibrate the [free] parameters of the model against a measurement, attribute the "
        "residual to the catalogue's effects (" + ", ".join(CATALOGUE) + "), add those that are "
        "significant, predict the other test, and write DIR/loop/{summary.json,report.md}.",
    )
    p.add_argument("measured", type=Path, help="measured-data sidecar TOML (see regomech.calibration.measured)")
    p.add_argument("--study", required=True, type=Path, help="base study TOML (numerics, bed seed, defaults)")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--other", type=Path, default=None, help="a measurement of the other test (wheel <-> triaxial)")
    p.add_argument("--other-study", type=Path, default=None, help="base study of the other test (default: --study)")
    p.add_argument("--candidates", default=None,
                   help="comma-separated effects to consider (default: the whole catalogue that applies)")
    p.add_argument("--jobs", type=int, default=None, help="DEM runs in parallel (default: min(2, cores))")
    p.add_argument("--cache", type=Path, default=None, help="DEM run cache (default: DIR/loop/runs)")
    p.add_argument("--max-rounds", type=int, default=3, help="effects added at most (default 3)")
    p.add_argument("--no-predict", action="store_true", help="do not run the other test")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    p.add_argument("--dry-run", action="store_true",
                   help="validate everything and print the first batch of DEM runs with their estimated cost; run nothing")
    p.set_defaults(func=cmd_loop)
