"""The output-space surrogate of the DEM runs, the bounded fit, and parameter uncertainties."""
from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from regomech.calibration.effects import Effect, get_effect
from regomech.util import get_dotted
from regomech.calibration.criteria import same_value
from regomech.calibration.evaluator import RunOutput
from regomech.calibration.compare import Comparison
from regomech.calibration.realisations import is_replicate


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


def param_value(run_params: Mapping[str, float], key: str, study_dict: Mapping[str, Any]) -> float:
    """A run's value of ``key`` (an inactive effect's parameter reads as its off value)."""
    if key in run_params:
        return float(run_params[key])
    if ":" in key:
        eff, par = key.split(":", 1)
        eff = eff.split("@", 1)[0]  # a measurement's own apparatus effect, <effect>@<measurement> (joint.LEG_SEP)
        p = next(pp for pp in get_effect(eff).params if pp.name == par)
        return p.off_value(study_dict)
    v = get_dotted(study_dict, key)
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
        self.dys = np.asarray(dys, dtype=float)  # the levels' mean differences (leave-one-out)

    def __call__(self, v: float) -> np.ndarray:
        u = (float(v) - self.x0) / self.sx
        powers = u ** np.arange(self.coef.shape[0] - 1, -1, -1)
        return powers @ self.coef

    @property
    def hull(self) -> tuple[float, float]:
        return float(self.xs.min()), float(self.xs.max())


@dataclass(frozen=True)
class Interaction:
    """The interaction of two parameters that act only together (a crust's thickness and cohesion):
    ``phi_a phi_b dy``, ``phi = (p - p_anchor) / (p_corner - p_anchor)``, with ``dy`` the additive
    surrogate's miss at the factorial's far corner (the run differing from the anchor in both). It
    is zero along both axes through the anchor, so the additive part stays as it was there, and the
    surrogate passes through all four corners of a 2 x 2 factorial: bilinear in the pair."""

    key_a: str
    key_b: str
    a0: float
    a1: float
    b0: float
    b1: float
    dy: np.ndarray

    def __call__(self, p: Mapping[str, float]) -> np.ndarray:
        if self.key_a not in p or self.key_b not in p:
            return np.zeros_like(self.dy)
        fa = (float(p[self.key_a]) - self.a0) / (self.a1 - self.a0)
        fb = (float(p[self.key_b]) - self.b0) / (self.b1 - self.b0)
        return fa * fb * self.dy


class Surrogate:
    """Output-space surrogate around an anchor run: y(p) = y_A + sum_j [D_j(p_j) - D_j(a_j)] (additive),
    plus the :class:`Interaction` of any pair of parameters that act only together."""

    def __init__(self, anchor: RunOutput, y_anchor: np.ndarray, increments: dict[str, Increment],
                 interactions: Sequence[Interaction] = ()) -> None:
        self.anchor, self.y_anchor, self.inc = anchor, y_anchor, increments
        self.a = {k: param_value(anchor.params, k, anchor.study) for k in increments}
        self._d0 = {k: inc(self.a[k]) for k, inc in increments.items()}
        self.interactions = list(interactions)

    def additive(self, p: Mapping[str, float]) -> np.ndarray:
        y = self.y_anchor.copy()
        for k, inc in self.inc.items():
            if k in p:
                y = y + inc(p[k]) - self._d0[k]
        return y

    def __call__(self, p: Mapping[str, float]) -> np.ndarray:
        y = self.additive(p)
        for term in self.interactions:
            y = y + term(p)
        return y


