"""Closing the loop with measured data: calibrate, find the residual, attribute it to a missing effect.

The seed's loop (Knuth et al. 2012, J. Terramechanics 49, Fig. 1) goes wheel data -> DEM grain
parameters -> triaxial DEM -> bulk Mohr-Coulomb parameters, and back. :func:`run_loop` does one
leg against one measurement (:mod:`regomech.calibration.measured`) and predicts the other test:

1. **Model.** The study (``--study``) deep-merged with the measurement's ``[conditions]``; the
   steps become ``fill`` + the test; the dig lasts as long as the data, the triaxial strains as far.

2. **Comparison.** Model and measurement are compared on the measurement's own sampling: the model
   channels are interpolated onto the measured times (wheel, from the spin start) or strains
   (triaxial, per confining pressure), and both are averaged over bins (``compare.bin_s``,
   default 0.05 s; ``compare.bin_strain``, default 0.01). DEM reproduces the statistics of a dig,
   not its grain-by-grain realisation, so the loop compares bin means, not single samples.
   Per channel (and confining pressure) ``NRMSE = RMS(model - measured) / span``, span = the 1st-99th
   percentile range of the measured channel over the compared window (or, with
   ``normalisation = "noise"``, RMS of the residual in units of its noise). A channel's error is
   the mean over confining pressures; the **total error** is the mean over channels.

3. **Likelihood.** Residual bins are Gaussian with variance ``sigma_noise^2 / n_bin + s_model^2``:
   the declared measurement noise (or one estimated from the high-frequency part of the signal,
   said so in the report) averaged over the bin's samples, plus the **model noise** -- the mean
   square difference of the bins of two DEM runs that differ only in the bed seed (one replicate
   run). It is the error floor of a model with the right physics, since a real soil and the DEM
   bed are different realisations. ``chi2`` sums over all bins; ``BIC = chi2 + k ln n``
   (``k`` fitted parameters, ``n`` bins).

4. **Calibration** of the declared ``[free]`` parameters, with few DEM runs: a star design (the
   reference at mid-range, then 10 % and 90 % of each range), an output-space surrogate (each bin's
   model value as a quadratic in each parameter, additive over parameters), a bounded fit of the
   surrogate (grid, then L-BFGS-B from scipy), and one confirming DEM run at the optimum. The
   calibrated baseline is the best DEM-evaluated run. Parameter uncertainties are
   ``sqrt(diag(2 H^-1))`` of the chi2 Hessian on the surrogate (Delta chi2 = 1).

5. **Attribution.** Each candidate effect of :mod:`regomech.calibration.effects` that applies to the test is
   given two design runs at the reference (its ``design`` magnitudes), its own increments in the
   surrogate, a joint bounded fit with the free parameters (and effects already added), and one
   confirming run: 3 DEM runs per candidate; apparatus (output) effects none, they are fitted
   exactly on existing runs. A candidate's result is its best DEM-evaluated run. It is
   **significant** when ``Delta BIC < -10`` against the current model *and* the total error drops
   by at least 30 % (:data:`MIN_ERROR_DROP`). The most significant (lowest BIC) is added, and the
   search repeats on the remaining candidates (screened on the surrogate; only those predicted
   significant get a confirming run) until none is significant. The explained fraction of a
   candidate is ``1 - SS_candidate / SS_current`` of the normalised squared residuals.

6. **Other test.** The calibrated soil (``contact`` and ``grains.shape``; apparatus effects and the
   packing of this test's bed are not soil properties of the other test) runs the other test: a
   wheel calibration predicts the triaxial c and phi, a triaxial calibration the wheel's torque
   and sinkage; with ``other`` (a measurement of that test) its error is reported.

Every DEM run is a case of the executor (:mod:`regomech.execution`): a directory per hash of the
resolved study under the cache, so a repeated evaluation costs nothing; batches run in parallel.
"""
from __future__ import annotations

import copy
import itertools
import json
import math
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import pandas as pd
from scipy.optimize import minimize, minimize_scalar

from regomech.experiments import registry as experiments
from regomech.study.models import Study, read_study_dict, study_from_dict
from regomech.calibration.effects import CATALOGUE, Effect, effects_for, get_effect
from regomech.errors import ConfigError, EngineError, RegomechError
from regomech.calibration.measured import Measured, load_measured
from regomech.util import save_figure_atomic, write_json_atomic, write_text_atomic

__all__ = [
    "DELTA_BIC_MAX",
    "MIN_ERROR_DROP",
    "Comparison",
    "Evaluator",
    "RunOutput",
    "model_study_dict",
    "run_loop",
    "loop_from_files",
]

# ---------------------------------------------------------------- thresholds and design
DELTA_BIC_MAX = -10.0  # an effect must lower BIC by more than 10 ("very strong" evidence, Kass & Raftery 1995)
MIN_ERROR_DROP = 0.30  # ... and lower the total error by at least 30 % (DEM realisations differ by ~10-20 %)
SCREEN_FACTOR = 0.5  # round >= 2: confirm a candidate when the surrogate predicts half the required gains
DESIGN_FRACTIONS = (0.1, 0.9)  # free parameters: star design at 10 % and 90 % of their range (reference 50 %)
GRID_STEPS = 200  # parameter values are snapped to 1/200 of their range (runs then repeat exactly)
MAX_ROUNDS = 3
LOOP_DIR = "loop"


# ---------------------------------------------------------------- small helpers
def _deep_merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def _get(d: Mapping[str, Any], dotted: str, default: Any = None) -> Any:
    node: Any = d
    for part in dotted.split("."):
        if isinstance(node, Mapping) and part in node:
            node = node[part]
        elif isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        else:
            return default
    return node


def _snap(v: float, lo: float, hi: float) -> float:
    step = (hi - lo) / GRID_STEPS
    k = round((float(v) - lo) / step)
    return float(f"{min(hi, max(lo, lo + k * step)):.6g}")


