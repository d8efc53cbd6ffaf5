"""The loop's summary JSON, plots and Markdown report."""
from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from regomech.calibration.effects import get_effect
from regomech.calibration.measured import Measured
from regomech.util import save_figure_atomic
from regomech.calibration.criteria import CONFOUND_MARGIN_BIC, DELTA_BIC_MAX, MIN_ERROR_DROP, SCREEN_FACTOR, fmt_value
from regomech.calibration.compare import model_frame
from regomech.calibration.states_only import ridge_into, ridge_markdown
from regomech.calibration.contention import contention_markdown
from regomech.calibration.signature import signature_markdown, signature_plots

if TYPE_CHECKING:  # the loop calls the report; the report only reads its state
    from regomech.calibration.loop import LoopRun, LoopState


# ---------------------------------------------------------------- summary and report
def state_json(lp: LoopRun, st: LoopState) -> dict[str, Any]:
    return {
        "effects": list(st.effects),
        "params": st.params,
        "error": st.score.total,
        "channels": st.score.errors["channels"],
        "series": st.score.errors["series"],
        **({"states": st.score.errors["states"]} if "states" in st.score.errors else {}),
        "chi2": st.score.chi2,
        "bic": st.score.bic,
        "aic": st.score.aic,
        "k": st.score.k,
        "run": st.anchor.case_id,
        "bed": st.anchor.bed,
    }


def relative(path: str | Path, base: Path) -> str:
    """``path`` relative to ``base`` (the loop directory), so outputs hold no absolute paths."""
    p = Path(path)
    if not str(path) or not p.is_absolute():
        return str(path)
    return os.path.relpath(p, Path(base).absolute())


def measured_json(m: Measured, base: Path) -> dict[str, Any]:
    """The measurement's summary with its file paths relative to ``base``."""
    d = m.summary()
    d["sidecar"], d["data"] = relative(d["sidecar"], base), relative(d["data"], base)
    return d


def measurements_json(lp: LoopRun, baseline: LoopState, final: LoopState, out: Path) -> list[dict[str, Any]]:
    """Each measurement of the loop: its files and its own error before and after."""
    rows = []
    for leg in lp.legs:
        b = baseline.score.errors.get("legs", {}).get(leg.name, baseline.score.errors)
        a = final.score.errors.get("legs", {}).get(leg.name, final.score.errors)
        rows.append({"name": leg.name, "kind": leg.m.kind, "sidecar": relative(leg.m.sidecar_path, out),
                     "study": relative(leg.study_source, out), "bins": leg.comp.size,
                     "error_before": b["total"], "error_after": a["total"],
                     "channels_before": b["channels"], "channels_after": a["channels"]})
    return rows


#: the comparison's resolution per kind, as reported
RESOLUTION: dict[str, Callable[[Measured], dict[str, Any]]] = {
    "wheel": lambda m: {"bin_s": m.compare.bin_s},
    "triaxial": lambda m: {"bin_strain": m.compare.bin_strain},
    "slip_curve": lambda m: {"per_point": True},
}
X_LABEL = {"wheel": "time (s)", "triaxial": "axial strain (-)", "slip_curve": "slip (-)"}
GROUP_LABEL = {"triaxial": "sigma3 {:g} Pa", "slip_curve": "slip angle {:g} deg"}


def _group_label(kind: str, g: float) -> str:
    return f" ({GROUP_LABEL[kind].format(g)})" if kind in GROUP_LABEL else ""


def _ident(u: Mapping[str, Any]) -> dict[str, Any]:
    """A parameter's identifiability, as summarised: not identifiable with its range (no sigma), or its profile interval."""
    if u.get("identifiable") is False:
        return {"identifiable": False, "range": u.get("range"), "note": u.get("note")}
    if "identifiable" not in u:
        return {}
    return {"identifiable": True, "interval": u.get("interval"), "profile_interval": u.get("profile_interval"),
            **({"note": u["note"]} if u.get("note") else {})}


