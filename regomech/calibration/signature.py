"""Residual signatures: what part of the residual a candidate explains, a channel's constant level or its structure.

Why: a whole channel shifted by a constant is the one residual shape that many causes make alike --
an apparatus offset (a rig's bearing torque), any effect that moves the channel's mean, and the
realisation error of the bed itself (a denser pour raises the whole torque curve; the model noise
counts that shift once per series, not once per bin). The *structure* of
the residual -- how it changes along time or strain, across confining pressures or slips, and
between channels -- is what tells effects apart. A candidate is therefore also judged on that part.

Definitions (:func:`signature`). ``r = measured - current model`` (what the model lacks) and
``d = candidate - current model`` (the candidate's fitted change: the effect and the free
parameters re-fitted with it), per bin, under the comparison's covariance ``C`` (noise^2 + model
noise^2 per bin, plus each series' common level of the model noise:
:mod:`regomech.calibration.realisations`). Per **channel of a measurement** (all its groups
together) the generalised-least-squares means (``1^T C^-1 r / 1^T C^-1 1``) are the **level**; the
rest (``r' = r - level``, ``d' = d - level_d``) the **structure**. A channel of one bin (a scalar
state given as data, e.g. the bed's bulk density or the static sinkage) has no axis to take a level
along: it is all structure, as specific to the effects that move it as a curve's shape. The chi2
gain of the candidate splits exactly (the cross terms vanish by construction):

``r^T C^-1 r - (r - d)^T C^-1 (r - d) = gain_level + gain_structured``.

So the structure across sigma3 of a triaxial (a strength gain that falls with sigma3) and across
slips is structure, not level; only a constant over the whole channel is level. Per series
(measurement, channel, group) the record gives the fraction of the residual explained, the
fraction of its structure explained and the weighted correlation of ``r'`` and ``d'``, and a verdict:
``shape`` (explains >= :data:`~regomech.calibration.criteria.MIN_ERROR_DROP` of the series'
structure), ``level only`` (its structured change is below one sigma in chi2,
:data:`~regomech.calibration.criteria.SIGNATURE_FLAT_CHI2`), ``overshoots`` (makes the structure
worse with the right sign, correlation > 0), ``against`` (worse, the wrong way), else ``partial``.

The rule (:func:`structured`, :func:`ranking_score`, used by
:mod:`regomech.calibration.attribution`):

- a candidate's signature is **structured** when its structured part alone is very strong evidence:
  ``-gain_structured + (k_new - k) ln n < DELTA_BIC_MAX`` (-10, the same threshold as the total)
  and it explains at least ``MIN_ERROR_DROP`` (30 %) of the residual's structured chi2. A candidate
  with delta BIC < -10 and a structured signature is significant even when its total error drops
  by less than 30 % (a small total drop does not hide a clear signature);
- significant candidates are ranked by ``delta BIC - gain_structured``: the BIC, with the
  structured gain counted a second time (equivalently, a constant level counts half as much as
  structure). Two candidates within ``CONFOUND_MARGIN_BIC`` of each other on that score are
  confounded. A candidate ahead in total BIC by ``g`` loses to one whose structured gain is larger
  by more than ``g + CONFOUND_MARGIN_BIC``.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from regomech.calibration.criteria import DELTA_BIC_MAX, MIN_ERROR_DROP, SIGNATURE_FLAT_CHI2
from regomech.util import save_figure_atomic

__all__ = ["signature", "structured", "ranking_score", "signature_plots", "signature_markdown"]


def _figure(w: float, h: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _ratio(num: float, den: float) -> float | None:
    return num / den if den > 0 else None


def _verdict(chi2_struct: float, gain_struct: float, change_struct: float, rho: float | None) -> str:
    if change_struct < SIGNATURE_FLAT_CHI2:
        return "level only"
    if chi2_struct <= 0 or gain_struct < 0:
        return "overshoots" if rho is not None and rho > 0 else "against"
    return "shape" if gain_struct >= MIN_ERROR_DROP * chi2_struct else "partial"


def signature(comp: Any, y_current: np.ndarray, y_candidate: np.ndarray, dk: int) -> dict[str, Any]:
    """The candidate's signature against the current model (see the module doc); ``dk`` its extra parameters.

    ``comp`` is the loop's comparison (its ``series``, ``meas``, ``sigma2``, ``model_var`` and, joint,
    ``leg_at``). Per series the record keeps the bin centres, the residual and the change, for the plot.
    """
    r = np.asarray(comp.meas, float) - np.asarray(y_current, float)
    d = np.asarray(y_candidate, float) - np.asarray(y_current, float)
    leg_at = getattr(comp, "leg_at", None)
    rows = []
    for s in comp.series:
        sl = slice(s.offset, s.offset + len(s.meas))
        rows.append((s, sl, leg_at(s.offset) if leg_at is not None else ""))

    def only(v: np.ndarray, idx: Any) -> np.ndarray:
        out = np.zeros_like(v)
        out[idx] = v[idx]
        return out

    def dot(a: np.ndarray, b: np.ndarray) -> float:  # <a, b> under C^-1 (the comparison's covariance)
        return float(a @ comp.solve(b))

    # the level: one generalised-least-squares mean per channel of a measurement, over all its groups; C is
    # block-diagonal by series, so the channels' levels are C^-1-orthogonal and the split stays exact
    rc, dc = r.copy(), d.copy()
    levels: dict[str, dict[str, float]] = {}
    for key in {(leg, s.channel) for s, _, leg in rows}:
        idx = np.concatenate([np.arange(sl.start, sl.stop) for s, sl, leg in rows if (leg, s.channel) == key])
        if len(idx) < 2:  # one number (a scalar state: a bed density, a static sinkage): no axis to take a level along
            continue
        ones = only(np.ones(len(r)), idx)
        cw = comp.solve(ones)
        den = float(ones @ cw)
        lr, ld = float(cw @ only(r, idx)) / den, float(cw @ only(d, idx)) / den
        rc[idx] -= lr
        dc[idx] -= ld
        levels[f"{key[0]}/{key[1]}" if key[0] else key[1]] = {"residual": lr, "change": ld}
    sd = comp.marginal_sd()
    series = []
    for s, sl, leg in rows:
        rs, ds, rcs, dcs = only(r, sl), only(d, sl), only(rc, sl), only(dc, sl)
        chi2 = dot(rs, rs)
        chi2_s = dot(rcs, rcs)
        gain_s = chi2_s - dot(rcs - dcs, rcs - dcs)
        change_s = dot(dcs, dcs)
        den = math.sqrt(max(chi2_s, 0.0) * max(change_s, 0.0))
        rho = dot(rcs, dcs) / den if den > 0 else None
        series.append({
            **({"measurement": leg} if leg else {}), "channel": s.channel, "group": float(s.group), "bins": len(s.meas),
            "chi2_residual": chi2, "explained_fraction": _ratio(chi2 - dot(rs - ds, rs - ds), chi2),
            "chi2_structured": chi2_s, "structured_explained": _ratio(gain_s, chi2_s),
            "shape_correlation": rho, "chi2_change_structured": change_s, "verdict": _verdict(chi2_s, gain_s, change_s, rho),
            "x": [float(v) for v in s.centres], "residual": [float(v) for v in r[sl]], "change": [float(v) for v in d[sl]],
            "sigma": [float(v) for v in sd[sl]],
        })
    chi2_all = dot(r, r)
    chi2_struct = dot(rc, rc)
    gain_struct = chi2_struct - dot(rc - dc, rc - dc)
    gain_total = chi2_all - dot(r - d, r - d)
    n = int(len(r))
    out: dict[str, Any] = {"chi2_residual": chi2_all, "chi2_structured": chi2_struct, "gain_total": gain_total,
           "gain_level": gain_total - gain_struct, "gain_structured": gain_struct,
           "structured_explained": _ratio(gain_struct, chi2_struct),
           "delta_bic_structured": -gain_struct + dk * math.log(max(n, 1)), "levels": levels, "series": series}
    out["structured"] = structured(out)
    out["verdict"] = ("structured" if out["structured"] else
                      "level" if out["gain_level"] > max(gain_struct, 0.0) else "weak")
    return out


def structured(sig: Mapping[str, Any]) -> bool:
    """A clear structured signature: the structured part alone passes the total's thresholds."""
    frac = sig.get("structured_explained")
    return bool(sig["delta_bic_structured"] < DELTA_BIC_MAX and frac is not None and frac >= MIN_ERROR_DROP)


