"""Sweep subcommands of the CLI: plan, sweep, status, collect, and the per-task case / bed.

Wired into ``regomech.cli.main.build_parser`` by ``add_subcommands(sub)``. Handlers return exit
codes (0 ok, 1 error, e.g. a --out in use or holding another sweep, 2 bad study or option, 3 some case or
fill failed, 4 cases still running elsewhere or pending) and are the only sweep code that prints.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any


EXIT_OK = 0
EXIT_ERROR = 1
EXIT_CONFIG = 2
EXIT_FAILED = 3
#: ``sweep`` ended with cases still running (in another runner) or pending.
EXIT_UNFINISHED = 4
#: Written next to results.parquet/csv while the table includes unfinished cases.
UNFINISHED_MARKER = "results.UNFINISHED.txt"


def _terminate_as_exit(signum: int, frame: Any) -> None:  # noqa: ARG001 - signal handler signature
    raise SystemExit(128 + signum)


def _exit_on_sigterm() -> None:
    """SIGTERM (Slurm time limit, scancel, kill) unwinds like Ctrl-C: engines are stopped and
    the record says 'interrupted' instead of a run left half-written."""
    signal.signal(signal.SIGTERM, _terminate_as_exit)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    cells = [[_fmt(c) for c in r] for r in rows]
    widths = [max([len(h), *(len(r[i]) for r in cells)]) for i, h in enumerate(headers)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(headers, widths)).rstrip()]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]
    return "\n".join(lines)


def _out_dir(study: Path, out: Path | None) -> Path:
    """``--out`` if given; the STUDY argument itself if it is a study directory; else runs/<stem>."""
    if out is not None:
        return out
    if study.is_dir():
        return study
    return Path("runs") / study.stem


def _entries(study: Path, out_dir: Path) -> list[dict[str, Any]]:
    """Cases of the study file (when given) or of the directory's sweep.json."""
    from regomech.execution.status import sweep_entries
    from regomech.study.sweep import load_sweep

    if study.is_dir():
        return sweep_entries(out_dir)
    return load_sweep(study).to_json()["cases"]


# ---------------------------------------------------------------- plan
def cmd_plan(args: argparse.Namespace) -> int:
    from regomech.study.sweep import load_sweep

    plan = load_sweep(args.study)
    _check_case_geometry(plan)
    if args.json:
        print(json.dumps(plan.to_json(), indent=2))
        return EXIT_OK
    beds = plan.beds()
    mode = f"{plan.spec.mode} over {', '.join(plan.parameter_names)}" if plan.spec else "no [sweep]"
    print(f"study {plan.base.name}: {mode}: {len(plan.cases)} case(s), {len(beds)} shared bed(s)")
    headers = ["#", "case_id", *plan.parameter_names, "ranks", "bed"]
    rows = [[c.index, c.case_id, *(c.params[n] for n in plan.parameter_names), c.ranks, c.fill_key] for c in plan.cases]
    print(_table(headers, rows))
    print("beds (filled once, then shared):")
    for key, cases in beds.items():
        print(f"  {key}: {len(cases)} case(s): {', '.join(c.case_id for c in cases)}")
    from regomech.experiments.cost import estimate_cost

    costs = [estimate_cost(c.study, c.ranks) for c in plan.cases]
    worst = max(range(len(costs)), key=lambda i: costs[i].core_hours)
    print(f"estimated cost: {sum(c.core_hours for c in costs):.3g} core-hours for {len(costs)} case(s); "
          f"largest case {plan.cases[worst].case_id}: {costs[worst].summary()}")
    return EXIT_OK


def _check_case_geometry(plan: Any) -> None:
    """Every case's STL and wheel-in-bed checks (ConfigError naming the case and the field)."""
    from regomech.errors import ConfigError
    from regomech.experiments.geometry_checks import check_study_geometry

    for case in plan.cases:
        try:
            check_study_geometry(case.study)
        except ConfigError as err:
            raise ConfigError(f"case {case.index} ({case.case_id}): {err}") from None


# ---------------------------------------------------------------- sweep
def _print_event(event: Any) -> None:
    detail = f" {event.detail}" if event.detail else ""
    print(f"{event.kind} {event.ident}: {event.state}{detail}", flush=True)


