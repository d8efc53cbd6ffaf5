"""Synthetic measurements with effects the sidecar does not declare: test data for the loop.

:func:`synthesize` runs the model (a base study, the declared test conditions, the true values of
the free parameters) with one or more effects of :mod:`regomech.calibration.effects` switched on, and turns its
output into what a laboratory would hand over:

- a data logger's clock and sampling: samples at ``rate_hz`` with timing jitter, starting before
  the spin (``spin_start_s`` on the logger's clock; wheel), or at a strain step with jitter per
  confining pressure (triaxial), none coinciding with the model's output steps;
- Gaussian measurement noise per channel, absolute and/or relative to the value (the sidecar's
  ``[noise]`` forms: a number, ``"5%"`` or ``{absolute = ..., relative = "..%"}``), and the
  sensors' quantisation;
- apparatus effects (e.g. a rig friction torque) added to the channels they act on.

Only the declared conditions go into the sidecar (with the noise, when ``declare_noise``, and the
free parameters with their bounds); the injected effects and the true values go to
``NAME.truth.json``, which the loop never reads.

No inverse crime: the data are made from another realisation of the soil than the model's. The
``realisation`` overrides (e.g. ``{"bed": {"seed": ...}, "grains": {"size": ...}}``) are merged
over the generator's study only, after the declared conditions, and never reach the sidecar; a
realisation with the model's own bed seed (or one of the loop's default replicate seeds, the
model's + 1 .. + ``DEFAULT_REPLICATES``) is refused. With the right effect and parameters the model then reproduces the data only up to the
added noise *and* the DEM scatter between two realisations of the same soil, as a laboratory's
data would be. ``NAME.truth.json`` records the model's and the data's bed seeds and the
realisation. (``realisation=None`` keeps the old same-seed behaviour for unit tests of the loop's
arithmetic only; :func:`synthesize` then says so in the truth file.)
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
from regomech.io.tables import NoiseSpec, parse_noise
from regomech.util import deep_merge, get_dotted, set_dotted, write_json_atomic, write_text_atomic

__all__ = ["synthesize", "synthesize_slip_curve", "QUANTUM", "noise_specs", "check_realisation", "REPLICATE_SEED_OFFSET"]

#: the loop's first model-noise replicate is at the model's bed seed + 1, the others at + 2 .. +
#: DEFAULT_REPLICATES (regomech.calibration.realisations)
REPLICATE_SEED_OFFSET = 1

# sensor resolution (quantisation) per channel, SI
QUANTUM = {"torque_Nm": 1e-4, "sinkage_m": 1e-5, "force_z_N": 1e-3, "deviator_stress_Pa": 1.0, "volumetric_strain": 1e-5}


def noise_specs(noise: Mapping[str, Any]) -> dict[str, NoiseSpec]:
    """``{channel: NoiseSpec}`` from noise given as in a sidecar's ``[noise]`` (number, "5%", table)."""
    return {c: parse_noise(c, v) for c, v in noise.items()}


def check_realisation(base: Mapping[str, Any], gen: Mapping[str, Any]) -> dict[str, int]:
    """The model's and the data's bed seeds; ConfigError if the data would be made from the model's
    own bed seed or one of the loop's default replicate seeds (the model's + 1 .. + 3): an inverse crime."""
    from regomech.calibration.realisations import DEFAULT_REPLICATES
    from regomech.errors import ConfigError
    from regomech.study.load import study_from_dict

    model_seed = int(study_from_dict(copy.deepcopy(dict(base))).bed.seed)
    data_seed = int(get_dotted(gen, "bed.seed", model_seed))
    reps = [model_seed + REPLICATE_SEED_OFFSET + k for k in range(DEFAULT_REPLICATES)]
    if data_seed == model_seed or data_seed in reps:
        raise ConfigError(f"synthetic data at bed seed {data_seed}: the model's bed seed is {model_seed} (its replicates "
                          f"{', '.join(map(str, reps))}); data made from the model's own realisation prove nothing")
    return {"model_bed_seed": model_seed, "data_bed_seed": data_seed}



