"""Synthetic measurements with effects the sidecar does not declare: test data for the loop.

:func:`synthesize` runs the model (a base study, the declared test conditions, the true values of
the free parameters) with one or more effects of :mod:`regomech.calibration.effects` switched on, and turns its
output into what a laboratory would hand over:

- a data logger's clock and sampling: samples at ``rate_hz`` with timing jitter, starting before
  the spin (``spin_start_s`` on the logger's clock; wheel), or at a strain step with jitter per
  confining pressure (triaxial), none coinciding with the model's output steps;
- Gaussian measurement noise of the given sigma per channel, and the sensors' quantisation;
- apparatus effects (e.g. a rig friction torque) added to the channels they act on.

Only the declared conditions go into the sidecar (with the noise, when ``declare_noise``, and the
free parameters with their bounds); the injected effects and the true values go to
``NAME.truth.json``, which the loop never reads. Use the same base study (bed seed) for the
generator and the model: with the right effect and parameters the model then reproduces the data
up to the added noise, so tests of the loop are not at the mercy of DEM chaos.
"""
from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from regomech.calibration.effects import CATALOGUE, get_effect
from regomech.errors import EngineError
from regomech.calibration.evaluator import Evaluator
from regomech.calibration.model import complete_model_dict
from regomech.calibration.measured import write_sidecar
from regomech.util import deep_merge, set_dotted, write_json_atomic, write_text_atomic

__all__ = ["synthesize", "QUANTUM"]

# sensor resolution (quantisation) per channel, SI
QUANTUM = {"torque_Nm": 1e-4, "sinkage_m": 1e-5, "force_z_N": 1e-3, "deviator_stress_Pa": 1.0, "volumetric_strain": 1e-5}


