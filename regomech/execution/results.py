"""Sweep results as tidy pandas tables: one row per case, and long time-series tables.

:func:`load_study` reads a study directory (the ``--out`` of ``regomech sweep``): for each
case of ``sweep.json`` its ``case.json`` (state, run time, ...), its swept parameters (columns
named by their dotted field names) and the summary of each step it has, flattened with a step
prefix: ``fill.bulk_density_kgm3`` (from the bed's ``fill/bed.json``),
``wheel.steady_torque_mean_Nm`` (``wheel/summary.json``), ``triaxial.peak.friction_angle_deg``
(``triaxial/strength.json``). Only numbers (and booleans) are kept; nested tables become
dotted names and lists are skipped. A metric named like a swept parameter (the wheel summary
repeats ``wheel.spin_rate_rads``) is dropped when it only echoes it, else kept as
``<name>.summary``. :func:`collect` writes the table to
``STUDYDIR/results.parquet`` and ``results.csv`` (atomically).
"""
from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import Any

import pandas as pd

from regomech.experiments import registry as experiments
from regomech.errors import ExecutorError, ParseError
from regomech.execution.layout import CASE_JSON, STEP_OUTPUTS, SUMMARIES_JSON, bed_root, case_dir, read_record
from regomech.execution.status import study_status, sweep_entries
from regomech.util import write_bytes_atomic, write_text_atomic

RESULTS_PARQUET = "results.parquet"
RESULTS_CSV = "results.csv"
#: Suffix of a step metric whose name is also a swept parameter (kept only if it differs).
SUMMARY_SUFFIX = ".summary"
RECORD_COLUMNS = ("run_s", "attempts", "started_at", "finished_at", "host", "reason", "fill_key")


def flatten_metrics(obj: Any, prefix: str) -> dict[str, float | int | bool]:
    """Numbers of a nested summary with dotted names (``prefix.a.b``); lists and text skipped."""
    out: dict[str, float | int | bool] = {}
    if isinstance(obj, dict):
        for key, value in obj.items():
            out.update(flatten_metrics(value, f"{prefix}.{key}" if prefix else str(key)))
    elif isinstance(obj, bool):
        out[prefix] = obj
    elif isinstance(obj, (int, float)):
        out[prefix] = obj if math.isfinite(obj) else float("nan")
    return out


def _study_dir(path: str | Path) -> Path:
    p = Path(path)
    if p.is_file() and p.suffix in (".parquet", ".csv", ".json"):
        p = p.parent
    if not (p / "sweep.json").is_file():
        raise ExecutorError(f"{p} is not a study directory (no sweep.json): give the --out of `regomech sweep`")
    return p


def _fill_summary(out_dir: Path, cdir: Path, record: dict[str, Any], fill_key: str) -> Path | None:
    outputs = record.get("outputs") or {}
    candidates = []
    if outputs.get("fill"):
        candidates.append(cdir / outputs["fill"])
    if record.get("bed_dir"):
        candidates.append(cdir / record["bed_dir"] / "bed.json")
    candidates += [cdir / STEP_OUTPUTS["fill"], bed_root(out_dir, fill_key) / STEP_OUTPUTS["fill"]]
    return next((c for c in candidates if c.is_file()), None)


def step_summaries(out_dir: Path, case_id: str, record: dict[str, Any] | None = None, fill_key: str = "") -> dict[str, Any]:
    """Each step's summary of one case, read from whichever summary files exist."""
    out_dir = Path(out_dir)
    cdir = case_dir(out_dir, case_id)
    rec = record if record is not None else (read_record(cdir / CASE_JSON) or {})
    fallback = read_record(cdir / SUMMARIES_JSON) or {}
    out: dict[str, Any] = {}
    for step in experiments.names():
        if step == "fill":
            path = _fill_summary(out_dir, cdir, rec, fill_key or rec.get("fill_key") or "")
        else:
            path = cdir / STEP_OUTPUTS[step]
            path = path if path.is_file() else None
        data = read_record(path) if path is not None else None
        if data is None and isinstance(fallback.get(step), dict):
            data = fallback[step]
        if data is not None:
            out[step] = data
    return out


def _cell(value: Any) -> Any:
    if isinstance(value, (list, dict)):
        return json.dumps(value, sort_keys=True)
    return value