def build_interactions(sur: Surrogate, runs: Sequence[RunOutput], vectors: Mapping[str, np.ndarray],
                       pairs: Sequence[tuple[str, str]]) -> list[Interaction]:
    """Each pair's :class:`Interaction` around ``sur``'s anchor: from the run that differs from the
    anchor in both keys of the pair only, both within the increments' hulls (the nearest such run,
    in units of the hulls); none where the pair has no such run or an increment is missing."""
    out = []
    anchor = sur.anchor
    usable = [r for r in runs if r.ok and not is_replicate(r.role) and r.case_id in vectors]
    for ka, kb in pairs:
        if ka not in sur.inc or kb not in sur.inc:
            continue
        a0, b0 = sur.a[ka], sur.a[kb]
        (la, ha), (lb, hb) = sur.inc[ka].hull, sur.inc[kb].hull
        best: tuple[float, RunOutput, float, float] | None = None
        for r in usable:
            if differing_params(anchor, r) != {ka, kb}:
                continue
            xa, xb = param_value(r.params, ka, r.study), param_value(r.params, kb, r.study)
            if not (la - 1e-12 <= xa <= ha + 1e-12 and lb - 1e-12 <= xb <= hb + 1e-12):
                continue
            dist = math.hypot((xa - a0) / ((ha - la) or 1.0), (xb - b0) / ((hb - lb) or 1.0))
            if best is None or dist < best[0]:
                best = (dist, r, xa, xb)
        if best is None:
            continue
        _, r, xa, xb = best
        p = {k: param_value(r.params, k, r.study) for k in sur.inc}
        dy = np.asarray(vectors[r.case_id], dtype=float) - sur.additive(p)
        out.append(Interaction(ka, kb, a0, xa, b0, xb, dy))
    return out


def build_increments(runs: Sequence[RunOutput], vectors: Mapping[str, np.ndarray], keys: Sequence[str],
                     anchor: RunOutput) -> dict[str, Increment]:
    """For each key, the star family (a base run and runs differing from it in that key only) with the
    most points (ties: the base nearest the anchor)."""
    usable = [r for r in runs if r.ok and not is_replicate(r.role) and r.case_id in vectors]
    out: dict[str, Increment] = {}
    for key in keys:
        best: tuple[int, int, RunOutput, list[RunOutput]] | None = None
        for base in usable:
            members = []
            for r in usable:
                if r is base:
                    continue
                diff = differing_params(base, r)
                if diff == {key}:
                    members.append(r)
            if not members:
                continue
            levels = {round(param_value(m.params, key, m.study), 12) for m in members}
            levels.discard(round(param_value(base.params, key, base.study), 12))
            n = len(levels)
            dist = len(differing_params(base, anchor))
            if best is None or (n, -dist) > (best[0], -best[1]):
                best = (n, dist, base, members)
        if best is None or best[0] < 1:
            continue
        _, _, base, members = best
        xb = param_value(base.params, key, base.study)
        pts: dict[float, list[np.ndarray]] = {round(xb, 12): [np.zeros_like(vectors[base.case_id])]}
        for m in members:
            x = round(param_value(m.params, key, m.study), 12)
            pts.setdefault(x, []).append(vectors[m.case_id] - vectors[base.case_id])
        xs = np.array(sorted(pts))
        dys = np.array([np.mean(pts[x], axis=0) for x in xs])
        out[key] = Increment(key, xs, dys, base.case_id)
    return out


def differing_params(a: RunOutput, b: RunOutput) -> set[str]:
    keys = set(a.params) | set(b.params)
    out = set()
    for k in keys:
        va = param_value(a.params, k, a.study)
        vb = param_value(b.params, k, b.study)
        if not same_value(va, vb):
            out.add(k)
    return out


# ---------------------------------------------------------------- fitting
def surrogate_objective(comp: Comparison, sur: Surrogate | None, y_fixed: np.ndarray | None, specs: Sequence[PSpec],
               fixed: Mapping[str, float], outputs_fixed: Sequence[tuple[Effect, dict[str, float]]],
               resolve: Callable[[str], Effect] = get_effect,
               penalty: Callable[[Mapping[str, float]], float] | None = None) -> Callable[[np.ndarray], float]:
    """chi2 of the model at a parameter vector ``u`` (of ``specs``), plus ``penalty`` of the full
    parameter dict (the priors' chi-square, where the loop has priors)."""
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
            outs.append((resolve(eff), vals))
        chi2 = comp.chi2(comp.apply_outputs(y, outs))
        return chi2 + penalty(p) if penalty is not None else chi2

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