def _same(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-9 * (1.0 + abs(a) + abs(b))


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


# ---------------------------------------------------------------- the model study
def complete_model_dict(
    d: dict[str, Any], kind: str, *, x_end: float, spin_start_s: float = 0.0, bin_width: float,
    groups: Sequence[float] = (), declared: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Set the steps and the run lengths of a model study dict so it covers data ending at ``x_end``
    (time on the data's clock, or axial strain). Shared by the loop and the synthetic generator, so
    both build the same study (and DEM run) for the same parameters."""
    declared = declared or {}
    d.pop("sweep", None)
    d["steps"] = ["fill", kind]
    if kind == "wheel":
        w = d.setdefault("wheel", {})
        w["render"] = False
        dig = math.ceil((x_end - spin_start_s + 0.01) * 100.0) / 100.0
        dec = (declared.get("wheel") or {}).get("dig_s")
        w["dig_s"] = max(dig, float(dec)) if dec is not None else dig
        w["output_every_s"] = min(float(w.get("output_every_s", 0.005)), bin_width / 8.0)
    else:
        t = d.setdefault("triaxial", {})
        if "confining_pressures_Pa" not in (declared.get("triaxial") or {}) and groups:
            t["confining_pressures_Pa"] = [float(g) for g in groups]
        if float(t.get("max_axial_strain", 0.0)) < x_end + 0.002:
            t["max_axial_strain"] = math.ceil((x_end + 0.004) * 1000.0) / 1000.0
        t["output_every_strain"] = min(float(t.get("output_every_strain", 0.001)), bin_width / 4.0)
    return d


def model_study_dict(base: Mapping[str, Any], measured: Measured) -> dict[str, Any]:
    """The study the model runs for ``measured``: the base deep-merged with its conditions, the steps
    set to fill + the test, long enough to cover the data. Validated (ConfigError on a problem)."""
    d = _deep_merge(dict(base), measured.conditions)
    if measured.kind == "wheel":
        t_end = float(measured.frame["time_s"].iloc[-1])
        if measured.compare.t_max_s is not None:
            t_end = min(t_end, measured.compare.t_max_s)
        complete_model_dict(d, "wheel", x_end=t_end, spin_start_s=measured.spin_start_s,
                            bin_width=measured.compare.bin_s, declared=measured.conditions)
    else:
        complete_model_dict(d, "triaxial", x_end=float(measured.frame["axial_strain"].max()),
                            bin_width=measured.compare.bin_strain, groups=measured.groups, declared=measured.conditions)
    study_from_dict(copy.deepcopy(d), source=f"model of {measured.sidecar_path.name}")
    return d


# ---------------------------------------------------------------- running DEM cases
@dataclass
class RunOutput:
    """One DEM evaluation: its parameters, study, outcome and (aligned) model output."""

    case_id: str
    params: dict[str, float]
    study: dict[str, Any]
    role: str
    ok: bool
    reason: str = ""
    cached: bool = False
    run_dir: Path | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    bed: dict[str, Any] = field(default_factory=dict)
    raw: pd.DataFrame | None = None  # the step's table (timeseries.csv or curves.csv)

    @property
    def effects(self) -> frozenset[str]:
        return frozenset(k.split(":", 1)[0] for k in self.params if ":" in k)


class Evaluator:
    """Runs batches of studies as DEM cases, cached by the hash of the resolved study, through
    :func:`regomech.execution.local.run_local` (one process per case, shared fills, ``cache_dir`` laid
    out as a sweep's study directory)."""

    backend = "executor"

    def __init__(self, cache_dir: Path, jobs: int | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        self.cache_dir = Path(cache_dir).absolute()
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        if jobs is None:
            from regomech.execution.local import available_cores

            jobs = max(1, min(2, available_cores()))
        self.jobs = int(jobs)
        self.log = log or (lambda msg: None)
        self.executed = 0
        self.cached = 0
        self.failed = 0
        self.batches = 0
        self._memo: dict[str, RunOutput] = {}

    # -- public
    def evaluate(self, requests: Sequence[tuple[dict[str, float], dict[str, Any], str]]) -> list[RunOutput]:
        """Run ``(params, study dict, role)`` requests (one parallel batch); same order out.

        A study that does not validate gives a failed RunOutput (its reason), not an exception."""
        import hashlib

        from regomech.study.sweep import case_id

        prepared: list[tuple[str, Study | None, str]] = []
        for _params, sd, role in requests:
            try:
                study = study_from_dict(copy.deepcopy(sd), source=f"loop run ({role})")
            except ConfigError as err:
                blob = json.dumps(sd, sort_keys=True, default=str).encode()
                prepared.append(("invalid-" + hashlib.sha256(blob).hexdigest()[:12], None, str(err)))
                continue
            prepared.append((case_id(study), study, ""))
        todo: dict[str, Study] = {}
        for cid, maybe, _ in prepared:
            if maybe is not None and cid not in self._memo and cid not in todo:
                todo[cid] = maybe
        fresh: dict[str, Study] = {}
        if todo:
            fresh = {cid: s for cid, s in todo.items() if not self._complete(cid)}
            n_cached = len(todo) - len(fresh)
            self.cached += n_cached
            if fresh:
                self.batches += 1
                self.log(f"  DEM batch {self.batches}: {len(fresh)} run(s) on {self.jobs} job(s)"
                         + (f", {n_cached} from the cache" if n_cached else ""))
                t0 = time.monotonic()
                self._run_executor(fresh)
                self.executed += len(fresh)
                self.log(f"  DEM batch {self.batches} done in {time.monotonic() - t0:.0f} s")
        out: list[RunOutput] = []
        for (params, sd, role), (cid, maybe, reason) in zip(requests, prepared):
            if maybe is None:
                out.append(RunOutput(cid, dict(params), sd, role, False, reason=reason))
                continue
            if cid not in self._memo:
                self._memo[cid] = self._read(cid, maybe)
                if not self._memo[cid].ok:
                    self.failed += 1
            b = self._memo[cid]
            out.append(RunOutput(cid, dict(params), b.study or maybe.model_dump(mode="json"), role, b.ok, b.reason,
                                 cid not in fresh, b.run_dir, b.summary, b.bed, b.raw))
        return out

    @property
    def counts(self) -> dict[str, int]:
        return {"dem_runs": self.executed, "cached": self.cached, "failed": self.failed, "batches": self.batches}

    # -- backends
    def _case_dir(self, cid: str) -> Path:
        return self.cache_dir / "cases" / cid

    def _complete(self, cid: str) -> bool:
        from regomech.execution.layout import CASE_JSON, read_record
        from regomech.execution.status import case_complete

        cdir = self._case_dir(cid)
        rec = read_record(cdir / CASE_JSON)
        if rec is None:
            return False
        if rec.get("state") == "failed":
            return True  # a deterministic failure is not run again
        return bool(case_complete(cdir, rec))

    def _run_executor(self, fresh: dict[str, Study]) -> None:
        from regomech.execution import local
        from regomech.experiments.fill import fill_key
        from regomech.study.sweep import Case, SweepPlan

        cases = tuple(Case(i, cid, {"loop_case": i}, s, fill_key(s)) for i, (cid, s) in enumerate(fresh.items()))
        plan = SweepPlan(cases[0].study, None, cases, source="regomech loop", parameter_names=())
        local.run_local(plan, self.cache_dir, jobs=self.jobs, retry_failed=False)

    def _read(self, cid: str, study: Study) -> RunOutput:
        cdir = self._case_dir(cid)
        kind = "wheel" if "wheel" in study.steps else "triaxial"
        rec_path = cdir / "case.json"
        try:
            rec = json.loads(rec_path.read_text())
        except (OSError, ValueError):
            return RunOutput(cid, {}, {}, "", False, reason=f"no record in {cdir}", run_dir=cdir)
        if rec.get("state") != "done":
            reason = rec.get("reason") or f"case state {rec.get('state')}"
            return RunOutput(cid, {}, {}, "", False, reason=reason, run_dir=cdir)
        exp = experiments.get(kind)
        try:
            if exp.table_file is None:
                raise ValueError(f"experiment {kind!r} declares no table file")
            raw = pd.read_csv(cdir / exp.table_file)
            summary = exp.read_summary(cdir)
        except (OSError, ValueError) as err:
            return RunOutput(cid, {}, {}, "", False, reason=f"outputs of {cdir} unreadable: {err}", run_dir=cdir)
        bed: dict[str, Any] = {}
        fill_rel = (rec.get("outputs") or {}).get("fill")
        if fill_rel:
            try:
                b = json.loads((cdir / fill_rel).read_text())
                bed = {k: b.get(k) for k in ("n_grains", "bulk_density_kgm3", "porosity", "surface_height_m")}
                bed["layers"] = [{k: lay.get(k) for k in ("name", "bulk_density_kgm3", "z_top_m")} for lay in b.get("layers", [])]
            except (OSError, ValueError):
                pass
        return RunOutput(cid, {}, study.model_dump(mode="json"), "", True, run_dir=cdir, summary=summary, bed=bed, raw=raw)


# ---------------------------------------------------------------- aligning model output
def model_frame(run: RunOutput, measured: Measured) -> pd.DataFrame:
    """The model's output of ``run`` on the measurement's axes: columns ``group``, ``x`` and the
    channels (wheel: time on the data's clock, dig phase only; triaxial: strain, per sigma3)."""
    if run.raw is None:
        raise EngineError(f"run {run.case_id} has no output")
    raw = run.raw
    if measured.kind == "wheel":
        dt = float(run.summary.get("dt_s") or Study.model_validate(run.study).dt_s())
        settle_s = float(_get(run.study, "wheel.settle_s", 0.0))
        t_spin = int(round(settle_s / dt)) * dt
        ts = raw.sort_values("time_s")
        sink = ts["sinkage_m"].to_numpy(dtype=float)
        if measured.sinkage_zero == "spin_start":
            sink = sink - float(np.interp(t_spin, ts["time_s"].to_numpy(), sink))
        out = pd.DataFrame({
            "group": 0.0,
            "x": ts["time_s"].to_numpy(dtype=float) - t_spin + measured.spin_start_s,
            "torque_Nm": ts["torque_Nm"].to_numpy(dtype=float),
            "sinkage_m": sink,
            "force_z_N": ts["force_z_N"].to_numpy(dtype=float),
        })
        phase = ts["phase"].astype(str).to_numpy()
        return out[phase == "dig"].reset_index(drop=True)
    groups = np.array(measured.groups)
    rows = []
    for s3, g in raw.groupby("sigma3_Pa"):
        j = int(np.argmin(np.abs(groups - s3)))
        if abs(groups[j] - s3) > 0.02 * groups[j]:
            continue
        g = g.sort_values("axial_strain")
        part = pd.DataFrame({"group": groups[j], "x": g["axial_strain"].to_numpy(dtype=float)})
        for c in ("deviator_stress_Pa", "volumetric_strain"):
            if c in g.columns:
                part[c] = g[c].to_numpy(dtype=float)
        rows.append(part)
    if not rows:
        raise EngineError(f"run {run.case_id}: no triaxial test matches the measured confining pressures {list(groups)}")
    return pd.concat(rows, ignore_index=True)


# ---------------------------------------------------------------- comparison
@dataclass
class _Series:
    channel: str
    group: float
    sel: np.ndarray  # measured rows in the window (indices into the frame)
    bin_of: np.ndarray  # bin of each selected row
    counts: np.ndarray
    centres: np.ndarray
    meas: np.ndarray  # measured bin means
    sigma: np.ndarray  # measurement noise of each bin mean
    scale: float  # normalisation of this series' RMSE
    offset: int  # position in the bin vector


class Comparison:
    """Bins of a measurement, and the errors of any model output against them (see module doc)."""

    def __init__(self, measured: Measured) -> None:
        self.m = measured
        df = measured.frame
        xcol = measured.x_column
        self.series: list[_Series] = []
        offset = 0
        for group in measured.groups:
            if measured.kind == "triaxial":
                rows = np.flatnonzero(df["sigma3_Pa"].to_numpy() == group)
                width = measured.compare.bin_strain
                x = df[xcol].to_numpy()[rows]
                x0 = float(x.min())
                x1 = float(x.max())
            else:
                t = df[xcol].to_numpy()
                t1 = float(t[-1]) if measured.compare.t_max_s is None else min(float(t[-1]), measured.compare.t_max_s)
                rows = np.flatnonzero((t >= measured.spin_start_s) & (t <= t1))
                width = measured.compare.bin_s
                x = t[rows]
                x0, x1 = measured.spin_start_s, t1
            n_full = int(math.floor((x1 - x0) / width + 1e-9))
            extra = (x1 - x0) - n_full * width
            n_bins = max(1, n_full + (1 if extra >= 0.5 * width else 0))
            b = np.floor((x - x0) / width + 1e-12).astype(int)
            b = np.where(b == n_full, min(n_full, n_bins - 1), b)
            keep = (b >= 0) & (b < n_bins)
            rows, x, b = rows[keep], x[keep], b[keep]
            counts = np.bincount(b, minlength=n_bins)
            good = np.flatnonzero(counts >= 2)
            remap = -np.ones(n_bins, dtype=int)
            remap[good] = np.arange(len(good))
            keep = remap[b] >= 0
            rows, x, b = rows[keep], x[keep], remap[b[keep]]
            counts = np.bincount(b, minlength=len(good))
            centres = np.bincount(b, weights=x, minlength=len(good)) / counts
            for c in measured.channels:
                v = df[c].to_numpy()[rows]
                meas = np.bincount(b, weights=v, minlength=len(good)) / counts
                sig = measured.noise[c] / np.sqrt(counts)
                lo, hi = np.percentile(v, [1, 99]) if len(v) else (0.0, 0.0)
                span = float(hi - lo)
                if not span > 0:
                    span = float(np.max(np.abs(v))) if len(v) and np.max(np.abs(v)) > 0 else 1.0
                self.series.append(_Series(c, float(group), rows, b, counts, centres, meas, sig, span, offset))
                offset += len(good)
        self.size = offset
        if self.size < 3:
            raise ConfigError(f"{measured.data_path}: fewer than 3 comparison bins; use smaller compare bins or more data")
        self.meas = np.concatenate([s.meas for s in self.series])
        self.sigma2 = np.concatenate([s.sigma**2 for s in self.series])
        self.model_var = np.zeros(self.size)
        self.model_noise: dict[str, Any] = {"method": "none (no replicate run)", "per_channel": {}}

    # -- model vectors
    def bins_of(self, frame: pd.DataFrame) -> np.ndarray:
        """Model bin means (the model interpolated onto the measured samples, then binned)."""
        xcol = self.m.x_column
        x_all = self.m.frame[xcol].to_numpy()
        y = np.empty(self.size)
        for s in self.series:
            part = frame[frame["group"] == s.group] if "group" in frame.columns else frame
            if len(part) < 2 or s.channel not in part.columns:
                raise EngineError(f"model output has no {s.channel} for group {s.group:g}")
            mx = part["x"].to_numpy(dtype=float)
            order = np.argsort(mx, kind="stable")
            vals = np.interp(x_all[s.sel], mx[order], part[s.channel].to_numpy(dtype=float)[order])
            y[s.offset:s.offset + len(s.meas)] = np.bincount(s.bin_of, weights=vals, minlength=len(s.meas)) / s.counts
        return y

    def to_frame(self, y: np.ndarray) -> pd.DataFrame:
        """Bin vector -> wide frame (group, bin, x, channels) for output effects."""
        groups: dict[float, dict[str, Any]] = {}
        for s in self.series:
            g = groups.setdefault(s.group, {"group": s.group, "x": s.centres, "bin": np.arange(len(s.centres))})
            g[s.channel] = y[s.offset:s.offset + len(s.meas)]
        return pd.concat([pd.DataFrame(g) for g in groups.values()], ignore_index=True)

    def from_frame(self, frame: pd.DataFrame) -> np.ndarray:
        y = np.empty(self.size)
        for s in self.series:
            part = frame[frame["group"] == s.group].sort_values("bin")
            y[s.offset:s.offset + len(s.meas)] = part[s.channel].to_numpy(dtype=float)
        return y

    def apply_outputs(self, y: np.ndarray, outputs: Sequence[tuple[Effect, dict[str, float]]]) -> np.ndarray:
        if not outputs:
            return y
        frame = self.to_frame(y)
        for effect, values in outputs:
            frame = effect.output(frame, values)
        return self.from_frame(frame)

    # -- errors
    def chi2(self, y: np.ndarray) -> float:
        r = y - self.meas
        return float(np.sum(r * r / (self.sigma2 + self.model_var)))

    def errors(self, y: np.ndarray) -> dict[str, Any]:
        r = y - self.meas
        series = []
        per_channel: dict[str, list[float]] = {}
        ss = 0.0
        for s in self.series:
            rs = r[s.offset:s.offset + len(s.meas)]
            if self.m.compare.normalisation == "noise":
                e = float(np.sqrt(np.mean((rs / s.sigma) ** 2)))
            else:
                e = float(np.sqrt(np.mean(rs**2)) / s.scale)
            ss += float(np.mean((rs / s.scale) ** 2))
            per_channel.setdefault(s.channel, []).append(e)
            series.append({"channel": s.channel, "group": s.group, "nrmse": e, "bins": int(len(rs)),
                           "rmse": float(np.sqrt(np.mean(rs**2))), "scale": s.scale})
        channels = {c: float(np.mean(v)) for c, v in per_channel.items()}
        return {"total": float(np.mean(list(channels.values()))), "channels": channels, "series": series, "ss": ss}

    def set_model_noise(self, y_ref: np.ndarray, y_rep: np.ndarray) -> None:
        """Model noise from a replicate (bed seed + 1): mean square bin difference per series."""
        d = y_rep - y_ref
        info: dict[str, Any] = {}
        for s in self.series:
            ds = d[s.offset:s.offset + len(s.meas)]
            v = float(np.mean(ds**2))
            self.model_var[s.offset:s.offset + len(s.meas)] = v
            info.setdefault(s.channel, []).append(math.sqrt(v))
        self.model_noise = {
            "method": "replicate: RMS difference of the bins of two DEM runs differing only in bed.seed",
            "per_channel": {c: float(np.mean(v)) for c, v in info.items()},
        }


# ---------------------------------------------------------------- parameters and surrogate
@dataclass(frozen=True)
class PSpec:
    """A fitted parameter: a free study field, or a parameter of an effect (DEM or output)."""

    key: str
    lo: float
    hi: float
    role: str  # "free" | "dem" | "output"
    effect: str | None = None
    param: str | None = None
    unit: str = ""


def _param_value(run_params: Mapping[str, float], key: str, study_dict: Mapping[str, Any]) -> float:
    """A run's value of ``key`` (an inactive effect's parameter reads as its off value)."""
    if key in run_params:
        return float(run_params[key])
    if ":" in key:
        eff, par = key.split(":", 1)
        p = next(pp for pp in get_effect(eff).params if pp.name == par)
        return p.off_value(study_dict)
    v = _get(study_dict, key)
    return float(v) if v is not None else float("nan")


class Increment:
    """A parameter's effect on every bin: a polynomial (degree <= 2) through star-design runs."""

    def __init__(self, key: str, xs: np.ndarray, dys: np.ndarray, base_id: str) -> None:
        self.key, self.base_id = key, base_id
        self.xs = np.asarray(xs, dtype=float)
        deg = min(2, len(self.xs) - 1)
        self.x0 = float(np.mean(self.xs))
        self.sx = float(np.ptp(self.xs)) or 1.0
        self.coef = np.polyfit((self.xs - self.x0) / self.sx, np.asarray(dys), deg)  # (deg+1, nbins)

    def __call__(self, v: float) -> np.ndarray:
        u = (float(v) - self.x0) / self.sx
        powers = u ** np.arange(self.coef.shape[0] - 1, -1, -1)
        return powers @ self.coef

    @property
    def hull(self) -> tuple[float, float]:
        return float(self.xs.min()), float(self.xs.max())


class Surrogate:
    """Additive output-space surrogate around an anchor run: y(p) = y_A + sum_j [D_j(p_j) - D_j(a_j)]."""

    def __init__(self, anchor: RunOutput, y_anchor: np.ndarray, increments: dict[str, Increment]) -> None:
        self.anchor, self.y_anchor, self.inc = anchor, y_anchor, increments
        self.a = {k: _param_value(anchor.params, k, anchor.study) for k in increments}
        self._d0 = {k: inc(self.a[k]) for k, inc in increments.items()}

    def __call__(self, p: Mapping[str, float]) -> np.ndarray:
        y = self.y_anchor.copy()
        for k, inc in self.inc.items():
            if k in p:
                y = y + inc(p[k]) - self._d0[k]
        return y


def build_increments(runs: Sequence[RunOutput], vectors: Mapping[str, np.ndarray], keys: Sequence[str],
                     anchor: RunOutput) -> dict[str, Increment]:
    """For each key, the star family (a base run and runs differing from it in that key only) with the
    most points (ties: the base nearest the anchor)."""
    usable = [r for r in runs if r.ok and r.role != "replicate" and r.case_id in vectors]
    out: dict[str, Increment] = {}
    for key in keys:
        best: tuple[int, int, RunOutput, list[RunOutput]] | None = None
        for base in usable:
            members = []
            for r in usable:
                if r is base:
                    continue
                diff = _differs(base, r)
                if diff == {key}:
                    members.append(r)
            if not members:
                continue
            levels = {round(_param_value(m.params, key, m.study), 12) for m in members}
            levels.discard(round(_param_value(base.params, key, base.study), 12))
            n = len(levels)
            dist = len(_differs(base, anchor))
            if best is None or (n, -dist) > (best[0], -best[1]):
                best = (n, dist, base, members)
        if best is None or best[0] < 1:
            continue
        _, _, base, members = best
        xb = _param_value(base.params, key, base.study)
        pts: dict[float, list[np.ndarray]] = {round(xb, 12): [np.zeros_like(vectors[base.case_id])]}
        for m in members:
            x = round(_param_value(m.params, key, m.study), 12)
            pts.setdefault(x, []).append(vectors[m.case_id] - vectors[base.case_id])
        xs = np.array(sorted(pts))
        dys = np.array([np.mean(pts[x], axis=0) for x in xs])
        out[key] = Increment(key, xs, dys, base.case_id)
    return out


def _differs(a: RunOutput, b: RunOutput) -> set[str]:
    keys = set(a.params) | set(b.params)
    out = set()
    for k in keys:
        va = _param_value(a.params, k, a.study)
        vb = _param_value(b.params, k, b.study)
        if not _same(va, vb):
            out.add(k)
    return out


# ---------------------------------------------------------------- fitting
def _objective(comp: Comparison, sur: Surrogate | None, y_fixed: np.ndarray | None, specs: Sequence[PSpec],
               fixed: Mapping[str, float], outputs_fixed: Sequence[tuple[Effect, dict[str, float]]]) -> Callable[[np.ndarray], float]:
    out_specs = [s for s in specs if s.role == "output"]

    def f(u: np.ndarray) -> float:
        p = dict(fixed)
        for s, v in zip(specs, u):
            p[s.key] = float(v)
        y = sur(p) if sur is not None else np.array(y_fixed)
        outs = list(outputs_fixed)
        by_eff: dict[str, dict[str, float]] = {}
        for s in out_specs:
            by_eff.setdefault(s.effect or "", {})[s.param or ""] = p[s.key]
        for eff, vals in by_eff.items():
            outs.append((get_effect(eff), vals))
        return comp.chi2(comp.apply_outputs(y, outs))

    return f


def fit_bounded(f: Callable[[np.ndarray], float], bounds: Sequence[tuple[float, float]],
                start: Sequence[float] | None = None) -> tuple[np.ndarray, float]:
    """Bounded minimum of a cheap function: a grid, then L-BFGS-B (or bounded Brent in 1-D)."""
    k = len(bounds)
    if k == 0:
        return np.array([]), f(np.array([]))
    if k == 1:
        lo, hi = bounds[0]
        grid = np.linspace(lo, hi, 41)
        vals = np.array([f(np.array([g])) for g in grid])
        i = int(np.argmin(vals))
        a, b = grid[max(0, i - 1)], grid[min(len(grid) - 1, i + 1)]
        if b > a:
            res = minimize_scalar(lambda x: f(np.array([x])), bounds=(a, b), method="bounded",
                                  options={"xatol": 1e-4 * (hi - lo)})
            if res.fun < vals[i]:
                return np.array([float(res.x)]), float(res.fun)
        return np.array([grid[i]]), float(vals[i])
    n = {2: 15, 3: 9, 4: 6}.get(k, 4)
    axes = [np.linspace(lo, hi, n) for lo, hi in bounds]
    pts = np.array(list(itertools.product(*axes))) if n**k <= 5000 else np.random.default_rng(0).uniform(
        [b[0] for b in bounds], [b[1] for b in bounds], size=(4000, k))
    if start is not None:
        pts = np.vstack([pts, np.clip(np.asarray(start, dtype=float), [b[0] for b in bounds], [b[1] for b in bounds])])
    vals = np.array([f(p) for p in pts])
    best_u, best_v = pts[int(np.argmin(vals))], float(vals.min())
    for i in np.argsort(vals)[:3]:
        res = minimize(f, pts[i], method="L-BFGS-B", bounds=bounds)
        if res.fun < best_v:
            best_u, best_v = np.asarray(res.x, dtype=float), float(res.fun)
    return best_u, best_v


def curvature_sigma(f: Callable[[np.ndarray], float], u: np.ndarray, bounds: Sequence[tuple[float, float]]) -> list[float | None]:
    """1-sigma of each parameter from the chi2 Hessian at ``u`` (Delta chi2 = 1: cov = 2 H^-1)."""
    k = len(u)
    if k == 0:
        return []
    h = np.array([max(1e-9, 0.02 * (b[1] - b[0])) for b in bounds])
    lo = np.array([b[0] for b in bounds])
    hi = np.array([b[1] for b in bounds])
    c = np.clip(u, lo + h, hi - h)
    f0 = f(c)
    H = np.zeros((k, k))
    for i in range(k):
        ei = np.zeros(k)
        ei[i] = h[i]
        H[i, i] = (f(c + ei) - 2 * f0 + f(c - ei)) / h[i] ** 2
        for j in range(i + 1, k):
            ej = np.zeros(k)
            ej[j] = h[j]
            H[i, j] = H[j, i] = (f(c + ei + ej) - f(c + ei - ej) - f(c - ei + ej) + f(c - ei - ej)) / (4 * h[i] * h[j])
    out: list[float | None] = []
    try:
        cov = 2.0 * np.linalg.inv(H)
        diag = np.diag(cov)
        if np.all(diag > 0) and np.all(np.linalg.eigvalsh(H) > 0):
            return [float(math.sqrt(d)) for d in diag]
    except np.linalg.LinAlgError:
        pass
    for i in range(k):
        out.append(float(math.sqrt(2.0 / H[i, i])) if H[i, i] > 0 else None)
    return out


# ---------------------------------------------------------------- scores
@dataclass
class Score:
    run: RunOutput
    chi2: float
    k: int
    n: int
    errors: dict[str, Any]
    outputs: dict[str, dict[str, float]]  # fitted output-effect parameters, per effect
    y: np.ndarray

    @property
    def bic(self) -> float:
        return self.chi2 + self.k * math.log(self.n)

    @property
    def aic(self) -> float:
        return self.chi2 + 2 * self.k

    @property
    def total(self) -> float:
        return float(self.errors["total"])


# ---------------------------------------------------------------- the loop
@dataclass
class _State:
    effects: tuple[str, ...]  # added effects, in order
    score: Score
    params: dict[str, float]  # free + DEM-effect params of the anchor run, + output params

    @property
    def anchor(self) -> RunOutput:
        return self.score.run


class _Loop:
    def __init__(self, measured: Measured, base: Mapping[str, Any], evaluator: Evaluator,
                 candidates: Sequence[str] | None, log: Callable[[str], None],
                 max_rounds: int, model_noise: bool) -> None:
        self.m = measured
        self.ev = evaluator
        self.log = log
        self.max_rounds = max_rounds
        self.use_replicate = model_noise
        self.model = model_study_dict(base, measured)
        self.kind = measured.kind
        self.comp = Comparison(measured)
        self.runs: list[RunOutput] = []
        self.vectors: dict[str, np.ndarray] = {}
        self.free = [PSpec(k, float(lo), float(hi), "free") for k, (lo, hi) in measured.free.items()]
        self.scale = measured.channel_scale()
        self.not_applicable: list[dict[str, str]] = []
        self.cands: list[Effect] = []
        pool = effects_for(self.kind) if candidates is None else [get_effect(c) for c in candidates]
        for e in (CATALOGUE.values() if candidates is None else pool):
            if candidates is not None and e.name not in candidates:
                continue
            ok, why = e.applicable(self.kind, measured.conditions)
            if ok and e.name in measured.effects.exclude:
                ok, why = False, "excluded by the sidecar ([effects] exclude)"
            if ok:
                self.cands.append(e)
            else:
                self.not_applicable.append({"name": e.name, "reason": why})
        for key in measured.effects.bounds:
            eff = key.split(":", 1)[0]
            if eff not in CATALOGUE:
                raise ConfigError(f"{measured.sidecar_path}: [effects] bounds names unknown effect {eff!r}")

    # -- parameters
    def effect_specs(self, e: Effect, study_dict: Mapping[str, Any]) -> list[PSpec]:
        out = []
        for p in e.params:
            lo, hi = e.bounds(p, self.scale, study_dict)
            over = self.m.effects.bounds.get(e.key(p.name))
            if over is not None:
                lo, hi = float(over[0]), float(over[1])
            out.append(PSpec(e.key(p.name), lo, hi, "output" if not e.needs_dem else "dem", e.name, p.name, p.unit))
        return out

    def study_for(self, params: Mapping[str, float], role: str = "") -> dict[str, Any]:
        from regomech.study.sweep import set_dotted

        d = copy.deepcopy(self.model)
        for s in self.free:
            if s.key in params:
                set_dotted(d, s.key, float(params[s.key]))
        by_eff: dict[str, dict[str, float]] = {}
        for k, v in params.items():
            if ":" in k:
                eff, par = k.split(":", 1)
                if get_effect(eff).needs_dem:
                    by_eff.setdefault(eff, {})[par] = float(v)
        for name in CATALOGUE:  # catalogue order, so a study is the same whatever the order of addition
            if name in by_eff:
                d = get_effect(name).study(d, by_eff[name])
        if role == "replicate":
            d.setdefault("bed", {})["seed"] = int(_get(d, "bed.seed", 12345)) + 1
        return d

    def run(self, requests: Sequence[tuple[dict[str, float], str]]) -> list[RunOutput]:
        reqs = []
        for params, role in requests:
            dem_params = {k: v for k, v in params.items() if ":" not in k or get_effect(k.split(":")[0]).needs_dem}
            reqs.append((dem_params, self.study_for(dem_params, role), role))
        outs = self.ev.evaluate(reqs)
        for o in outs:
            if o.ok and o.case_id not in self.vectors:
                try:
                    self.vectors[o.case_id] = self.comp.bins_of(model_frame(o, self.m))
                except (EngineError, KeyError, ValueError) as err:
                    o.ok, o.reason = False, f"output not comparable: {err}"
            if not o.ok:
                self.log(f"    run {o.case_id} ({o.role}) failed: {o.reason.splitlines()[0] if o.reason else ''}")
            self.runs.append(o)
        return outs

    # -- scoring
    def score(self, run: RunOutput, output_effects: Sequence[str], k: int) -> Score:
        y = self.vectors[run.case_id]
        specs = [s for e in output_effects for s in self.effect_specs(get_effect(e), run.study)]
        fitted: dict[str, dict[str, float]] = {}
        if specs:
            f = _objective(self.comp, None, y, specs, {}, [])
            u, _ = fit_bounded(f, [(s.lo, s.hi) for s in specs])
            for s, v in zip(specs, u):
                fitted.setdefault(s.effect or "", {})[s.param or ""] = float(v)
        yo = self.comp.apply_outputs(y, [(get_effect(e), v) for e, v in fitted.items()])
        return Score(run, self.comp.chi2(yo), k, self.comp.size, self.comp.errors(yo), fitted, yo)

    def family(self, dem_effects: set[str]) -> list[RunOutput]:
        return [r for r in self.runs if r.ok and r.role != "replicate" and set(r.effects) == dem_effects]

    def best(self, runs: Sequence[RunOutput], output_effects: Sequence[str], k: int) -> Score | None:
        scores = [self.score(r, output_effects, k) for r in runs if r.case_id in self.vectors]
        return min(scores, key=lambda s: s.chi2) if scores else None

    # -- surrogate fit of a model (free + effects) around an anchor
    def surrogate_fit(
        self, anchor: RunOutput, effects: Sequence[str], start: Mapping[str, float]
    ) -> tuple[dict[str, float], float, list[PSpec], Callable[[np.ndarray], float], np.ndarray]:
        specs: list[PSpec] = list(self.free)
        for e in effects:
            specs += self.effect_specs(get_effect(e), anchor.study)
        dem_keys = [s.key for s in specs if s.role != "output"]
        inc = build_increments(self.runs, self.vectors, dem_keys, anchor)
        fit_specs = []
        for s in specs:
            if s.role == "output":
                fit_specs.append(s)
            elif s.key in inc:
                lo, hi = inc[s.key].hull
                w = hi - lo
                if s.role == "dem":
                    lo, hi = max(s.lo, lo - 0.1 * w), min(s.hi, hi + 0.1 * w)
                else:
                    lo, hi = s.lo, s.hi
                fit_specs.append(PSpec(s.key, lo, hi, s.role, s.effect, s.param, s.unit))
        sur = Surrogate(anchor, self.vectors[anchor.case_id], inc)
        fixed = {s.key: _param_value(anchor.params, s.key, anchor.study) for s in specs if s.role != "output"}
        f = _objective(self.comp, sur, None, fit_specs, fixed, [])
        x0 = [start.get(s.key, fixed.get(s.key, 0.5 * (s.lo + s.hi))) for s in fit_specs]
        u, val = fit_bounded(f, [(s.lo, s.hi) for s in fit_specs], x0)
        p = dict(fixed)
        for s, v in zip(fit_specs, u):
            p[s.key] = _snap(float(v), s.lo, s.hi) if s.role != "output" else float(v)
        return p, val, fit_specs, f, u

    def confirm_request(self, p: Mapping[str, float], effects: Sequence[str]) -> dict[str, float]:
        req = {k: v for k, v in p.items() if ":" not in k or (k.split(":")[0] in effects and get_effect(k.split(":")[0]).needs_dem)}
        return req

    # -- the procedure
    def reference_params(self) -> dict[str, float]:
        """The free parameters at the middle of their bounds: the reference run."""
        return {s.key: _snap(s.lo + 0.5 * (s.hi - s.lo), s.lo, s.hi) for s in self.free}

    def batch1_requests(
        self, ref: dict[str, float]
    ) -> tuple[list[tuple[dict[str, float], str]], dict[str, list[dict[str, float]]]]:
        """The first batch of DEM runs (its requests and each candidate's design points); shared by
        :meth:`execute` and the dry run, so ``loop --dry-run`` lists exactly what would run first."""
        # batch 1: reference, star design of the free parameters, replicate, candidate designs
        reqs: list[tuple[dict[str, float], str]] = [(dict(ref), "reference")]
        for s in self.free:
            for frac in DESIGN_FRACTIONS:
                reqs.append(({**ref, s.key: _snap(s.lo + frac * (s.hi - s.lo), s.lo, s.hi)}, "baseline-design"))
        if self.use_replicate:
            reqs.append((dict(ref), "replicate"))
        ref_study = self.study_for(ref)
        designs: dict[str, list[dict[str, float]]] = {}
        for e in self.cands:
            if not e.needs_dem:
                continue
            for ps in self.effect_specs(e, ref_study):
                p = next(pp for pp in e.params if pp.name == ps.param)
                off = p.off_value(ref_study)
                for v in p.design_values(off, ps.lo, ps.hi):
                    req = {**ref, ps.key: _snap(v, ps.lo, ps.hi)}
                    designs.setdefault(e.name, []).append(req)
                    reqs.append((req, f"design:{e.name}"))
        return reqs, designs

    def execute(self) -> dict[str, Any]:
        t0 = time.monotonic()
        m = self.m
        log = self.log
        ref = self.reference_params()
        log(f"loop: {m.kind} measurement {m.name} ({len(m.frame)} rows, {self.comp.size} bins, channels "
            f"{', '.join(m.channels)}); free {', '.join(s.key for s in self.free) or 'none'}; candidates "
            f"{', '.join(e.name for e in self.cands) or 'none'}")
        reqs, designs = self.batch1_requests(ref)
        log(f"batch 1: reference, {len(self.free) * len(DESIGN_FRACTIONS)} design run(s) of the free parameters, "
            f"{'1 replicate, ' if self.use_replicate else ''}{sum(len(v) for v in designs.values())} candidate design run(s)")
        outs = self.run(reqs)
        reference = outs[0]
        if not reference.ok:
            raise EngineError(f"the reference run of the baseline failed: {reference.reason}")
        if self.use_replicate:
            rep = next(o for o in outs if o.role == "replicate")
            if rep.ok and rep.case_id in self.vectors:
                self.comp.set_model_noise(self.vectors[reference.case_id], self.vectors[rep.case_id])
            else:
                self.comp.model_noise = {"method": f"replicate failed ({rep.reason}); model noise 0", "per_channel": {}}
        # batch 2: confirm the baseline fit and every candidate's joint fit
        k0 = len(self.free)
        fits: dict[str, dict[str, Any]] = {}
        p_base, _, _, _, _ = self.surrogate_fit(reference, [], ref)
        confirm: list[tuple[dict[str, float], str]] = [(self.confirm_request(p_base, []), "baseline-confirm")]
        for e in self.cands:
            p_c, chi_pred, specs, _, _ = self.surrogate_fit(reference, [e.name], ref)
            fits[e.name] = {"surrogate": p_c, "chi2_pred": chi_pred}
            if e.needs_dem and not any(s.effect == e.name for s in specs):
                continue  # no design run came back: nothing to fit
            confirm.append((self.confirm_request(p_c, [e.name]), f"confirm:{e.name}"))
        log(f"batch 2: baseline calibration and {len(self.cands)} candidate fit(s), one confirming run each")
        self.run(confirm)
        base_score = self.best(self.family(set()), [], k0)
        assert base_score is not None
        state = _State((), base_score, {**base_score.run.params})
        baseline = state
        log(f"baseline: error {base_score.total:.4g} (" + ", ".join(f"{c} {v:.3g}" for c, v in base_score.errors["channels"].items())
            + f"), chi2 {base_score.chi2:.4g}, BIC {base_score.bic:.4g}, at "
            + ", ".join(f"{k}={_fmt(v)}" for k, v in base_score.run.params.items()))
        rounds: list[dict[str, Any]] = []
        remaining = list(self.cands)
        for rnd in range(1, self.max_rounds + 1):
            if not remaining:
                break
            results = []
            if rnd > 1:
                self._screen_and_confirm(state, remaining, fits)
            for e in remaining:
                results.append(self._evaluate_candidate(state, e, fits.get(e.name, {})))
            sig = [r for r in results if r["significant"]]
            chosen = min(sig, key=lambda r: r["bic"]) if sig else None
            rounds.append({"round": rnd, "current_error": state.score.total, "current_bic": state.score.bic,
                           "candidates": [{k: v for k, v in r.items() if k != "_score"} for r in results],
                           "added": chosen["name"] if chosen else None})
            for r in sorted(results, key=lambda r: r.get("error", math.inf)):
                log(f"  round {rnd}: {r['name']:22s} " + (
                    f"error {r['error']:.4g} (drop {r['error_drop']:+.0%}), dBIC {r['delta_bic']:+.1f}, explains "
                    f"{r['explained_fraction']:.0%} [{r['status']}]" if r.get("error") is not None else f"[{r['status']}]"))
            if chosen is None:
                break
            sc: Score = chosen["_score"]
            params = {**sc.run.params}
            for eff, vals in sc.outputs.items():
                for par, v in vals.items():
                    params[f"{eff}:{par}"] = v
            state = _State((*state.effects, chosen["name"]), sc, params)
            remaining = [e for e in remaining if e.name != chosen["name"]]
            log(f"round {rnd}: added {chosen['name']} -> error {sc.total:.4g}")
        final = state
        unc = self._uncertainties(final)
        wall = time.monotonic() - t0
        return {"baseline": baseline, "final": final, "rounds": rounds, "uncertainties": unc, "wall_s": wall}

    def _dem_effects(self, effects: Sequence[str]) -> set[str]:
        return {e for e in effects if get_effect(e).needs_dem}

    def _output_effects(self, effects: Sequence[str]) -> list[str]:
        return [e for e in effects if not get_effect(e).needs_dem]

    def _k(self, effects: Sequence[str]) -> int:
        return len(self.free) + sum(len(get_effect(e).params) for e in effects)

    def _evaluate_candidate(self, state: _State, e: Effect, fit: Mapping[str, Any]) -> dict[str, Any]:
        effects = (*state.effects, e.name)
        fam = self.family(self._dem_effects(effects))
        base = {"name": e.name, "kind": "apparatus" if not e.soil else "soil", "needs_dem": e.needs_dem,
                "description": e.description}
        failed = [r for r in self.runs if not r.ok and r.role in (f"design:{e.name}", f"confirm:{e.name}", f"screen:{e.name}")]
        if not fam:
            why = failed[0].reason.splitlines()[0] if failed else "no run"
            status = "failed" if failed else "screened out"
            out = {**base, "status": status, "significant": False, "reason": why if failed else fit.get("screen", ""),
                   "dem_runs": len(failed)}
            if fit.get("predicted") is not None:
                out.update(fit["predicted"])
            return out
        sc = self.best(fam, self._output_effects(effects), self._k(effects))
        assert sc is not None
        cur = state.score
        d_bic = sc.bic - cur.bic
        drop = 1.0 - sc.total / cur.total if cur.total > 0 else 0.0
        explained = 1.0 - sc.errors["ss"] / cur.errors["ss"] if cur.errors["ss"] > 0 else 0.0
        significant = d_bic < DELTA_BIC_MAX and drop >= MIN_ERROR_DROP
        values = {k.split(":", 1)[1]: v for k, v in sc.run.params.items() if k.startswith(e.name + ":")}
        values.update(sc.outputs.get(e.name, {}))
        status = "significant" if significant else (
            "not significant: " + ("error drop below {:.0%}".format(MIN_ERROR_DROP) if d_bic < DELTA_BIC_MAX else
                                   f"delta BIC {d_bic:+.1f} not below {DELTA_BIC_MAX:g}"))
        runs_used = [r for r in self.runs if r.role in (f"design:{e.name}", f"confirm:{e.name}", f"screen:{e.name}")]
        return {**base, "status": status, "significant": significant, "values": values,
                "free": {s.key: sc.run.params.get(s.key) for s in self.free},
                "error": sc.total, "channels": sc.errors["channels"], "chi2": sc.chi2, "bic": sc.bic, "aic": sc.aic,
                "delta_bic": d_bic, "error_drop": drop, "explained_fraction": explained,
                "run": sc.run.case_id, "dem_runs": len({r.case_id for r in runs_used}),
                "bed": sc.run.bed, "_score": sc}

    def _screen_and_confirm(self, state: _State, remaining: Sequence[Effect], fits: dict[str, dict[str, Any]]) -> None:
        """Round >= 2: predict each remaining candidate on the surrogate around the new anchor; confirm
        (one DEM run) only those predicted to pass half of the thresholds."""
        cur = state.score
        reqs: list[tuple[dict[str, float], str]] = []
        for e in remaining:
            effects = (*state.effects, e.name)
            start = {**state.params}
            p, chi_pred, specs, f, u = self.surrogate_fit(state.anchor, effects, start)
            y = self._predict(state.anchor, effects, p)
            err = self.comp.errors(y)
            k = self._k(effects)
            bic_pred = chi_pred + k * math.log(self.comp.size)
            pred = {"predicted_error": err["total"], "predicted_delta_bic": bic_pred - cur.bic}
            drop = 1.0 - err["total"] / cur.total if cur.total > 0 else 0.0
            fits[e.name] = {**fits.get(e.name, {}), "predicted": pred}
            if (bic_pred - cur.bic) < SCREEN_FACTOR * DELTA_BIC_MAX and drop >= SCREEN_FACTOR * MIN_ERROR_DROP:
                reqs.append((self.confirm_request(p, [x for x in effects if get_effect(x).needs_dem]), f"screen:{e.name}"))
            else:
                fits[e.name]["screen"] = (f"surrogate predicts error {err['total']:.4g} (drop {drop:+.0%}), "
                                          f"delta BIC {bic_pred - cur.bic:+.1f}: below the screening thresholds")
        if reqs:
            self.log(f"batch: {len(reqs)} screened candidate(s) confirmed by DEM")
            self.run(reqs)

    def _predict(self, anchor: RunOutput, effects: Sequence[str], p: Mapping[str, float]) -> np.ndarray:
        keys = [s.key for s in self.free] + [
            s.key for e in effects for s in self.effect_specs(get_effect(e), anchor.study) if s.role == "dem"
        ]
        inc = build_increments(self.runs, self.vectors, keys, anchor)
        y = Surrogate(anchor, self.vectors[anchor.case_id], inc)(p)
        outs = []
        for e in effects:
            eff = get_effect(e)
            if not eff.needs_dem:
                outs.append((eff, {pp.name: p.get(eff.key(pp.name), pp.off_value(anchor.study)) for pp in eff.params}))
        return self.comp.apply_outputs(y, outs)

    def _uncertainties(self, state: _State) -> dict[str, Any]:
        effects = list(state.effects)
        specs: list[PSpec] = list(self.free)
        for e in effects:
            specs += self.effect_specs(get_effect(e), state.anchor.study)
        keys = [s.key for s in specs if s.role != "output"]
        inc = build_increments(self.runs, self.vectors, keys, state.anchor)
        usable = [s for s in specs if s.role == "output" or s.key in inc]
        if not usable:
            return {}
        sur = Surrogate(state.anchor, self.vectors[state.anchor.case_id], inc)
        fixed = {k: state.params[k] for k in keys if k in state.params}
        f = _objective(self.comp, sur, None, usable, fixed, [])
        u = np.array([state.params.get(s.key, _param_value(state.anchor.params, s.key, state.anchor.study)) for s in usable])
        sig = curvature_sigma(f, u, [(s.lo, s.hi) for s in usable])
        return {s.key: {"value": float(v), "sigma": sg, "bounds": [s.lo, s.hi], "unit": s.unit,
                        "method": "chi2 curvature on the surrogate (Delta chi2 = 1)"} for s, v, sg in zip(usable, u, sig)}


# ---------------------------------------------------------------- predictions for the other test
def soil_of(study_dict: Mapping[str, Any]) -> dict[str, Any]:
    """The parts of a calibrated study that are properties of the soil and carry over to the other test."""
    out: dict[str, Any] = {"contact": copy.deepcopy(dict(study_dict.get("contact", {})))}
    shape = _get(study_dict, "grains.shape")
    if shape is not None:
        out["grains"] = {"shape": copy.deepcopy(shape)}
    return out


def predict_other(soil: Mapping[str, Any], other_kind: str, other_base: Mapping[str, Any], evaluator: Evaluator,
                  other: Measured | None, log: Callable[[str], None]) -> dict[str, Any]:
    """Run the other test with the calibrated soil; compare with its measurement if given."""
    if other is not None:
        d = model_study_dict(other_base, other)
    else:
        d = _deep_merge(dict(other_base), {})
        d.pop("sweep", None)
        d["steps"] = ["fill", other_kind]
        if other_kind == "wheel":
            d.setdefault("wheel", {})["render"] = False
    d = _deep_merge(d, soil)
    if "contact" in soil:
        d["contact"] = copy.deepcopy(soil["contact"])
    log(f"prediction: running the {other_kind} test with the calibrated soil")
    try:
        (run,) = evaluator.evaluate([({}, d, f"predict:{other_kind}")])
    except ConfigError as err:
        return {"kind": other_kind, "ok": False, "reason": str(err)}
    out: dict[str, Any] = {"kind": other_kind, "ok": run.ok, "run": run.case_id, "soil": soil}
    if not run.ok:
        out["reason"] = run.reason
        return out
    s = run.summary
    if other_kind == "triaxial":
        out["predicted"] = {k: s.get(k) for k in ("friction_angle_peak_deg", "cohesion_peak_Pa",
                                                   "friction_angle_critical_deg", "cohesion_critical_Pa")}
    else:
        out["predicted"] = {k: s.get(k) for k in ("steady_torque_mean_Nm", "final_sinkage_m", "sinkage_at_spin_start_m")}
    if other is not None:
        comp = Comparison(other)
        y = comp.bins_of(model_frame(run, other))
        out["error"] = comp.errors(y)
        out["measured_file"] = str(other.sidecar_path)
        out["measured"] = measured_figures(other)
        out["_plot"] = (comp, y, run)
    return out


def measured_figures(m: Measured) -> dict[str, Any]:
    """The measurement's own headline numbers (Mohr-Coulomb fit, or torque and sinkage)."""
    if m.kind == "triaxial":
        from regomech.analysis.mohr_coulomb import strength_summary

        if len(m.groups) < 2:
            return {}
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                s = strength_summary(m.frame)
        except RegomechError as err:
            return {"fit_error": str(err)}
        return {"friction_angle_peak_deg": s["peak"]["friction_angle_deg"], "cohesion_peak_Pa": s["peak"]["cohesion_Pa"],
                "friction_angle_critical_deg": s["critical"]["friction_angle_deg"], "cohesion_critical_Pa": s["critical"]["cohesion_Pa"]}
    df = m.frame[m.frame["time_s"] >= m.spin_start_s]
    t = df["time_s"].to_numpy()
    late = df[t >= t[0] + 0.5 * (t[-1] - t[0])]
    return {"steady_torque_mean_Nm": float(late["torque_Nm"].mean()), "final_sinkage_m": float(df["sinkage_m"].iloc[-10:].mean())}


# ---------------------------------------------------------------- entry points
def run_loop(
    measured: Measured,
    base: Mapping[str, Any],
    out_dir: Path,
    *,
    evaluator: Evaluator | None = None,
    candidates: Sequence[str] | None = None,
    other: Measured | None = None,
    other_base: Mapping[str, Any] | None = None,
    predict: bool = True,
    max_rounds: int = MAX_ROUNDS,
    model_noise: bool = True,
    jobs: int | None = None,
    log: Callable[[str], None] | None = None,
    study_source: str = "",
) -> dict[str, Any]:
    """Calibrate, attribute and report; write ``out_dir/loop/{summary.json, report.md, *.png}``.

    ``candidates`` restricts the effects considered (default: every catalogue effect that applies
    to the test). Returns the summary (as written).
    """
    log = log or (lambda msg: None)
    from regomech.calibration.checks import check_loop_inputs

    check_loop_inputs(measured, model_study_dict(base, measured))  # before anything is written or run
    out = Path(out_dir) / LOOP_DIR
    out.mkdir(parents=True, exist_ok=True)
    if candidates is not None:
        for c in candidates:
            get_effect(c)
    ev = evaluator or Evaluator(out / "runs", jobs=jobs, log=log)
    counts0 = dict(ev.counts)
    lp = _Loop(measured, base, ev, candidates, log, max_rounds, model_noise)
    res = lp.execute()
    baseline: _State = res["baseline"]
    final: _State = res["final"]
    prediction = None
    if predict or other is not None:
        other_kind = "triaxial" if measured.kind == "wheel" else "wheel"
        if other is not None and other.kind != other_kind:
            raise ConfigError(f"{other.sidecar_path}: the other measurement must be a {other_kind} test, got {other.kind}")
        prediction = predict_other(soil_of(final.anchor.study), other_kind, other_base or base, ev, other, log)
    used = {k: ev.counts[k] - counts0[k] for k in counts0}
    summary = _summary(lp, res, prediction, measured, study_source, used)
    write_json_atomic(out / "summary.json", summary)
    plots = write_plots(lp, baseline, final, res["rounds"], prediction, out)
    write_text_atomic(out / "report.md", report_markdown(summary, plots))
    log(f"loop: error {summary['baseline_error']:.4g} -> {summary['final_error']:.4g}; effects added: "
        f"{', '.join(e['name'] for e in summary['effects_added']) or 'none'}; {summary['dem_runs']} DEM run(s); "
        f"report in {out / 'report.md'}")
    return summary


def plan_loop(
    measured: Measured,
    base: Mapping[str, Any],
    *,
    candidates: Sequence[str] | None = None,
    model_noise: bool = True,
    ranks: int = 1,
) -> dict[str, Any]:
    """What ``regomech loop --dry-run`` shows: every input checked (sidecar, study, ``[free]``
    bounds, unit slips), and the first batch of DEM runs with each run's estimated cost. Runs
    nothing and writes nothing. Later batches depend on the first one's results."""
    from regomech.experiments.cost import estimate_cost
    from regomech.calibration.checks import check_loop_inputs

    check_loop_inputs(measured, model_study_dict(base, measured))
    if candidates is not None:
        for c in candidates:
            get_effect(c)
    # no evaluator: the dry run only builds requests, it never runs one
    lp = _Loop(measured, base, cast(Evaluator, None), candidates, lambda msg: None, MAX_ROUNDS, model_noise)
    reqs, _ = lp.batch1_requests(lp.reference_params())
    runs: list[dict[str, Any]] = []
    for params, role in reqs:
        dem_params = {k: v for k, v in params.items() if ":" not in k or get_effect(k.split(":")[0]).needs_dem}
        study = study_from_dict(lp.study_for(dem_params, role), source=f"loop run {role}")
        runs.append({"role": role, "params": dem_params, "cost": estimate_cost(study, ranks)})
    return {
        "kind": measured.kind,
        "free": {s.key: [s.lo, s.hi] for s in lp.free},
        "candidates": [e.name for e in lp.cands],
        "not_applicable": lp.not_applicable,
        "runs": runs,
        "core_hours": sum(r["cost"].core_hours for r in runs),
    }


def loop_from_files(measured_path: Path, study_path: Path, out_dir: Path, *, other_path: Path | None = None,
                    other_study_path: Path | None = None, **kw: Any) -> dict[str, Any]:
    """:func:`run_loop` from a sidecar and a study file (and optionally the other test's sidecar/study)."""
    measured = load_measured(measured_path)
    base = read_study_dict(study_path)
    other = load_measured(other_path) if other_path is not None else None
    other_base = read_study_dict(other_study_path) if other_study_path is not None else None
    return run_loop(measured, base, out_dir, other=other, other_base=other_base, study_source=str(study_path), **kw)


# ---------------------------------------------------------------- summary and report
def _state_json(lp: _Loop, st: _State) -> dict[str, Any]:
    return {
        "effects": list(st.effects),
        "params": st.params,
        "error": st.score.total,
        "channels": st.score.errors["channels"],
        "series": st.score.errors["series"],
        "chi2": st.score.chi2,
        "bic": st.score.bic,
        "aic": st.score.aic,
        "k": st.score.k,
        "run": st.anchor.case_id,
        "bed": st.anchor.bed,
    }


def _summary(lp: _Loop, res: dict[str, Any], prediction: dict[str, Any] | None, m: Measured, study_source: str,
             used: Mapping[str, int]) -> dict[str, Any]:
    baseline: _State = res["baseline"]
    final: _State = res["final"]
    unc = res["uncertainties"]
    added = []
    for name in final.effects:
        e = get_effect(name)
        params = {}
        for p in e.params:
            key = e.key(p.name)
            u = unc.get(key, {})
            params[p.name] = {"value": final.params.get(key), "sigma": u.get("sigma"), "unit": p.unit,
                              "bounds": u.get("bounds")}
        rnd = next(r for r in res["rounds"] if r["added"] == name)
        cand = next(c for c in rnd["candidates"] if c["name"] == name)
        added.append({"name": name, "kind": "apparatus" if not e.soil else "soil", "round": rnd["round"],
                      "parameters": params, "delta_bic": cand["delta_bic"], "error_drop": cand["error_drop"],
                      "explained_fraction": cand["explained_fraction"], "description": e.description})
    free = {s.key: {"value": final.params.get(s.key), "sigma": unc.get(s.key, {}).get("sigma"), "bounds": [s.lo, s.hi],
                    "baseline_value": baseline.params.get(s.key)} for s in lp.free}
    candidates = [c for r in res["rounds"] for c in r["candidates"]]
    pred = None
    if prediction is not None:
        pred = {k: v for k, v in prediction.items() if not k.startswith("_")}
    return {
        "measured": m.summary(),
        "study": study_source,
        "kind": m.kind,
        "baseline_error": baseline.score.total,
        "final_error": final.score.total,
        "error_ratio": final.score.total / baseline.score.total if baseline.score.total > 0 else None,
        "channels_before": baseline.score.errors["channels"],
        "channels_after": final.score.errors["channels"],
        "baseline": _state_json(lp, baseline),
        "final": _state_json(lp, final),
        "free_parameters": free,
        "effects_added": added,
        "candidates": candidates,
        "rounds": res["rounds"],
        "not_applicable": lp.not_applicable,
        "uncertainties": unc,
        "model_noise": lp.comp.model_noise,
        "noise": {"sigma": m.noise, "source": m.noise_source},
        "comparison": {"bins": lp.comp.size, "normalisation": m.compare.normalisation,
                       "bin_s" if m.kind == "wheel" else "bin_strain": m.compare.bin_s if m.kind == "wheel" else m.compare.bin_strain,
                       "channels": list(m.channels)},
        "thresholds": {"delta_bic_max": DELTA_BIC_MAX, "min_error_drop": MIN_ERROR_DROP, "screen_factor": SCREEN_FACTOR,
                       "criterion": f"added when delta BIC < {DELTA_BIC_MAX:g} and the total error drops by >= {MIN_ERROR_DROP:.0%}; "
                                    "BIC = chi2 + k ln n with sigma^2 = noise^2/n_bin + model noise^2"},
        "prediction": pred,
        "dem_runs": used["dem_runs"],
        "dem_runs_cached": used["cached"],
        "dem_runs_failed": used["failed"],
        "dem_evaluations": len({r.case_id for r in lp.runs}) + (1 if prediction and prediction.get("run") else 0),
        "runs": [{"case_id": r.case_id, "role": r.role, "params": r.params, "ok": r.ok,
                  **({"reason": r.reason.splitlines()[0]} if not r.ok and r.reason else {}),
                  **({"bulk_density_kgm3": r.bed.get("bulk_density_kgm3")} if r.bed else {})} for r in lp.runs],
        "cache": str(lp.ev.cache_dir),
        "backend": lp.ev.backend,
        "jobs": lp.ev.jobs,
        "wall_s": res["wall_s"],
    }


def _figure(w: float, h: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


_LABEL = {"torque_Nm": "torque (N m)", "sinkage_m": "sinkage (m)", "force_z_N": "vertical force (N)",
          "deviator_stress_Pa": "deviator stress (Pa)", "volumetric_strain": "volumetric strain (-)"}


def _model_curve(lp: _Loop, st: _State) -> pd.DataFrame:
    frame = model_frame(st.anchor, lp.m)
    for e, vals in st.score.outputs.items():
        frame = get_effect(e).output(frame, vals)
    return frame


def write_plots(lp: _Loop, baseline: _State, final: _State, rounds: list[dict[str, Any]],
                prediction: dict[str, Any] | None, out: Path) -> dict[str, str]:
    m = lp.m
    comp = lp.comp
    files: dict[str, str] = {}
    chans = list(m.channels)
    groups = m.groups
    xlabel = "time (s)" if m.kind == "wheel" else "axial strain (-)"
    before, after = _model_curve(lp, baseline), _model_curve(lp, final)
    # measured vs model
    fig = _figure(7.5, 2.6 * len(chans))
    axes = np.atleast_1d(fig.subplots(len(chans), 1, sharex=True))
    for ax, c in zip(axes, chans):
        for gi, g in enumerate(groups):
            sel = m.frame["sigma3_Pa"] == g if m.kind == "triaxial" else np.ones(len(m.frame), bool)
            x = m.frame.loc[sel, m.x_column]
            col = f"C{gi}"
            lab = f" (sigma3 {g:g} Pa)" if m.kind == "triaxial" else ""
            ax.plot(x, m.frame.loc[sel, c], ".", ms=2, color="0.7" if m.kind == "wheel" else col, alpha=0.5,
                    label="measured" + lab if gi == 0 or m.kind == "triaxial" else None)
            s = next(s for s in comp.series if s.channel == c and s.group == g)
            ax.plot(s.centres, s.meas, "o", ms=3.5, color="k" if m.kind == "wheel" else col,
                    label="measured, bin means" if gi == 0 else None)
            for frame, ls, name, cc in ((before, "--", "baseline", "C3"), (after, "-", "final", "C0")):
                part = frame[frame["group"] == g]
                ax.plot(part["x"], part[c], ls, lw=1.0, color=cc if m.kind == "wheel" else col,
                        label=f"model, {name}" if gi == 0 else None)
        ax.set_ylabel(_LABEL.get(c, c))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[-1].set_xlabel(xlabel)
    added = ", ".join(final.effects) or "no effect added"
    axes[0].set_title(f"{m.name}: measured and model, before (baseline) and after ({added})", fontsize=9)
    save_figure_atomic(fig, out / "fit_before_after.png", dpi=110)
    files["fit"] = "fit_before_after.png"
    # residuals
    fig = _figure(7.5, 2.4 * len(chans))
    axes = np.atleast_1d(fig.subplots(len(chans), 1, sharex=True))
    for ax, c in zip(axes, chans):
        for s in [s for s in comp.series if s.channel == c]:
            rb = baseline.score.y[s.offset:s.offset + len(s.meas)] - s.meas
            ra = final.score.y[s.offset:s.offset + len(s.meas)] - s.meas
            lab = f" sigma3 {s.group:g}" if m.kind == "triaxial" else ""
            ax.plot(s.centres, rb, "s--", ms=3, lw=0.8, color="C3", label="baseline" + lab)
            ax.plot(s.centres, ra, "o-", ms=3, lw=0.8, color="C0", label="final" + lab)
            band = np.sqrt(s.sigma**2 + comp.model_var[s.offset:s.offset + len(s.meas)])
            ax.fill_between(s.centres, -band, band, color="0.85", lw=0)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_ylabel("residual " + _LABEL.get(c, c))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[0].set_title("residuals (model - measured, bin means); grey: 1 sigma (noise + model noise)", fontsize=9)
    axes[-1].set_xlabel(xlabel)
    save_figure_atomic(fig, out / "residuals_before_after.png", dpi=110)
    files["residuals"] = "residuals_before_after.png"
    # candidates
    rows = [(r["round"], c) for r in rounds for c in r["candidates"]]
    fig = _figure(7.5, 0.9 + 0.32 * max(1, len(rows)))
    ax = fig.subplots()
    labels, vals, colours = [], [], []
    for rnd, c in rows:
        labels.append(f"r{rnd} {c['name']}")
        vals.append(c.get("error") if c.get("error") is not None else (c.get("predicted_error") or 0.0))
        colours.append("C2" if c.get("significant") else ("0.6" if c.get("error") is not None else "0.85"))
    y = np.arange(len(labels))
    ax.barh(y, vals, color=colours)
    ax.set_yticks(y, labels, fontsize=7)
    ax.invert_yaxis()
    ax.axvline(baseline.score.total, color="C3", ls="--", lw=1, label=f"baseline {baseline.score.total:.3g}")
    ax.axvline((1 - MIN_ERROR_DROP) * baseline.score.total, color="C3", ls=":", lw=1, label=f"-{MIN_ERROR_DROP:.0%}")
    ax.axvline(final.score.total, color="C0", lw=1, label=f"final {final.score.total:.3g}")
    ax.set_xlabel("total error (mean NRMSE over channels) with the candidate")
    ax.legend(fontsize=7)
    ax.set_title("candidate effects (green: significant; light: screened out / failed)", fontsize=9)
    save_figure_atomic(fig, out / "candidates.png", dpi=110)
    files["candidates"] = "candidates.png"
    if prediction and prediction.get("_plot"):
        ocomp, oy, orun = prediction["_plot"]
        om = ocomp.m
        fig = _figure(7.5, 2.4 * len(om.channels))
        axes = np.atleast_1d(fig.subplots(len(om.channels), 1, sharex=True))
        frame = model_frame(orun, om)
        for ax, c in zip(axes, om.channels):
            for gi, g in enumerate(om.groups):
                col = f"C{gi}"
                s = next(s for s in ocomp.series if s.channel == c and s.group == g)
                ax.plot(s.centres, s.meas, "o", ms=3, color=col, label="measured" if gi == 0 else None)
                part = frame[frame["group"] == g]
                ax.plot(part["x"], part[c], "-", lw=1, color=col, label="predicted" if gi == 0 else None)
            ax.set_ylabel(_LABEL.get(c, c))
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7)
        axes[0].set_title(f"prediction of {om.name} from the calibrated soil (no refit)", fontsize=9)
        axes[-1].set_xlabel("time (s)" if om.kind == "wheel" else "axial strain (-)")
        save_figure_atomic(fig, out / "prediction.png", dpi=110)
        files["prediction"] = "prediction.png"
    return files


def report_markdown(s: dict[str, Any], plots: Mapping[str, str]) -> str:
    m = s["measured"]
    L: list[str] = []
    L.append(f"# Loop report: {m['name']} ({s['kind']})\n")
    L.append(f"Measurement `{m['sidecar']}` ({m['rows']} rows, channels {', '.join(m['channels'])}); study `{s['study']}`.\n")
    L.append(f"**Error (mean NRMSE over channels): {s['baseline_error']:.4g} before -> {s['final_error']:.4g} after** "
             f"(ratio {s['error_ratio']:.2f}); effects added: "
             f"{', '.join(e['name'] for e in s['effects_added']) or 'none'}; {s['dem_evaluations']} DEM evaluations: "
             f"{s['dem_runs']} run(s) by the engine, {s['dem_runs_cached']} from the cache, {s['dem_runs_failed']} failed; "
             f"{s['wall_s']:.0f} s.\n")
    L.append("| channel | before | after |\n|---|---|---|")
    for c, v in s["channels_before"].items():
        L.append(f"| {c} | {v:.4g} | {s['channels_after'][c]:.4g} |")
    L.append("")
    L.append("## Calibrated parameters\n")
    L.append("| parameter | value | 1 sigma | bounds | baseline |\n|---|---|---|---|---|")
    for k, v in s["free_parameters"].items():
        L.append(f"| {k} | {_fmt(v['value'])} | {_fmt(v['sigma'])} | {v['bounds']} | {_fmt(v['baseline_value'])} |")
    for e in s["effects_added"]:
        for p, v in e["parameters"].items():
            L.append(f"| {e['name']}:{p} ({v['unit']}) | {_fmt(v['value'])} | {_fmt(v['sigma'])} | {v['bounds']} | off |")
    L.append("\nUncertainties: chi2 curvature on the surrogate (Delta chi2 = 1); None = not identified (flat). They are "
             "statistical: the surrogate is smooth where DEM runs scatter, so a weakly identified parameter (a flat "
             "error) can be further off than its sigma says.\n")
    L.append("## Candidates\n")
    L.append("| round | effect | error | drop | delta BIC | explained | DEM runs | status |\n|---|---|---|---|---|---|---|---|")
    for r in s["rounds"]:
        for c in r["candidates"]:
            if c.get("error") is not None:
                L.append(f"| {r['round']} | {c['name']} | {c['error']:.4g} | {c['error_drop']:+.0%} | {c['delta_bic']:+.1f} | "
                         f"{c['explained_fraction']:.0%} | {c['dem_runs']} | {c['status']} |")
            else:
                pe = c.get("predicted_error")
                L.append(f"| {r['round']} | {c['name']} | {'(pred. ' + format(pe, '.4g') + ')' if pe is not None else '-'} | | "
                         f"{format(c['predicted_delta_bic'], '+.1f') if c.get('predicted_delta_bic') is not None else ''} | | "
                         f"{c.get('dem_runs', 0)} | {c['status']}: {c.get('reason', '')} |")
    for na in s["not_applicable"]:
        L.append(f"| - | {na['name']} | | | | | 0 | not a candidate: {na['reason']} |")
    th = s["thresholds"]
    L.append(f"\nCriterion: {th['criterion']}. Model noise: {s['model_noise']['method']} "
             f"({', '.join(f'{c} {v:.3g}' for c, v in s['model_noise'].get('per_channel', {}).items())}). "
             "Measurement noise: "
             + ", ".join(f"{c} {v:.3g} ({s['noise']['source'][c].split(' (')[0]})" for c, v in s["noise"]["sigma"].items())
             + ".\n")
    p = s.get("prediction")
    if p:
        L.append(f"## Prediction of the {p['kind']} test from the calibrated soil\n")
        if not p.get("ok"):
            L.append(f"Not available: {p.get('reason', '')}\n")
        else:
            L.append("| quantity | predicted | measured |\n|---|---|---|")
            meas = p.get("measured") or {}
            for k, v in (p.get("predicted") or {}).items():
                L.append(f"| {k} | {_fmt(v)} | {_fmt(meas.get(k, ''))} |")
            if p.get("error"):
                L.append(f"\nError of the prediction against `{p['measured_file']}`: total {p['error']['total']:.4g} ("
                         + ", ".join(f"{c} {v:.3g}" for c, v in p["error"]["channels"].items()) + ").\n")
    L.append("## Plots\n")
    for key, title in (("fit", "Measured and model, before and after"), ("residuals", "Residuals before and after"),
                       ("candidates", "Candidate ranking"), ("prediction", "Prediction of the other test")):
        if key in plots:
            L.append(f"### {title}\n\n![{title}]({plots[key]})\n")
    return "\n".join(L) + "\n"