def _data_study(
    base: Mapping[str, Any], conditions: Mapping[str, Any], realisation: Mapping[str, Any] | None,
    effects: Mapping[str, Any],
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The study that makes the data (base, then the declared conditions, then the generator-only
    realisation) and its checked seeds; the effects' names are checked against the catalogue."""
    for e in effects:
        get_effect(e)
    d = deep_merge(dict(base), conditions)
    seeds: dict[str, Any] = {}
    if realisation is not None:
        d = deep_merge(d, realisation)
        seeds = check_realisation(base, d)
    return d, seeds

def synthesize(
    base: Mapping[str, Any],
    kind: str,
    out_dir: Path,
    name: str,
    *,
    conditions: Mapping[str, Any],
    truth: Mapping[str, float],
    effects: Mapping[str, Mapping[str, float]] | None = None,
    noise: Mapping[str, Any],
    declare_noise: bool = True,
    realisation: Mapping[str, Any] | None = None,
    study: str | None = None,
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
    (dotted fields); ``effects``: the undeclared effects, ``{effect: {param: value}}``;
    ``noise``: per channel, as in a sidecar (absolute number, ``"5%"`` or a table);
    ``realisation``: the generator-only study overrides (another bed seed, another grain size
    realisation), merged after the conditions and never declared; ``study``: the sidecar's own base
    study key (relative to ``out_dir``). Returns the paths and the truth.
    """
    effects = dict(effects or {})
    rng = np.random.default_rng(seed)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    d, seeds = _data_study(base, conditions, realisation, effects)
    specs = noise_specs(noise)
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
        spec = specs.get(c)
        if spec is not None:
            sigma = spec.sigma(frame[c].to_numpy(dtype=float))
            frame[c] = frame[c] + sigma * rng.standard_normal(size=len(frame))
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
    if study is not None:
        sidecar["study"] = study
    if kind == "wheel":
        sidecar["spin_start_s"] = float(spin_start_s)
        sidecar["sinkage_zero"] = "contact"
    sidecar["conditions"] = copy.deepcopy(dict(conditions))
    if declare_noise:
        sidecar["noise"] = {c: copy.deepcopy(noise[c]) for c in channels if c in noise}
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
        "model_bed_seed": seeds.get("model_bed_seed"),
        "data_bed_seed": seeds.get("data_bed_seed"),
        "realisation": copy.deepcopy(dict(realisation)) if realisation is not None else None,
        "inverse_crime": realisation is None,
        "sampling": {"rate_hz": rate_hz, "spin_start_s": spin_start_s, "duration_s": duration_s} if kind == "wheel"
        else {"strain_step": strain_step, "max_strain": max_strain},
        "seed": seed,  # of the sampling, jitter and noise (numpy), not of the DEM
        "case_id": run.case_id,
        "bed": run.bed,
        "summary": {k: v for k, v in run.summary.items() if isinstance(v, (int, float, str)) or v is None},
        "study": run.study,
    }
    truth_path = write_json_atomic(out_dir / f"{name}.truth.json", truth_doc)
    return {"csv": csv_path, "sidecar": toml_path, "truth": truth_path, "case_id": run.case_id, "rows": len(frame)}


def synthesize_slip_curve(
    base: Mapping[str, Any],
    out_dir: Path,
    name: str,
    *,
    conditions: Mapping[str, Any],
    truth: Mapping[str, float],
    points: Sequence[tuple[float, float]],
    effects: Mapping[str, Mapping[str, float]] | None = None,
    noise: Mapping[str, Any],
    channels: Sequence[str] = ("drawbar_pull_N", "torque_Nm", "sinkage_m"),
    free: Mapping[str, Sequence[float]] | None = None,
    evaluator: Evaluator,
    realisation: Mapping[str, Any] | None = None,
    study: str | None = None,
    seed: int = 1,
    description: str = "",
) -> dict[str, Any]:
    """A slip curve as a testbed laboratory reports it: ``out_dir/NAME.csv`` (one row per
    (slip, slip angle) point: the steady mean of each channel plus noise, and its standard error),
    ``NAME.toml`` and ``NAME.truth.json``.

    Every point is one testbed case of the generator's study (``base`` + ``conditions`` +
    ``realisation`` + ``truth`` + ``effects``) with ``testbed.slip`` and ``testbed.slip_angle_deg``
    set, all on one bed, as the loop builds its model. The row's ``_se`` is the run's own
    steady-state standard error (what a lab gets from its trial's steady window); the noise
    (sidecar forms, e.g. ``{absolute = 0.05, relative = "5%"}``) is added to the mean and declared.
    """
    effects = dict(effects or {})
    rng = np.random.default_rng(seed)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    d, seeds = _data_study(base, conditions, realisation, effects)
    specs = noise_specs(noise)
    d.pop("sweep", None)
    d["steps"] = ["fill", "testbed"]
    d.setdefault("testbed", {})["render"] = False
    for k, v in truth.items():
        set_dotted(d, k, float(v))
    dem_params = dict(truth)
    for e_name in CATALOGUE:
        if e_name in effects and get_effect(e_name).needs_dem:
            d = get_effect(e_name).study(d, effects[e_name])
            for p, v in effects[e_name].items():
                dem_params[f"{e_name}:{p}"] = float(v)
    requests: list[tuple[dict[str, float], dict[str, Any], str]] = []
    for slip, beta in points:
        point = copy.deepcopy(d)
        point["testbed"]["slip"], point["testbed"]["slip_angle_deg"] = float(slip), float(beta)
        requests.append(({**dem_params, "slip": float(slip), "slip_angle_deg": float(beta)}, point,
                         f"synthetic:{name}:slip={slip:g},angle={beta:g}"))
    runs = evaluator.evaluate(requests)
    bad = [r for r in runs if not r.ok]
    if bad:
        raise EngineError(f"synthetic {name}: {len(bad)} model point(s) failed: " + "; ".join(str(r.reason) for r in bad))
    rows = []
    for (slip, beta), run in zip(points, runs):
        row: dict[str, Any] = {"slip": float(slip), "slip_angle_deg": float(beta)}
        for c in channels:
            y = float(run.summary[c])
            se = float(run.summary[c + "_se"])
            spec = specs.get(c)
            if spec is not None:
                y += float(spec.sigma(y)) * float(rng.standard_normal())
            q = QUANTUM.get(c)
            row[c] = round(y / q) * q if q else y
            row[c + "_se"] = se
        rows.append(row)
    frame = pd.DataFrame(rows)
    csv_path = out_dir / f"{name}.csv"
    fmt = {"slip": "%.4f", "slip_angle_deg": "%.1f", "drawbar_pull_N": "%.3f", "torque_Nm": "%.4f", "sinkage_m": "%.5f",
           "side_force_N": "%.3f", "normal_load_N": "%.3f"}
    lines = [",".join(frame.columns)]
    for rec in frame.itertuples(index=False):
        lines.append(",".join(fmt.get(c, "%.4g") % v for c, v in zip(frame.columns, rec)))
    header = (f"# synthetic slip curve '{name}' written by regomech.testing.synthetic (see make_datasets.py)\n"
              f"# SI units; one row per point: steady mean and its standard error (_se); {len(frame)} rows\n")
    write_text_atomic(csv_path, header + "\n".join(lines) + "\n")
    sidecar: dict[str, Any] = {"kind": "slip_curve", "data": csv_path.name, "name": name,
                               "description": description or "synthetic slip curve (regomech.testing.synthetic)"}
    if study is not None:
        sidecar["study"] = study
    sidecar["conditions"] = copy.deepcopy(dict(conditions))
    sidecar["noise"] = {c: copy.deepcopy(noise[c]) for c in channels if c in noise}
    sidecar["free"] = {k: [float(v[0]), float(v[1])] for k, v in (free or {}).items()}
    toml_path = out_dir / f"{name}.toml"
    write_sidecar(toml_path, sidecar, header=f"Synthetic slip curve '{name}' (regomech.testing.synthetic).\n"
                  "Only the declared test conditions are here; what was injected is in the .truth.json file.")
    keep = ("steady", "slip_measured", "load_N", "inertial_number", "dt_s", "wall_s", "travel_m", "n_rows")
    truth_doc = {
        "name": name,
        "kind": "slip_curve",
        "free": dict(truth),
        "effects": {k: dict(v) for k, v in effects.items()},
        "noise": copy.deepcopy(dict(noise)),
        "noise_declared": True,
        "model_bed_seed": seeds.get("model_bed_seed"),
        "data_bed_seed": seeds.get("data_bed_seed"),
        "realisation": copy.deepcopy(dict(realisation)) if realisation is not None else None,
        "inverse_crime": realisation is None,
        "seed": seed,  # of the noise (numpy), not of the DEM
        "points": [{"slip": float(s), "slip_angle_deg": float(b), "case_id": r.case_id,
                    **{k: r.summary.get(k) for k in keep},
                    **{c: r.summary.get(c) for c in channels}, **{c + "_se": r.summary.get(c + "_se") for c in channels}}
                   for (s, b), r in zip(points, runs)],
        "bed": runs[0].bed,
        "study": runs[0].study,
    }
    truth_path = write_json_atomic(out_dir / f"{name}.truth.json", truth_doc)
    return {"csv": csv_path, "sidecar": toml_path, "truth": truth_path, "case_ids": [r.case_id for r in runs],
            "rows": len(frame)}