def synthesize(
    base: Mapping[str, Any],
    kind: str,
    out_dir: Path,
    name: str,
    *,
    conditions: Mapping[str, Any],
    truth: Mapping[str, float],
    effects: Mapping[str, Mapping[str, float]] | None = None,
    noise: Mapping[str, float],
    declare_noise: bool = True,
    free: Mapping[str, Sequence[float]] | None = None,
    evaluator: Evaluator,
    seed: int = 1,
    description: str = "",
    rate_hz: float = 250.0,
    spin_start_s: float = 0.1,
    duration_s: float = 0.495,
    strain_step: float = 0.0015,
    max_strain: float = 0.0995,
    compare: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``out_dir/NAME.csv``, ``NAME.toml`` (declared conditions only) and ``NAME.truth.json``.

    ``base``: the model's base study (numerics, bed seed); ``conditions``: the test conditions the
    sidecar declares (merged over ``base``); ``truth``: the true values of the free parameters
    (dotted fields); ``effects``: the undeclared effects, ``{effect: {param: value}}``.
    Returns the paths and the truth.
    """
    effects = dict(effects or {})
    for e in effects:
        get_effect(e)
    rng = np.random.default_rng(seed)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    d = deep_merge(dict(base), conditions)
    compare = dict(compare or {})
    if kind == "wheel":
        dt = 1.0 / rate_hz
        t = np.arange(0.0, spin_start_s + duration_s + 0.5 * dt, dt)
        t = np.round(t + rng.uniform(-0.2, 0.2, size=len(t)) * dt, 5)  # as written to the CSV
        t[0] = max(t[0], 0.0)
        complete_model_dict(d, "wheel", x_end=float(t[-1]), spin_start_s=spin_start_s,
                            bin_width=float(compare.get("bin_s", 0.05)), declared=conditions)
    else:
        groups = [float(g) for g in (conditions.get("triaxial") or {}).get("confining_pressures_Pa")
                  or d.get("triaxial", {}).get("confining_pressures_Pa")]
        strains = {}
        for g in groups:
            eps = np.arange(0.0, max_strain + 0.5 * strain_step, strain_step)
            eps[1:] = eps[1:] + rng.uniform(-0.25, 0.25, size=len(eps) - 1) * strain_step
            strains[g] = np.round(np.maximum.accumulate(np.clip(eps, 0.0, None)), 6)  # as written to the CSV
        x_end = max(float(v.max()) for v in strains.values())
        complete_model_dict(d, "triaxial", x_end=x_end, bin_width=float(compare.get("bin_strain", 0.01)),
                            groups=groups, declared=conditions)
    for k, v in truth.items():
        set_dotted(d, k, float(v))
    dem_params = dict(truth)
    for e_name in CATALOGUE:
        if e_name in effects and get_effect(e_name).needs_dem:
            d = get_effect(e_name).study(d, effects[e_name])
            for p, v in effects[e_name].items():
                dem_params[f"{e_name}:{p}"] = float(v)
    (run,) = evaluator.evaluate([(dem_params, d, f"synthetic:{name}")])
    if not run.ok:
        raise EngineError(f"synthetic {name}: the model run failed: {run.reason}")
    raw = run.raw
    assert raw is not None
    if kind == "wheel":
        dt_model = float(run.summary["dt_s"])
        t_spin = int(round(float(d["wheel"]["settle_s"]) / dt_model)) * dt_model
        ts = raw.sort_values("time_s")
        tm = ts["time_s"].to_numpy() - t_spin + spin_start_s
        t = t[(t >= tm[0]) & (t <= tm[-1])]
        channels = ["torque_Nm", "sinkage_m"] + (["force_z_N"] if "force_z_N" in noise else [])
        frame = pd.DataFrame({"time_s": t})
        for c in channels:
            frame[c] = np.interp(t, tm, ts[c].to_numpy(dtype=float))
    else:
        parts = []
        for s3, g in raw.groupby("sigma3_Pa"):
            j = int(np.argmin([abs(s3 - x) for x in groups]))
            eps = strains[groups[j]]
            g = g.sort_values("axial_strain")
            part = pd.DataFrame({"sigma3_Pa": groups[j], "axial_strain": eps})
            for c in ("deviator_stress_Pa", "volumetric_strain"):
                part[c] = np.interp(eps, g["axial_strain"].to_numpy(), g[c].to_numpy(dtype=float))
            parts.append(part)
        frame = pd.concat(parts, ignore_index=True)
        channels = ["deviator_stress_Pa", "volumetric_strain"]
    for e_name, values in effects.items():
        eff = get_effect(e_name)
        if not eff.needs_dem:
            frame = eff.output(frame, values)
    for c in channels:
        sigma = float(noise.get(c, 0.0))
        if sigma > 0:
            frame[c] = frame[c] + rng.normal(0.0, sigma, size=len(frame))
        q = QUANTUM.get(c)
        if q:
            frame[c] = np.round(frame[c] / q) * q
    csv_path = out_dir / f"{name}.csv"
    header = (f"# synthetic {kind} measurement '{name}' written by regomech.testing.synthetic (see make_datasets.py)\n"
              f"# SI units; {len(frame)} rows\n")
    fmt = {"time_s": "%.5f", "torque_Nm": "%.4f", "sinkage_m": "%.5f", "force_z_N": "%.3f",
           "sigma3_Pa": "%.1f", "axial_strain": "%.6f", "deviator_stress_Pa": "%.1f", "volumetric_strain": "%.6f"}
    lines = [",".join(frame.columns)]
    for row in frame.itertuples(index=False):
        lines.append(",".join(fmt.get(c, "%.6g") % v for c, v in zip(frame.columns, row)))
    write_text_atomic(csv_path, header + "\n".join(lines) + "\n")
    sidecar: dict[str, Any] = {
        "kind": kind,
        "data": csv_path.name,
        "name": name,
        "description": description or f"synthetic {kind} test (regomech.testing.synthetic)",
    }
    if kind == "wheel":
        sidecar["spin_start_s"] = float(spin_start_s)
        sidecar["sinkage_zero"] = "contact"
    sidecar["conditions"] = copy.deepcopy(dict(conditions))
    if declare_noise:
        sidecar["noise"] = {c: float(noise[c]) for c in channels if noise.get(c)}
    sidecar["free"] = {k: [float(v[0]), float(v[1])] for k, v in (free or {}).items()}
    if compare:
        sidecar["compare"] = compare
    toml_path = out_dir / f"{name}.toml"
    write_sidecar(toml_path, sidecar, header=f"Synthetic {kind} measurement '{name}' (regomech.testing.synthetic).\n"
                  "Only the declared test conditions are here; what was injected is in the .truth.json file.")
    truth_doc = {
        "name": name,
        "kind": kind,
        "free": dict(truth),
        "effects": {k: dict(v) for k, v in effects.items()},
        "noise": dict(noise),
        "noise_declared": bool(declare_noise),
        "sampling": {"rate_hz": rate_hz, "spin_start_s": spin_start_s, "duration_s": duration_s} if kind == "wheel"
        else {"strain_step": strain_step, "max_strain": max_strain},
        "seed": seed,
        "case_id": run.case_id,
        "bed": run.bed,
        "summary": {k: v for k, v in run.summary.items() if isinstance(v, (int, float, str)) or v is None},
        "study": run.study,
    }
    truth_path = write_json_atomic(out_dir / f"{name}.truth.json", truth_doc)
    return {"csv": csv_path, "sidecar": toml_path, "truth": truth_path, "case_id": run.case_id, "rows": len(frame)}