def cmd_sweep(args: argparse.Namespace) -> int:
    from regomech.execution import local, slurm_submit
    from regomech.study.sweep import load_sweep

    from regomech.study.sweep import check_out_dir_reuse
    from regomech.util import ensure_output_dir

    if args.jobs is not None and args.jobs < 1:
        print(f"regomech: --jobs = {args.jobs} is out of range: at least 1 core slot", file=sys.stderr)
        return EXIT_CONFIG
    plan = load_sweep(args.study)
    _check_case_geometry(plan)  # a wheel too large for its bed or domain, before any fill runs
    if not args.no_cost_limits:
        from regomech.experiments.cost import check_cost, cost_caps, estimate_cost

        caps = cost_caps()
        for case in plan.cases:
            check_cost(estimate_cost(case.study, case.ranks), caps, what=f"{args.study}: case {case.index} ({case.case_id})")
    out_dir = ensure_output_dir(_out_dir(args.study, args.out))
    if not args.replace_sweep:
        check_out_dir_reuse(plan, out_dir)
    on_event = None if args.quiet else _print_event
    _exit_on_sigterm()
    if args.executor == "local":
        outcome = local.run_local(plan, out_dir, jobs=args.jobs, retry_failed=args.retry_failed, on_event=on_event)
    else:
        settings = slurm_settings(args)
        outcome = slurm_submit.run_slurm(
            plan, out_dir, settings, retry_failed=args.retry_failed, wait=not args.no_wait,
            poll_s=args.poll, timeout_s=args.timeout, on_event=on_event,
        )
    for cid, why in outcome.skipped.items():
        if not args.quiet and why != "done":
            print(f"case {cid}: skipped: {why}")
    counts = outcome.counts()
    summary = ", ".join(f"{n} {k}" for k, n in counts.items())
    if args.executor == "slurm" and args.no_wait:
        jobs = ", ".join(outcome.job_ids) or "none (nothing to run)"
        print(f"submitted Slurm jobs {jobs}; scripts in {outcome.submission_dir or out_dir / 'slurm'}")
        print(f"follow with: regomech status {args.study} --out {out_dir}")
        return EXIT_OK
    print(f"{len(outcome.states)} case(s): {summary}; outputs in {out_dir}")
    if counts.get("failed"):
        print(f"failed cases are listed by: regomech status {args.study} --out {out_dir}")
        return EXIT_FAILED
    unfinished = counts.get("running", 0) + counts.get("pending", 0)
    if unfinished:
        print(f"regomech: {unfinished} case(s) not finished ({counts.get('running', 0)} running elsewhere, "
              f"{counts.get('pending', 0)} pending); run `regomech sweep` again once they are done "
              f"(exit code {EXIT_UNFINISHED})", file=sys.stderr)
        return EXIT_UNFINISHED
    return EXIT_OK


# ---------------------------------------------------------------- status / collect
def cmd_status(args: argparse.Namespace) -> int:
    from regomech.execution.status import status_counts, study_status

    out_dir = _out_dir(args.study, args.out)
    statuses = study_status(out_dir, _entries(args.study, out_dir))
    counts = status_counts(statuses)
    if args.json:
        print(json.dumps({"counts": counts, "cases": [
            {"case_id": s.case_id, "index": s.index, "state": s.state, "detail": s.detail, "params": s.params,
             "run_s": s.run_s} for s in statuses]}, indent=2))
        return EXIT_OK
    names = list(dict.fromkeys(k for s in statuses for k in s.params))
    rows = []
    for s in statuses:
        detail = s.detail.splitlines()[0] if s.detail else ""
        run = f"{s.run_s:.1f}" if isinstance(s.run_s, (int, float)) else "-"
        rows.append([s.index, s.case_id, s.state, *(s.params.get(n, "") for n in names), run, detail[:100]])
    print(_table(["#", "case_id", "state", *names, "run_s", "detail"], rows))
    print(f"{out_dir}: " + ", ".join(f"{n} {k}" for k, n in counts.items()))
    return EXIT_OK


def cmd_collect(args: argparse.Namespace) -> int:
    from regomech.execution.results import collect

    out_dir = _out_dir(args.study, args.out)
    df, parquet, csv = collect(out_dir)
    print(f"{len(df)} case(s), {len(df.columns)} columns -> {parquet}, {csv}")
    marker = Path(parquet).parent / UNFINISHED_MARKER
    states = df["state"] if "state" in df.columns else None
    unfinished = df[~states.isin(["done", "failed"])] if states is not None else df.iloc[0:0]
    if len(unfinished):
        lines = [f"{cid}\t{state}" for cid, state in zip(unfinished["case_id"], unfinished["state"])]
        marker.write_text(
            f"results.parquet/results.csv of {out_dir} include {len(unfinished)} unfinished case(s) "
            f"(column 'state' is not 'done'):\n" + "\n".join(lines) + "\n"
        )
        counts = unfinished["state"].value_counts().to_dict()
        print(f"regomech: warning: the table includes {len(unfinished)} unfinished case(s) ("
              + ", ".join(f"{n} {k}" for k, n in counts.items()) + f"); marked by {marker}", file=sys.stderr)
    else:
        marker.unlink(missing_ok=True)
    return EXIT_OK


# ---------------------------------------------------------------- one task
def cmd_case(args: argparse.Namespace) -> int:
    from regomech.execution.runner import run_case

    _exit_on_sigterm()
    rec = run_case(args.case_dir, bed_dir=args.bed_dir, force=args.force, plots=not args.no_plots)
    print(f"case {args.case_dir.name}: {rec['state']}" + (f": {rec['reason']}" if rec.get("reason") else ""))
    if rec["state"] == "failed" and rec.get("excerpt"):
        print(rec["excerpt"], file=sys.stderr)
    return EXIT_OK if rec["state"] == "done" else EXIT_FAILED