def ranking_score(r: Mapping[str, Any]) -> float:
    """The score significant candidates are ranked by: delta BIC minus the structured gain (no signature: delta BIC)."""
    sig = r.get("signature")
    return float(r["delta_bic"]) - (float(sig["gain_structured"]) if sig else 0.0)


# ---------------------------------------------------------------- report
def signature_plots(rounds: Sequence[Mapping[str, Any]], out: Path, xlabel: str = "x") -> dict[str, str]:
    """One PNG per evaluated candidate: per series, the residual (measured - current, with its sigma) and the candidate's change."""
    files: dict[str, str] = {}
    for rnd in rounds:
        for c in rnd["candidates"]:
            sig = c.get("signature")
            if not sig or not sig["series"]:
                continue
            keys = list(dict.fromkeys((s.get("measurement", ""), s["channel"]) for s in sig["series"]))
            fig = _figure(7.5, 2.3 * len(keys))
            axes = np.atleast_1d(fig.subplots(len(keys), 1))
            for ax, key in zip(axes, keys):
                for gi, s in enumerate(x for x in sig["series"] if (x.get("measurement", ""), x["channel"]) == key):
                    col = f"C{gi}"
                    g = f" g{s['group']:g}" if s["group"] else ""
                    ax.errorbar(s["x"], s["residual"], yerr=s.get("sigma"), fmt="o", ms=3.5, lw=0.8, color=col,
                                label=f"residual{g} (1 sigma: noise + model noise)")
                    rho = s["shape_correlation"]
                    ax.plot(s["x"], s["change"], "-", lw=1.2, color=col,
                            label=f"change{g} ({s['verdict']}, rho {rho:.2f})" if rho is not None else f"change{g} ({s['verdict']})")
                ax.axhline(0, color="k", lw=0.6)
                ax.set_ylabel("/".join(k for k in key if k), fontsize=8)
                ax.grid(alpha=0.3)
                ax.legend(fontsize=6, ncol=2)
            axes[-1].set_xlabel(xlabel)
            fe = sig.get("structured_explained")
            axes[0].set_title(f"round {rnd['round']}, {c['name']}: residual (measured - current model) and the candidate's "
                              f"change; structure explained {fe:.0%}" if fe is not None else f"{c['name']}", fontsize=8)
            name = f"signature_r{rnd['round']}_{c['name'].replace('@', '_')}.png"
            save_figure_atomic(fig, out / name, dpi=110)
            files[f"signature_r{rnd['round']}_{c['name']}"] = name
    return files