def _sigma_text(v: Mapping[str, Any]) -> str:
    if v.get("identifiable") is False:
        lo, hi = v["range"]
        return f"not identifiable from this data (could be anywhere in [{lo:.4g}, {hi:.4g}])"
    iv = v.get("interval")
    if iv:
        return f"[{iv[0]:.4g}, {iv[1]:.4g}]" + (" (bounded by the range)" if v.get("note") else "")
    return fmt_value(v.get("sigma"))


def priors_json(lp: LoopRun) -> list[dict[str, Any]]:
    """Each measurement's priors and ties as used (empty: none declared)."""
    out = []
    for leg in lp.legs:
        pr = leg.m.priors
        if pr.priors or pr.tie_list:
            out.append({"measurement": leg.name, "priors": [p.describe() for p in pr.priors.values()],
                        "ties": [f"{t.field} = {fmt_value(t.factor)} x {t.to}" if t.factor != 1.0 else f"{t.field} = {t.to}"
                                 for t in pr.tie_list]})
    return out


#: a signature's per-bin arrays, kept once: under rounds[].candidates[] (the flat list has the rest)
SIGNATURE_BIN_KEYS = ("x", "residual", "change", "sigma")


def _without_bins(c: Mapping[str, Any]) -> dict[str, Any]:
    """A round's candidate record for the flat list: its signature's series without their bin arrays."""
    sig = c.get("signature")
    if not sig:
        return dict(c)
    series = [{k: v for k, v in x.items() if k not in SIGNATURE_BIN_KEYS} for x in sig.get("series", [])]
    return {**c, "signature": {**sig, "series": series, "bins_in": "rounds[].candidates[].signature"}}