def cmd_bed(args: argparse.Namespace) -> int:
    from regomech.execution.runner import run_bed

    _exit_on_sigterm()
    rec = run_bed(args.bed_dir, force=args.force)
    print(f"bed {args.bed_dir.name}: {rec['state']}" + (f": {rec['reason']}" if rec.get("reason") else ""))
    if rec["state"] == "failed" and rec.get("excerpt"):
        print(rec["excerpt"], file=sys.stderr)
    return EXIT_OK if rec["state"] == "done" else EXIT_FAILED


# ---------------------------------------------------------------- parser
def add_executor_arguments(p: argparse.ArgumentParser) -> None:
    """``--executor`` and the Slurm options (shared by ``sweep`` and ``loop``; read by :func:`slurm_settings`)."""
    p.add_argument("--executor", choices=("local", "slurm"), default="local",
                   help="local: processes on this machine (default); slurm: job arrays through sbatch")
    p.add_argument("--partition", default=None, help="slurm: partition (default: the cluster's default)")
    p.add_argument("--time", default="01:00:00", help="slurm: time limit per task (default 01:00:00)")
    p.add_argument("--mem", default=None, help="slurm: memory per MPI rank, e.g. 2G")
    p.add_argument("--account", default=None)
    p.add_argument("--sbatch-line", action="append", default=None, metavar="'#SBATCH ...'",
                   help="slurm: an extra #SBATCH line (repeatable)")
    p.add_argument("--max-parallel", type=int, default=None, help="slurm: array tasks running at once")
    p.add_argument("--poll", type=float, default=2.0, help="slurm: seconds between squeue polls")
    p.add_argument("--timeout", type=float, default=None, help="slurm: give up waiting after this many seconds")


def slurm_settings(args: argparse.Namespace) -> Any:
    """The :class:`~regomech.execution.slurm_submit.SlurmSettings` of :func:`add_executor_arguments`' options."""
    from regomech.execution.slurm_submit import SlurmSettings

    return SlurmSettings(
        partition=args.partition, time_limit=args.time, mem_per_task=args.mem, account=args.account,
        extra_sbatch_lines=tuple(args.sbatch_line or ()), max_parallel=args.max_parallel,
    )


def add_subcommands(subparsers: Any) -> None:
    """Add plan, sweep, status, collect, case and bed to the ``regomech`` parser."""
    p = subparsers.add_parser("plan", help="list the cases of a sweep and the beds they share, without running")
    p.add_argument("study", type=Path, help="study TOML file with a [sweep] section")
    p.add_argument("--json", action="store_true", help="print the plan as JSON")
    p.set_defaults(func=cmd_plan)

    s = subparsers.add_parser("sweep", help="run every case of a sweep (skips complete ones)")
    s.add_argument("study", type=Path)
    s.add_argument("--out", type=Path, default=None, help="study directory (default: runs/<study file stem>)")
    s.add_argument("--jobs", type=int, default=None, help="local: core slots (default: available cores)")
    s.add_argument("--retry-failed", action="store_true", help="run failed cases (and failed fills) again")
    s.add_argument("--no-wait", action="store_true", help="slurm: submit and return (follow with `regomech status`)")
    add_executor_arguments(s)
    s.add_argument("-q", "--quiet", action="store_true", help="no per-case lines")
    s.add_argument("--no-cost-limits", action="store_true", help="run cases even above the cost caps")
    s.add_argument("--replace-sweep", action="store_true",
                   help="sweep into a --out that holds another sweep (its sweep.json is replaced)")
    s.set_defaults(func=cmd_sweep)

    st = subparsers.add_parser("status", help="done/running/failed/pending cases of a sweep")
    st.add_argument("study", type=Path, help="study TOML file, or its study directory")
    st.add_argument("--out", type=Path, default=None)
    st.add_argument("--json", action="store_true")
    st.set_defaults(func=cmd_status)

    c = subparsers.add_parser("collect", help="write results.parquet and results.csv of a sweep")
    c.add_argument("study", type=Path, help="study TOML file, or its study directory")
    c.add_argument("--out", type=Path, default=None)
    c.set_defaults(func=cmd_collect)

    k = subparsers.add_parser("case", help="run one case directory of a sweep (what each task runs)")
    k.add_argument("case_dir", type=Path)
    k.add_argument("--bed-dir", type=Path, default=None, help="a finished shared fill (its fill/ directory)")
    k.add_argument("--force", action="store_true", help="run even if the case is complete")
    k.add_argument("--no-plots", action="store_true",
                   help="skip the steps' plots (the results are the same; the loop's cached runs are made so)")
    k.set_defaults(func=cmd_case)

    b = subparsers.add_parser("bed", help="fill one shared bed directory of a sweep (what each fill task runs)")
    b.add_argument("bed_dir", type=Path)
    b.add_argument("--force", action="store_true", help="fill again even if the bed is complete")
    b.set_defaults(func=cmd_bed)

