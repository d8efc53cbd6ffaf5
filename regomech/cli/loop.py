"""``regomech loop``: calibrate a model against a measurement, attribute the residual, report.

    regomech loop MEASURED.toml --study STUDY.toml --out DIR [--other OTHER.toml] [--other-study S.toml]
                  [--candidates a,b,...] [--jobs N] [--cache DIR] [--resume] [--max-rounds N]
                  [--design small|standard|full] [--levels N] [--replicates N] [--candidate-runs N]
                  [--screen cheap [--screen-top N] [--screen-time F] [--screen-bed F]]
                  [--no-predict] [-q]
                  [--executor local|slurm [--partition P] [--time T] [--mem M] [--max-parallel N] ...]
    regomech loop --measured A.toml --measured B.toml [--study DEFAULT.toml] --out DIR ...

Several measurements make one joint loop (regomech.calibration.joint): soil parameters shared,
apparatus effects per measurement, chi2 summed. Each measurement's base study is its sidecar's
``study = "..."`` key (relative to the sidecar), else ``--study``; one with neither is refused
before anything runs.

Writes ``DIR/loop/summary.json``, ``DIR/loop/report.md`` and its plots; DEM runs are cached under
``DIR/loop/runs`` (or ``--cache``, which may be shared by loops on several measurements: a case is
the hash of its resolved study, so the same run is never made twice). Each DEM batch runs on this
machine (``--executor local``, ``--jobs`` core slots) or as one Slurm job array waited for
(``--executor slurm``, the options of ``regomech sweep``). ``--resume`` reruns a loop that was killed:
finished runs are read from the cache, only the unfinished ones run again. ``--design`` sets the
design size (regomech.calibration.design), ``--screen cheap`` ranks the DEM candidates on a cheap
fidelity first and confirms only the top ones on full runs (regomech.calibration.fidelity). See
:mod:`regomech.calibration.loop` for the algorithm and :mod:`regomech.calibration.measured` for the data format.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from regomech.calibration.effects import CATALOGUE
from regomech.calibration.realisations import DEFAULT_REPLICATES
from regomech.cli.sweep import _exit_on_sigterm, add_executor_arguments
from regomech.errors import RegomechError


def cmd_loop(args: argparse.Namespace) -> int:
    from regomech.calibration.evaluator import Evaluator
    from regomech.calibration.loop import loop_from_files

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    candidates = None
    if args.candidates:
        candidates = [c.strip() for c in args.candidates.split(",") if c.strip()]
    executor = _executor(args)  # bad --executor/--jobs/--max-parallel/... before anything is read or run
    design, screen = _design(args)  # bad --design/--levels/--replicates/--screen-... before anything is read or run
    if args.dry_run:
        return _dry_run(args, candidates, design, screen)
    paths = _measured_paths(args)
    _check_inputs(args, screen)  # [free] bounds and unit slips, before the run cache is made or a DEM run starts
    out = Path(args.out)
    cache = Path(args.cache) if args.cache else out / "loop" / "runs"
    if args.resume:
        _resume_note(cache, log)
    _exit_on_sigterm()  # SIGTERM stops the batch's engines and records their runs as to be run again
    ev = Evaluator(cache, log=log, executor=executor)
    summary = loop_from_files(
        paths if len(paths) > 1 else paths[0], args.study, out, other_path=args.other, other_study_path=args.other_study,
        evaluator=ev, candidates=candidates, max_rounds=args.max_rounds, predict=not args.no_predict, log=log,
        design=design, screen=screen,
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


def _executor(args: argparse.Namespace) -> Any:
    """The :class:`LoopExecutor` of the options; ConfigError naming the option that is wrong."""
    import shutil

    from regomech.calibration.evaluator import LoopExecutor
    from regomech.errors import ConfigError
    from regomech.execution.slurm import SlurmOptions, SlurmOptionsError

    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"regomech loop: --jobs = {args.jobs} is out of range: at least 1 core slot")
    if args.executor != "slurm":
        return LoopExecutor("local", jobs=args.jobs)
    if args.max_parallel is not None and args.max_parallel < 1:
        raise ConfigError(f"regomech loop: --max-parallel = {args.max_parallel} is out of range: at least 1 array task")
    if not args.poll > 0:
        raise ConfigError(f"regomech loop: --poll = {args.poll:g} must be positive (seconds)")
    if args.timeout is not None and not args.timeout > 0:
        raise ConfigError(f"regomech loop: --timeout = {args.timeout:g} must be positive (seconds)")
    for opt, kw in (("--time", {"time_limit": args.time}), ("--mem", {"mem_per_task": args.mem}),
                    ("--partition", {"partition": args.partition}), ("--account", {"account": args.account}),
                    ("--sbatch-line", {"extra_sbatch_lines": tuple(args.sbatch_line or ())})):
        try:
            SlurmOptions(**kw)  # type: ignore[arg-type]
        except SlurmOptionsError as err:
            raise ConfigError(f"regomech loop: {opt}: {err}") from None
    if shutil.which("sbatch") is None and not args.dry_run:
        raise ConfigError("regomech loop: --executor slurm: sbatch is not on PATH (is Slurm installed here? "
                          "or use --executor local)")
    from regomech.cli.sweep import slurm_settings

    ex = LoopExecutor("slurm", jobs=args.jobs, slurm=slurm_settings(args), poll_s=args.poll, timeout_s=args.timeout)
    if not args.dry_run:
        try:
            ex.check_available()
        except RegomechError as err:
            raise ConfigError(f"regomech loop: --executor slurm: {err}") from None
    return ex


def _design(args: argparse.Namespace) -> tuple[Any, Any]:
    """The design size and the screen of the options; ConfigError naming the option that is wrong."""
    from regomech.calibration.design import make_design
    from regomech.calibration.fidelity import SCREENS, Fidelity
    from regomech.errors import ConfigError

    design = make_design(args.design, levels=args.levels, replicates=args.replicates, candidate_runs=args.candidate_runs)
    screen = None
    if args.screen is not None:
        if args.screen not in SCREENS:
            raise ConfigError(f"regomech loop: --screen {args.screen!r} is not a screen: one of {', '.join(SCREENS)}")
        base = SCREENS[args.screen]
        screen = Fidelity(base.time_fraction if args.screen_time is None else args.screen_time,
                          base.bed_fraction if args.screen_bed is None else args.screen_bed,
                          base.top if args.screen_top is None else args.screen_top)
    elif any(v is not None for v in (args.screen_top, args.screen_time, args.screen_bed)):
        raise ConfigError("regomech loop: --screen-top/--screen-time/--screen-bed need --screen cheap")
    return design, screen


def _resume_note(cache: Path, log: Any) -> None:
    """``--resume``: the run cache must exist; say what is finished in it and what will run again."""
    from regomech.errors import ConfigError
    from regomech.execution.layout import CASE_JSON, read_record

    cases = sorted((cache / "cases").glob(f"*/{CASE_JSON}")) if (cache / "cases").is_dir() else []
    if not cases:
        raise ConfigError(f"regomech loop: --resume: no DEM runs in the cache {cache} (give the --out or --cache "
                          "of the loop to resume, or drop --resume to start)")
    states: dict[str, int] = {}
    for p in cases:
        st = str((read_record(p) or {}).get("state") or "unreadable")
        states[st] = states.get(st, 0) + 1
    unfinished = sum(n for st, n in states.items() if st not in ("done", "failed"))
    log(f"resuming on {cache}: {states.get('done', 0)} run(s) done, {states.get('failed', 0)} failed (read back, "
        f"not run again), {unfinished} unfinished (run again when the loop asks for them)")


def _measured_paths(args: argparse.Namespace) -> list[Path]:
    from regomech.errors import ConfigError

    paths = ([args.measured_pos] if args.measured_pos else []) + list(args.measured or [])
    if not paths:
        raise ConfigError("regomech loop: give a measurement (MEASURED.toml, or --measured A.toml [--measured B.toml ...])")
    return paths


def _check_inputs(args: argparse.Namespace, screen: Any = None) -> None:
    from regomech.calibration.joint import Leg, merge_free
    from regomech.calibration.loop_inputs import check_inputs, load_inputs
    from regomech.calibration.points import comparison_for

    ms, bases, _ = load_inputs(_measured_paths(args), args.study)
    check_inputs(ms, bases, None, screen)
    if len(ms) > 1:
        merge_free([Leg(m, b, {}, comparison_for(m)) for m, b in zip(ms, bases)])


def _dry_run(args: argparse.Namespace, candidates: list[str] | None, design: Any, screen: Any) -> int:
    """Validate everything and print the first batch of DEM runs with their cost; run nothing."""
    from regomech.study.load import read_study_dict
    from regomech.calibration.loop_inputs import load_inputs
    from regomech.calibration.plan import plan_loop
    from regomech.calibration.measured import load_measured

    ms, bases, sources = load_inputs(_measured_paths(args), args.study)
    plan = plan_loop(ms if len(ms) > 1 else ms[0], bases if len(ms) > 1 else bases[0], candidates=candidates,
                     design=design, screen=screen)
    if args.other is not None:
        load_measured(args.other)
    if args.other_study is not None:
        read_study_dict(args.other_study)
    what = "; ".join(f"{m.kind} measurement {m.name} (study {src})" for m, src in zip(ms, sources))
    shared = {k: v for k, v in plan["shared"].items() if len(v) > 1}
    print(f"loop {what}: inputs valid; free "
          + (", ".join(f"{k} [{lo:g}, {hi:g}]" + (" shared" if k in shared else "") for k, (lo, hi) in plan["free"].items())
             or "none")
          + f"; candidates {', '.join(plan['candidates']) or 'none'}")
    for name in plan["measurements"]:
        for what_, items in (("prior", plan["priors"][name]), ("tie", plan["ties"][name])):
            for item in items:
                print(f"{what_} ({name}): {item}")
    for note in plan["notes"]:
        print(f"note: {note}")
    for sk in plan["skipped_points"]:
        print(f"point skipped: slip {sk['slip']:g}, slip angle {sk['slip_angle_deg']:g} deg (line {sk['line']}): {sk['reason']}")
    print(f"batch 1: {len(plan['runs'])} DEM run(s), about {plan['core_hours']:.3g} core-hours in all:")
    for i, run in enumerate(plan["runs"]):
        params = ", ".join(f"{k}={v:.4g}" for k, v in run["params"].items()) or "-"
        pt = run.get("point")
        where = f" [slip {pt['slip']:g}, slip angle {pt['slip_angle_deg']:g} deg]" if pt else ""
        where = (f" <{run['measurement']}>" if run.get("measurement") else "") + where
        cost = run["cost"].summary() if run["cost"] is not None else "invalid, would fail: " + run["invalid"].splitlines()[-1].strip()
        print(f"  {i:3d}  {run['role']:24s} {params}{where}  ({cost})")
    _print_planned(plan, args.max_rounds)
    return 0


def _print_planned(plan: dict[str, Any], max_rounds: int) -> None:
    """The design's run counts: per candidate and round 1's total."""
    pl = plan["planned"]
    d = pl["design"]
    scr = plan.get("screen")
    print(f"design {d['name']}: {d['levels']} levels per free parameter, {d['replicates']} replicate(s), "
          f"{d['candidate_runs']} design run(s) per candidate parameter"
          + (f"; screen: cheap fidelity (dig {scr['time_fraction']:.0%}, bed length {scr['bed_fraction']:.0%}), "
             f"top {scr['top']} confirmed at full fidelity" if scr else ""))
    print(f"batch 1 holds {pl['batch1_full']} full-fidelity and {pl['batch1_cheap']} cheap run(s)")
    for name, r in pl["per_candidate"].items():
        if not r["design"]:
            print(f"  candidate {name:22s} {r['confirm']} confirming run ({r['note']})")
        elif scr:
            print(f"  candidate {name:22s} {r['cheap_design']} cheap design run(s); if confirmed {r['design']} design + "
                  f"{r['confirm']} confirming run(s) at full fidelity")
        else:
            print(f"  candidate {name:22s} {r['design']} design + {r['confirm']} confirming run(s)")
    r1 = pl["round1"]
    span = f"{r1['min']}" if r1["min"] == r1["max"] else f"{r1['min']} to {r1['max']} ({r1['note']})"
    print(f"round 1 in all (batch 1, the baseline's and the candidates' confirmations): {span} DEM run(s)")
    if pl["contention"]["max"]:
        print(f"  + at most {pl['contention']['max']} DEM run(s) of contention ({pl['contention']['note']}): "
              f"{r1['max_with_contention']} in all")
    print(f"later batches (round >= 2, up to --max-rounds {max_rounds} effects; the prediction) "
          "depend on these results; nothing was run")


def add_subcommands(subparsers: Any) -> None:
    """Add ``loop`` to the ``regomech`` parser."""
    p = subparsers.add_parser(
        "loop",
        help="calibrate against a measurement, find the effect the model lacks, report",
        description="Calibrate the [free] parameters of the model against a measurement, attribute the "
        "residual to the catalogue's effects (" + ", ".join(CATALOGUE) + "), add those that are "
        "significant, predict the other test, and write DIR/loop/{summary.json,report.md}.",
    )
    p.add_argument("measured_pos", nargs="?", type=Path, default=None, metavar="MEASURED",
                   help="measured-data sidecar TOML (see regomech.calibration.measured)")
    p.add_argument("--measured", action="append", type=Path, default=None, metavar="SIDECAR",
                   help="a measurement of a joint loop (repeat: soil shared, apparatus per measurement)")
    p.add_argument("--study", type=Path, default=None,
                   help="base study TOML (numerics, bed seed, defaults) of measurements whose sidecar has no study key")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--other", type=Path, default=None, help="a measurement of the other test (wheel <-> triaxial)")
    p.add_argument("--other-study", type=Path, default=None, help="base study of the other test (default: --study)")
    p.add_argument("--candidates", default=None,
                   help="comma-separated effects to consider (default: the whole catalogue that applies)")
    p.add_argument("--jobs", type=int, default=None, help="local: DEM runs in parallel (default: min(2, cores))")
    add_executor_arguments(p)  # --executor local|slurm and the Slurm options of `regomech sweep`
    p.add_argument("--cache", type=Path, default=None,
                   help="DEM run cache (default: DIR/loop/runs); may be shared by loops on other measurements "
                        "and reruns: a run already in it (same resolved study) is read back, not run again")
    p.add_argument("--resume", action="store_true",
                   help="rerun a loop that was stopped, on its --out/--cache: finished runs are read back, "
                        "runs left unfinished run again, runs still queued in Slurm are waited for "
                        "(refused when the cache holds no runs)")
    p.add_argument("--max-rounds", type=int, default=3, help="effects added at most (default 3)")
    p.add_argument("--design", default="standard", metavar="SIZE",
                   help="design size: small (2 levels per free parameter, 1 replicate, 1 design run per candidate "
                        "parameter), standard (3, 3, 2: the default) or full (5, 5, 3); see regomech.calibration.design")
    p.add_argument("--levels", type=int, default=None, metavar="N",
                   help="levels per free parameter, the reference included (2-5; default: the design's)")
    p.add_argument("--replicates", type=int, default=None, metavar="N",
                   help="replicate runs of the reference at bed seeds + 1 .. + N: the model's realisation scatter "
                        f"and the seed bootstrap of the intervals (0-8; default: the design's, {DEFAULT_REPLICATES} for "
                        "standard; 0 measures no model noise, and the report says so)")
    p.add_argument("--candidate-runs", type=int, default=None, metavar="N",
                   help="design runs per parameter of a DEM candidate (1-3; default: the design's)")
    p.add_argument("--screen", default=None, metavar="cheap",
                   help="multi-fidelity screening: rank the DEM candidates on cheap runs (a shorter dig on a shorter "
                        "bed), give only the top ones full design and confirming runs (wheel measurements; "
                        "regomech.calibration.fidelity)")
    p.add_argument("--screen-top", type=int, default=None, metavar="N",
                   help="candidates confirmed at full fidelity (1-5, default 1; more within the confounding margin)")
    p.add_argument("--screen-time", type=float, default=None, metavar="F",
                   help="cheap fidelity: fraction of the compared dig (0.2-1, default 0.6)")
    p.add_argument("--screen-bed", type=float, default=None, metavar="F",
                   help="cheap fidelity: fraction of the bed length (0.3-1, default 0.6)")
    p.add_argument("--no-predict", action="store_true", help="do not run the other test")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    p.add_argument("--dry-run", action="store_true",
                   help="validate everything and print the first batch of DEM runs with their estimated cost; run nothing")
    p.set_defaults(func=cmd_loop)