def summary_dict(lp: LoopRun, res: dict[str, Any], prediction: dict[str, Any] | None, m: Measured, study_source: str,
                 used: Mapping[str, int], out: Path) -> dict[str, Any]:
    baseline: LoopState = res["baseline"]
    final: LoopState = res["final"]
    unc = res["uncertainties"]
    added = []
    for name in final.effects:
        e = lp.effect(name)  # a measurement's own apparatus effect too (<effect>@<measurement>)
        params = {}
        for p in e.params:
            key = e.key(p.name)
            u = unc.get(key, {})
            params[p.name] = {"value": final.params.get(key), "sigma": u.get("sigma"), "unit": p.unit,
                              "bounds": u.get("bounds"), **_ident(u)}
        rnd = next(r for r in res["rounds"] if r["added"] == name)
        cand = next(c for c in rnd["candidates"] if c["name"] == name)
        added.append({"name": name, "kind": "apparatus" if not e.soil else "soil", "round": rnd["round"],
                      "parameters": params, "delta_bic": cand["delta_bic"], "error_drop": cand["error_drop"],
                      "explained_fraction": cand["explained_fraction"], "description": e.description})
    free = {s.key: {"value": final.params.get(s.key), "sigma": unc.get(s.key, {}).get("sigma"), "bounds": [s.lo, s.hi],
                    "baseline_value": baseline.params.get(s.key), **_ident(unc.get(s.key, {}))} for s in lp.free}
    rg = ridge_into(lp, final, free)  # [states] alone, fewer numbers than free parameters: a band, no +-
    candidates = [_without_bins(c) for r in res["rounds"] for c in r["candidates"]]
    pred = None
    if prediction is not None:
        pred = {k: v for k, v in prediction.items() if not k.startswith("_")}
        if "measured_file" in pred:
            pred["measured_file"] = relative(pred["measured_file"], out)
    return {
        "measurements": measurements_json(lp, baseline, final, out),
        "constrained_by": {k: u["constrained_by"] for k, u in unc.items() if "constrained_by" in u},
        "confounded": [{"round": r["round"], **r["confounded"]} for r in res["rounds"] if r.get("confounded")],
        "confounded_with_free": res.get("confounded_with_free", []),
        "measured": measured_json(m, out),
        "study": relative(study_source, out),
        "kind": m.kind,
        "baseline_error": baseline.score.total,
        "final_error": final.score.total,
        "error_ratio": final.score.total / baseline.score.total if baseline.score.total > 0 else None,
        "channels_before": baseline.score.errors["channels"],
        "channels_after": final.score.errors["channels"],
        "baseline": state_json(lp, baseline),
        "final": state_json(lp, final),
        "free_parameters": free,
        "effects_added": added,
        "candidates": candidates,
        "rounds": res["rounds"],
        "not_applicable": lp.not_applicable,
        "priors": priors_json(lp),
        "uncertainties": unc,
        "ridge": rg,
        "model_noise": lp.comp.model_noise,
        "noise": {"sigma": m.noise, "source": m.noise_source},
        "comparison": {"bins": lp.comp.size, "normalisation": m.compare.normalisation,
                       **RESOLUTION.get(m.kind, lambda m: {})(m),
                       "channels": list(m.channels)},
        "thresholds": {"delta_bic_max": DELTA_BIC_MAX, "min_error_drop": MIN_ERROR_DROP, "screen_factor": SCREEN_FACTOR,
                       "confound_margin_bic": CONFOUND_MARGIN_BIC,
                       "criterion": f"added when delta BIC < {DELTA_BIC_MAX:g} and the total error drops by >= {MIN_ERROR_DROP:.0%} "
                                    "(or its residual signature is structured), ranked by delta BIC - structured gain, unless "
                                    f"another significant candidate's score is within {CONFOUND_MARGIN_BIC:g} (confounded: "
                                    "neither is added); "
                                    "BIC = chi2 + k ln n with sigma^2 = noise^2/n_bin + model noise^2"},
        "prediction": pred,
        "dem_runs": used["dem_runs"],
        "dem_runs_cached": used["cached"],
        "dem_runs_failed": used["failed"],
        "dem_evaluations": len({r.case_id for r in lp.runs}) + (1 if prediction and prediction.get("run") else 0),
        "runs": [{"case_id": r.case_id, "role": r.role, "params": r.params, "ok": r.ok,
                  **({"reason": r.reason.splitlines()[0]} if not r.ok and r.reason else {}),
                  **({"bulk_density_kgm3": r.bed.get("bulk_density_kgm3")} if r.bed else {})} for r in lp.runs],
        "cache": relative(lp.ev.cache_dir, out),
        "cost": lp.ev.cost_of_last(used["ledger_entries"]) if "ledger_entries" in used else None,  # core-hours of this loop
        "notes": res.get("notes", []),
        "skipped_points": lp.skipped_points,
        "unsteady_model_points": lp.unsteady,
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


def _model_curve(v: _View) -> pd.DataFrame:
    frame = model_frame(v.anchor, v.m)
    for e, vals in v.outputs.items():
        frame = get_effect(e.split("@", 1)[0]).output(frame, vals)  # <effect>@<measurement>: the effect's own
    return frame


@dataclass
class _View:
    """One measurement's part of a loop state (a joint loop plots each measurement on its own)."""

    m: Measured
    comp: Any
    anchor: Any
    y: np.ndarray
    outputs: dict[str, dict[str, float]]
    effects: tuple[str, ...]


def _views(lp: LoopRun, st: LoopState) -> list[_View]:
    if not lp.joint:
        return [_View(lp.m, lp.comp, st.anchor, st.score.y, st.score.outputs, st.effects)]
    out = []
    for i, (leg, run) in enumerate(zip(lp.legs, lp.leg_outputs(st.anchor))):
        outs = {e.split("@")[0]: v for e, v in st.score.outputs.items() if e.endswith("@" + leg.name)}
        out.append(_View(leg.m, leg.comp, run, lp.comp.part(i, st.score.y), outs, st.effects))  # type: ignore[attr-defined]
    return out


def write_plots(lp: LoopRun, baseline: LoopState, final: LoopState, rounds: list[dict[str, Any]],
                prediction: dict[str, Any] | None, out: Path) -> dict[str, str]:
    files: dict[str, str] = {}
    for vb, vf in zip(_views(lp, baseline), _views(lp, final)):
        suffix = f"_{vb.m.name}" if lp.joint else ""
        for key, name in _fit_plots(vb, vf, out, suffix).items():
            files[key + suffix] = name
    files.update(_other_plots(baseline, final, rounds, prediction, out))
    files.update(signature_plots(rounds, out, "bin" if lp.joint else X_LABEL.get(lp.m.kind, lp.m.x_column)))
    return files


def _fit_plots(baseline: _View, final: _View, out: Path, suffix: str) -> dict[str, str]:
    m = baseline.m
    comp = baseline.comp
    files: dict[str, str] = {}
    chans = list(m.channels)
    groups = m.groups
    xlabel = X_LABEL.get(m.kind, m.x_column)
    gcol = m.group_column
    binned = m.kind == "wheel"  # one group, many samples: raw samples grey, bin means black
    before, after = _model_curve(baseline), _model_curve(final)
    # measured vs model
    fig = _figure(7.5, 2.6 * len(chans))
    axes = np.atleast_1d(fig.subplots(len(chans), 1, sharex=True))
    for ax, c in zip(axes, chans):
        for gi, g in enumerate(groups):
            sel = m.frame[gcol] == g if gcol is not None else np.ones(len(m.frame), bool)
            x = m.frame.loc[sel, m.x_column]
            col = f"C{gi}"
            lab = _group_label(m.kind, g)
            ax.plot(x, m.frame.loc[sel, c], ".", ms=2, color="0.7" if binned else col, alpha=0.5,
                    label="measured" + lab if gi == 0 or not binned else None)
            ser = next((s for s in comp.series if s.channel == c and s.group == g), None)
            if ser is not None:
                ax.plot(ser.centres, ser.meas, "o", ms=3.5, color="k" if binned else col,
                        label="measured, compared" if gi == 0 else None)
            for frame, ls, name, cc in ((before, "--", "baseline", "C3"), (after, "-", "final", "C0")):
                part = frame[frame["group"] == g].sort_values("x")
                ax.plot(part["x"], part[c], ls, lw=1.0, color=cc if binned else col,
                        label=f"model, {name}" if gi == 0 else None)
        ax.set_ylabel(_LABEL.get(c, c))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[-1].set_xlabel(xlabel)
    added = ", ".join(final.effects) or "no effect added"
    axes[0].set_title(f"{m.name}: measured and model, before (baseline) and after ({added})", fontsize=9)
    save_figure_atomic(fig, out / f"fit_before_after{suffix}.png", dpi=110)
    files["fit"] = f"fit_before_after{suffix}.png"
    # residuals
    fig = _figure(7.5, 2.4 * len(chans))
    axes = np.atleast_1d(fig.subplots(len(chans), 1, sharex=True))
    sd = comp.marginal_sd()
    for ax, c in zip(axes, chans):
        for s in [s for s in comp.series if s.channel == c]:
            rb = baseline.y[s.offset:s.offset + len(s.meas)] - s.meas
            ra = final.y[s.offset:s.offset + len(s.meas)] - s.meas
            lab = _group_label(m.kind, s.group)
            ax.plot(s.centres, rb, "s--", ms=3, lw=0.8, color="C3", label="baseline" + lab)
            ax.plot(s.centres, ra, "o-", ms=3, lw=0.8, color="C0", label="final" + lab)
            band = sd[s.offset:s.offset + len(s.meas)]
            ax.fill_between(s.centres, -band, band, color="0.85", lw=0)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_ylabel("residual " + _LABEL.get(c, c))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[0].set_title("residuals (model - measured, bin means); grey: 1 sigma (noise + model noise)", fontsize=9)
    axes[-1].set_xlabel(xlabel)
    save_figure_atomic(fig, out / f"residuals_before_after{suffix}.png", dpi=110)
    files["residuals"] = f"residuals_before_after{suffix}.png"
    return files


def _other_plots(baseline: LoopState, final: LoopState, rounds: list[dict[str, Any]],
                 prediction: dict[str, Any] | None, out: Path) -> dict[str, str]:
    files: dict[str, str] = {}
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
        axes[-1].set_xlabel(X_LABEL.get(om.kind, om.x_column))
        save_figure_atomic(fig, out / "prediction.png", dpi=110)
        files["prediction"] = "prediction.png"
    return files


def report_markdown(s: dict[str, Any], plots: Mapping[str, str]) -> str:
    m = s["measured"]
    L: list[str] = []
    L.append(f"# Loop report: {m['name']} ({s['kind']})\n")
    if len(s["measurements"]) == 1:
        L.append(f"Measurement `{m['sidecar']}` ({m['rows']} rows, channels {', '.join(m['channels'])}); study `{s['study']}`.\n")
    L.append(f"**Error (mean NRMSE over channels): {s['baseline_error']:.4g} before -> {s['final_error']:.4g} after** "
             f"(ratio {format(s['error_ratio'], '.2f') if s['error_ratio'] is not None else 'n/a'}); effects added: "
             f"{', '.join(e['name'] for e in s['effects_added']) or 'none'}; {s['dem_evaluations']} DEM evaluations: "
             f"{s['dem_runs']} run(s) by the engine, {s['dem_runs_cached']} from the cache, {s['dem_runs_failed']} failed; "
             f"{s['wall_s']:.0f} s.\n")
    for note in s.get("notes", []):
        L.append(f"Note: {note}.\n")
    if s["final"].get("states"):  # states next to the curve: in chi2 and BIC, not in the error
        L.append("**States** (in chi2 and BIC, not in the error; z = (model - measured) / sigma):\n")
        L.append("| state | measured | sigma | model before | z before | model after | z after |\n|---|---:|---:|---:|---:|---:|---:|")
        for b, a in zip(s["baseline"]["states"], s["final"]["states"]):
            name = f"{a['measurement']}/{a['state']}" if "measurement" in a else a["state"]
            L.append(f"| {name} | {a['measured']:.4g} | {a['sigma']:.3g} | {b['model']:.4g} | {b['z']:+.2f} | "
                     f"{a['model']:.4g} | {a['z']:+.2f} |")
        L.append("")
    for sk in s.get("skipped_points", []):
        L.append(f"Point skipped: slip {sk['slip']:g}, slip angle {sk['slip_angle_deg']:g} deg (line {sk['line']}): "
                 f"{sk['reason']}.\n")
    if s.get("unsteady_model_points"):
        L.append("**Model points not steady** (compared with their steady-window mean and se, but their drift test "
                 "failed): " + "; ".join(f"slip {u['slip']:g}, slip angle {u['slip_angle_deg']:g} deg ({u['role']}, "
                                          f"{u['case_id']})" for u in s["unsteady_model_points"]) + ".\n")
    if len(s["measurements"]) > 1:
        L.append("Joint likelihood: chi2 summed over the measurements, BIC with the total number of bins "
                 f"({s['comparison']['bins']}).\n")
        L.append("| measurement | kind | study | bins | error before | error after |\n|---|---|---|---|---|---|")
        for r in s["measurements"]:
            L.append(f"| {r['name']} (`{r['sidecar']}`) | {r['kind']} | `{r['study']}` | {r['bins']} | "
                     f"{r['error_before']:.4g} | {r['error_after']:.4g} |")
        L.append("")
    L.append("| channel | before | after |\n|---|---|---|")
    for c, v in s["channels_before"].items():
        L.append(f"| {c} | {v:.4g} | {s['channels_after'][c]:.4g} |")
    L.append("")
    for c in s.get("confounded", []):
        L.append(f"**Round {c['round']}, {c['message']}.**\n")
    for c in s.get("confounded_with_free", []):
        L.append(f"**{c['message'][0].upper()}{c['message'][1:]}.**\n")
    if s.get("priors"):
        L.append("## Priors and ties\n")
        for pr in s["priors"]:
            who = f"{pr['measurement']}: " if len(s["measurements"]) > 1 else ""
            L.append(f"- {who}priors: {'; '.join(pr['priors']) or 'none'}; ties: {'; '.join(pr['ties']) or 'none'}")
        L.append("\nA prior's value is the model's and its effect's start; its chi-square ((x - value) / sd)^2 is in "
                 "every chi2 and BIC above; fixed (sd = 0) or tied fields are no candidates.\n")
    L.append("## Calibrated parameters\n")
    L.append("| parameter | value | 68 % interval | bounds | baseline |\n|---|---|---|---|---|")
    for k, v in s["free_parameters"].items():
        L.append(f"| {k} | {fmt_value(v['value'])} | {_sigma_text(v)} | {v['bounds']} | {fmt_value(v['baseline_value'])} |")
    for e in s["effects_added"]:
        for p, v in e["parameters"].items():
            L.append(f"| {e['name']}:{p} ({v['unit']}) | {fmt_value(v['value'])} | {_sigma_text(v)} | {v['bounds']} | off |")
    L += ridge_markdown(s.get("ridge"))
    if s.get("constrained_by"):
        names = [r["name"] for r in s["measurements"]]
        L.append("\nWhich measurement constrained which parameter (share of the Fisher information, "
                 "sum (dy/dp)^2 / sigma^2 from the surrogate at the final parameters):\n")
        L.append("| parameter | " + " | ".join(names) + " |\n|---|" + "---|" * len(names))
        for k, share in s["constrained_by"].items():
            L.append(f"| {k} | " + " | ".join(f"{share.get(n, 0.0):.0%}" for n in names) + " |")
    st = next((u["statistics"] for u in s["uncertainties"].values() if "statistics" in u), None)
    L.append("\nIntervals (68 %): the profile likelihood on the surrogate (chi2 along the parameter, the others "
             "re-fitted; variance = noise + the realisation scatter of the bed seeds + the surrogate's leave-one-out "
             "error), within Delta chi2 < 1 x the Birge factor max(1, chi2/dof), combined in quadrature with a "
             "bootstrap over the bed seeds (every parameter re-fitted with each difference of two realisations "
             "added to the model; Student-t factor for the few seeds). A parameter whose profile rises by less than "
             "the threshold across its range, or whose interval fills it, is not identifiable from this data: its "
             "range is given, never a sigma."
             + (f" Here: {st['realisations']} realisations, {st['seed_refits']} seed refits, chi2/dof "
                f"{st['chi2_min']:.4g}/{st['dof']} (Birge factor {st['birge_factor']:.3g}), surrogate RMS error "
                f"{st['surrogate_rms_error']:.3g} ({st['surrogate_loo_points']} leave-one-out points)." if st else "")
             + " The seeds sample the bed, not a model discrepancy such as another grain realisation: the Birge "
             "factor is the only allowance for that.\n")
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
    L += contention_markdown(s["rounds"])
    L += signature_markdown(s, plots)
    p = s.get("prediction")
    if p:
        L.append(f"## Prediction of the {p['kind']} test from the calibrated soil\n")
        if not p.get("ok"):
            L.append(f"Not available: {p.get('reason', '')}\n")
        else:
            L.append("| quantity | predicted | measured |\n|---|---|---|")
            meas = p.get("measured") or {}
            for k, v in (p.get("predicted") or {}).items():
                L.append(f"| {k} | {fmt_value(v)} | {fmt_value(meas.get(k, ''))} |")
            if p.get("error"):
                L.append(f"\nError of the prediction against `{p['measured_file']}`: total {p['error']['total']:.4g} ("
                         + ", ".join(f"{c} {v:.3g}" for c, v in p["error"]["channels"].items()) + ").\n")
    L.append("## Plots\n")
    for key, title in (("fit", "Measured and model, before and after"), ("residuals", "Residuals before and after"),
                       ("candidates", "Candidate ranking"), ("prediction", "Prediction of the other test")):
        for k in sorted(x for x in plots if x == key or x.startswith(key + "_")):
            t = title + (f" ({k[len(key) + 1:]})" if k != key else "")
            L.append(f"### {t}\n\n![{t}]({plots[k]})\n")
    return "\n".join(L) + "\n"