def signature_markdown(s: Mapping[str, Any], plots: Mapping[str, str]) -> list[str]:
    """The report's section: the rule, per candidate the split of its chi2 gain and per-series verdicts, the plots."""
    rows = [(r["round"], c) for r in s["rounds"] for c in r["candidates"] if c.get("signature")]
    if not rows:
        return []
    L = ["## Residual signatures\n",
         "Per candidate, its chi2 gain split into the level (a constant per channel) and the structure (the rest); "
         "ranked by delta BIC - structured gain (see `regomech/calibration/signature.py`). Structured: the structured "
         f"part alone has delta BIC < {DELTA_BIC_MAX:g} and explains >= {MIN_ERROR_DROP:.0%} of the residual's "
         "structure.\n",
         "| round | effect | delta BIC | gain level | gain structured | structure explained | score | signature | "
         "series verdicts (rho) |\n|---|---|---|---|---|---|---|---|---|"]
    for rnd, c in rows:
        sig = c["signature"]
        fe = sig.get("structured_explained")
        per = "; ".join(f"{x['channel']}{' g' + format(x['group'], 'g') if x['group'] else ''} {x['verdict']}"
                        + (f" ({x['shape_correlation']:.2f})" if x["shape_correlation"] is not None else "")
                        for x in sig["series"])
        L.append(f"| {rnd} | {c['name']} | {c['delta_bic']:+.1f} | {sig['gain_level']:.1f} | {sig['gain_structured']:.1f} | "
                 f"{format(fe, '.0%') if fe is not None else '-'} | {ranking_score(c):+.1f} | {sig['verdict']} | {per} |")
    L.append("")
    for rnd, c in rows:
        k = f"signature_r{rnd}_{c['name']}"
        if k in plots:
            L.append(f"### Signature: round {rnd}, {c['name']}\n\n![signature {c['name']}]({plots[k]})\n")
    return L