def load_study(path: str | Path) -> pd.DataFrame:
    """One row per case of a study directory: ``case_id``, ``state``, the swept parameters,
    run time and record fields, then every step's metrics (``fill.n_grains``, ...)."""
    out_dir = _study_dir(path)
    entries = sweep_entries(out_dir)
    params = list(dict.fromkeys(k for e in entries for k in (e.get("params") or {})))
    statuses = study_status(out_dir, entries, query_slurm=False)
    rows: list[dict[str, Any]] = []
    metric_names: dict[str, None] = {}
    for entry, st in zip(entries, statuses):
        rec = st.record or {}
        row: dict[str, Any] = {"case_id": entry["case_id"], "index": entry.get("index"), "state": st.state}
        for name in params:
            row[name] = _cell((entry.get("params") or {}).get(name))
        for col in RECORD_COLUMNS:
            row[col] = rec.get(col, entry.get(col))
        for step, summary in step_summaries(out_dir, entry["case_id"], rec, entry.get("fill_key", "")).items():
            for name, value in flatten_metrics(summary, step).items():
                if name in params:  # e.g. the wheel summary echoes the swept wheel.spin_rate_rads
                    name = name + SUMMARY_SUFFIX
                row[name] = value
                metric_names[name] = None
        rows.append(row)
    for name in list(metric_names):  # drop echoes equal to the parameter in every case
        if name.endswith(SUMMARY_SUFFIX) and all(
            _same(r.get(name), r.get(name[: -len(SUMMARY_SUFFIX)])) for r in rows
        ):
            del metric_names[name]
    columns = ["case_id", "index", "state", *params, *RECORD_COLUMNS]
    ordered = sorted(metric_names, key=lambda n: (experiments.order_key(n.split(".", 1)[0]), n))
    df = pd.DataFrame(rows, columns=[*columns, *ordered])
    for name in params:  # a column mixing text and numbers (gravity = "mars" or 3.71) is kept as text
        kinds = _kinds(df[name])
        if str in kinds and len(kinds) > 1:
            df[name] = df[name].map(lambda v: None if _missing(v) else str(v))
    for name in ["index", "attempts", *ordered]:  # counts stay integers (nullable) next to failed cases
        kinds = {type(r[name]) for r in rows if not _missing(r.get(name))}
        if kinds == {int}:
            df[name] = df[name].astype("Int64")
        elif kinds == {bool}:
            df[name] = df[name].astype("boolean")
    return df


def _same(a: Any, b: Any) -> bool:
    if _missing(a) or _missing(b):
        return _missing(a)
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(b, bool):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=0.0)
    return bool(a == b)


def _missing(value: Any) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


def _kinds(column: pd.Series) -> set[type]:
    return {type(v) for v in column.astype(object) if not _missing(v)}


def collect(path: str | Path) -> tuple[pd.DataFrame, Path, Path]:
    """Build :func:`load_study`'s table and write ``results.parquet`` and ``results.csv``."""
    out_dir = _study_dir(path)
    df = load_study(out_dir)
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    parquet = write_bytes_atomic(out_dir / RESULTS_PARQUET, buf.getvalue())
    csv = write_text_atomic(out_dir / RESULTS_CSV, df.to_csv(index=False))
    if any(c.startswith("testbed.") for c in df.columns):  # a testbed sweep: its slip curve too
        from regomech.experiments.slip_curve import write_slip_curve

        write_slip_curve(df, out_dir)
    return df, parquet, csv


def _read_table(path: Path) -> pd.DataFrame:
    suffix = path.suffix.lower()
    try:
        if suffix == ".csv":
            return pd.read_csv(path, comment="#")
        if suffix == ".parquet":
            return pd.read_parquet(path)
        if suffix == ".json":
            data = json.loads(path.read_text())
            return pd.DataFrame(data)
    except (OSError, ValueError) as err:
        raise ParseError(f"{path}: cannot read table ({err})") from None
    from regomech.io import read_ave_time

    return read_ave_time(path)


def load_timeseries(path: str | Path, step: str = "wheel", file: str = "timeseries.csv") -> pd.DataFrame:
    """All cases' ``<step>/<file>`` in one long table with ``case_id`` (and parameter) columns.

    ``.csv``, ``.parquet`` and ``.json`` (records) are read with pandas, other files as
    LIGGGHTS ``fix ave/time`` output. Cases without the file are left out.
    """
    out_dir = _study_dir(path)
    frames = []
    for entry in sweep_entries(out_dir):
        cid = entry["case_id"]
        cdir = case_dir(out_dir, cid)
        target = cdir / step / file
        if step == "fill" and not target.is_file():
            target = bed_root(out_dir, entry.get("fill_key", "")) / "fill" / file
        if not target.is_file():
            continue
        df = _read_table(target)
        meta = {"case_id": cid, **{k: _cell(v) for k, v in (entry.get("params") or {}).items()}}
        for i, (name, value) in enumerate(meta.items()):
            if name not in df.columns:
                df.insert(i, name, value)
        frames.append(df)
    if not frames:
        return pd.DataFrame({"case_id": pd.Series(dtype=str)})
    return pd.concat(frames, ignore_index=True)
