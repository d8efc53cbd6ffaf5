"""Mohr-Coulomb strength from triaxial tests, for DEM results and measured data alike.

Data convention (tidy, long form, compression positive): one row per sample of a
test, the test identified by its nominal confining pressure ``sigma3_Pa``;
``axial_strain`` (compression positive, dimensionless), ``deviator_stress_Pa``
(sigma1 - sigma3); optional ``volumetric_strain`` (contraction positive),
``sigma1_Pa``, ``sigma3_meas_Pa``, ``mean_stress_Pa``, ``void_ratio``.

The pipeline is ``read_triaxial_csv`` (or a DEM-produced frame) ->
``extract_states`` (one row per test) -> ``fit_states`` / ``fit_mohr_coulomb``
-> ``strength_summary`` (the content of a ``strength.json``), plus two plots.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np
import pandas as pd

from regomech.errors import ConfigError, FitError
from regomech.io.tables import check_units, read_table
from regomech.analysis.triaxial_data import OPTIONAL_COLUMNS, REQUIRED_COLUMNS, validate_triaxial_curves

__all__ = [
    "REQUIRED_COLUMNS",
    "OPTIONAL_COLUMNS",
    "MohrCoulombFit",
    "read_triaxial_csv",
    "validate_triaxial_curves",
    "extract_states",
    "fit_mohr_coulomb",
    "fit_states",
    "strength_summary",
    "plot_stress_strain",
    "plot_mohr_circles",
]

CohesionMode = Literal["free", "zero"]
StateKind = Literal["peak", "critical"]

_trapezoid = getattr(np, "trapezoid", None) or getattr(np, "trapz")  # noqa: B009  (numpy < 2 lacks trapezoid)


# --------------------------------------------------------------------------- #
# Reading and validation: one rule set, in regomech.analysis.triaxial_data
# --------------------------------------------------------------------------- #
def read_triaxial_csv(path: str | Path, *, warn_units: bool = True) -> pd.DataFrame:
    """Read a triaxial-curves CSV and validate it, so bad lab files fail before any fit.

    Lines starting with ``#`` are comments. The rules are those of
    :func:`regomech.analysis.triaxial_data.validate_triaxial_curves` (ConfigError naming the
    file, the column, the data row and its line); a column in other units
    (``sigma3_kPa``, ``axial_strain_pct``) is refused with the factor to SI. With
    ``warn_units`` a ``UserWarning`` hints at kPa when the largest confining
    pressure is below 1 kPa.
    """
    raw, lines = read_table(path, "triaxial data")
    check_units(path, list(raw.columns), set(REQUIRED_COLUMNS + OPTIONAL_COLUMNS))
    curves = validate_triaxial_curves(raw, source=str(path), lines=lines, warn_units=warn_units)
    for col in curves.columns:  # other columns: numbers where they are numbers
        if col not in REQUIRED_COLUMNS + OPTIONAL_COLUMNS:
            as_num = pd.to_numeric(curves[col], errors="coerce")
            if as_num.notna().all():
                curves[col] = as_num
    return curves


# --------------------------------------------------------------------------- #
# Per-test states
# --------------------------------------------------------------------------- #
def _strain_average(eps: np.ndarray, q: np.ndarray) -> float:
    """Mean of q over strain (trapezoid), so uneven sampling does not bias the mean."""
    width = float(eps[-1] - eps[0])
    if eps.size < 2 or width <= 0.0:
        return float(np.mean(q))
    return float(_trapezoid(q, eps) / width)


def _e50(eps: np.ndarray, q: np.ndarray, i_peak: int) -> float:
    """Secant modulus q50 / (eps50 - eps0), eps0 the first strain of the test (start of shear)."""
    q_half = 0.5 * float(q[i_peak])
    if not q_half > 0.0:
        return math.nan
    above = np.flatnonzero(q[: i_peak + 1] >= q_half)
    i = int(above[0])
    if i == 0:
        return math.nan  # already past half the peak at the first sample: unresolved
    q0, q1, e0, e1 = float(q[i - 1]), float(q[i]), float(eps[i - 1]), float(eps[i])
    eps50 = e1 if q1 == q0 else e0 + (q_half - q0) * (e1 - e0) / (q1 - q0)
    d_eps = eps50 - float(eps[0])
    return q_half / d_eps if d_eps > 0.0 else math.nan


def _dilatancy_angle_deg(
    eps: np.ndarray, eps_v: np.ndarray, i_peak: int, half_width: float
) -> float:
    """psi = arcsin(-r / (2 - r)), r = d eps_v / d eps_a regressed in a window round the peak."""
    finite = np.isfinite(eps_v)
    if finite.sum() < 2:
        return math.nan
    e, v = eps[finite], eps_v[finite]
    e_peak = float(eps[i_peak])
    in_window = np.abs(e - e_peak) <= half_width
    if np.unique(e[in_window]).size < 2:
        # Window too narrow for the sampling: fall back to the 3 nearest samples.
        in_window = np.zeros(e.size, dtype=bool)
        in_window[np.argsort(np.abs(e - e_peak), kind="stable")[:3]] = True
    ew, vw = e[in_window], v[in_window]
    if np.unique(ew).size < 2:
        return math.nan
    r = float(np.polyfit(ew, vw, 1)[0])
    if r == 2.0:
        return math.nan
    arg = -r / (2.0 - r)
    if not -1.0 <= arg <= 1.0:
        return math.nan  # not a physical triaxial-compression strain path
    return math.degrees(math.asin(arg))


def extract_states(
    curves: pd.DataFrame,
    critical_fraction: float = 0.2,
    *,
    dilatancy_window: float = 0.05,
) -> pd.DataFrame:
    """Reduce each test to its peak and critical (large-strain) states, one row per sigma3.

    Columns: ``sigma3_nominal_Pa``; ``sigma3_Pa`` (mean of ``sigma3_meas_Pa`` when
    present, since DEM servos and lab cells do not hold the nominal value
    exactly, else nominal); ``peak_deviator_Pa``; ``axial_strain_at_peak``;
    ``critical_deviator_Pa`` (strain-weighted mean deviator over the last
    ``critical_fraction`` of the axial-strain range); ``e50_Pa`` (secant modulus
    q_peak/2 / (eps50 - eps0), eps50 interpolated where q first reaches
    q_peak/2, eps0 the first strain of the test); ``dilatancy_angle_deg``;
    ``critical_void_ratio`` (mean void ratio over the same window, NaN if
    absent); ``n_samples``.

    Dilatancy: with eps_v contraction positive and r = d eps_v / d eps_a, the
    triaxial-compression dilatancy angle is psi = arcsin(-r / (2 - r))
    (positive when dilating). r is the least-squares slope of eps_v against
    eps_a over samples within +/- ``dilatancy_window`` times the axial-strain
    range of the peak strain (at least the 3 nearest samples). NaN without
    volumetric strain.
    """
    if not 0.0 < critical_fraction <= 1.0:
        raise ConfigError(f"critical_fraction must be in (0, 1], got {critical_fraction!r}")
    if not 0.0 < dilatancy_window <= 1.0:
        raise ConfigError(f"dilatancy_window must be in (0, 1], got {dilatancy_window!r}")
    data = validate_triaxial_curves(curves)
    has_vol = "volumetric_strain" in data.columns
    has_meas = "sigma3_meas_Pa" in data.columns
    has_void = "void_ratio" in data.columns
    rows: list[dict[str, Any]] = []
    for s3_nominal, group in data.groupby("sigma3_Pa", sort=True):
        eps = group["axial_strain"].to_numpy()
        q = group["deviator_stress_Pa"].to_numpy()
        i_peak = int(np.argmax(q))
        sigma3 = float(s3_nominal)
        if has_meas:
            meas = group["sigma3_meas_Pa"].to_numpy()
            if np.isfinite(meas).any():
                sigma3 = float(np.nanmean(meas))
        e_range = float(eps[-1] - eps[0])
        window = eps >= float(eps[-1]) - critical_fraction * e_range
        critical = _strain_average(eps[window], q[window])
        psi = (
            _dilatancy_angle_deg(
                eps, group["volumetric_strain"].to_numpy(), i_peak, dilatancy_window * e_range
            )
            if has_vol
            else math.nan
        )
        void_cs = math.nan
        if has_void:
            void = group["void_ratio"].to_numpy()[window]
            if np.isfinite(void).any():
                void_cs = float(np.nanmean(void))
        rows.append(
            {
                "sigma3_nominal_Pa": float(s3_nominal),
                "sigma3_Pa": sigma3,
                "peak_deviator_Pa": float(q[i_peak]),
                "axial_strain_at_peak": float(eps[i_peak]),
                "critical_deviator_Pa": critical,
                "e50_Pa": _e50(eps, q, i_peak),
                "dilatancy_angle_deg": psi,
                "critical_void_ratio": void_cs,
                "n_samples": int(len(group)),
            }
        )
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------- #
# Fitting
# --------------------------------------------------------------------------- #
def _json_float(x: float) -> float | None:
    """NaN/inf are not JSON; map them to null."""
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True)
class MohrCoulombFit:
    """A Mohr-Coulomb envelope tau = c + sigma tan(phi) fitted to principal-stress pairs.

    ``n_phi`` and ``intercept_Pa`` are the fitted line sigma1 = N sigma3 + b in
    the principal-stress plane. Standard errors are NaN when undefined (an
    exact two-point fit) and 0 for a cohesion that was fixed at zero.
    ``notes`` says in words why (clamping, exact fit).
    """

    friction_angle_deg: float
    cohesion_Pa: float
    friction_angle_se_deg: float
    cohesion_se_Pa: float
    n_points: int
    r_squared: float
    rmse_Pa: float
    sigma3_Pa: tuple[float, ...]
    sigma1_Pa: tuple[float, ...]
    cohesion_mode: str
    cohesion_clamped: bool = False
    n_phi: float = math.nan
    intercept_Pa: float = math.nan
    notes: tuple[str, ...] = field(default_factory=tuple)

    def shear_strength_Pa(self, sigma_n_Pa: float | np.ndarray) -> float | np.ndarray:
        """tau_f = c + sigma_n tan(phi): the envelope, for plotting and checks."""
        return self.cohesion_Pa + np.asarray(sigma_n_Pa) * math.tan(
            math.radians(self.friction_angle_deg)
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-friendly dict (lists, floats, NaN as None)."""
        return {
            "friction_angle_deg": _json_float(self.friction_angle_deg),
            "cohesion_Pa": _json_float(self.cohesion_Pa),
            "friction_angle_se_deg": _json_float(self.friction_angle_se_deg),
            "cohesion_se_Pa": _json_float(self.cohesion_se_Pa),
            "n_points": int(self.n_points),
            "r_squared": _json_float(self.r_squared),
            "rmse_Pa": _json_float(self.rmse_Pa),
            "sigma3_Pa": [float(x) for x in self.sigma3_Pa],
            "sigma1_Pa": [float(x) for x in self.sigma1_Pa],
            "cohesion_mode": self.cohesion_mode,
            "cohesion_clamped": bool(self.cohesion_clamped),
            "n_phi": _json_float(self.n_phi),
            "intercept_Pa": _json_float(self.intercept_Pa),
            "notes": list(self.notes),
        }


def _phi_from_n(n_phi: float) -> float:
    """phi = arcsin((N - 1) / (N + 1)), in degrees."""
    return math.degrees(math.asin((n_phi - 1.0) / (n_phi + 1.0)))


def _check_slope(n_phi: float) -> None:
    if not math.isfinite(n_phi) or n_phi < 1.0:
        raise FitError(
            f"fitted slope N = d sigma1 / d sigma3 = {n_phi:.6g} < 1 implies a negative "
            "friction angle; the data do not describe a Mohr-Coulomb material"
        )


def _fit_through_origin(
    x: np.ndarray, y: np.ndarray
) -> tuple[float, float, float, np.ndarray]:
    """sigma1 = N sigma3: returns N, SE of phi (deg), residual dof, residuals."""
    sxx = float(np.dot(x, x))
    n_phi = float(np.dot(x, y)) / sxx
    _check_slope(n_phi)
    resid = y - n_phi * x
    dof = x.size - 1
    if dof <= 0:
        se_phi = math.nan
    else:
        s2 = float(np.dot(resid, resid)) / dof
        se_n = math.sqrt(s2 / sxx)
        se_phi = math.degrees(se_n / ((n_phi + 1.0) * math.sqrt(n_phi)))
    return n_phi, se_phi, dof, resid


def fit_mohr_coulomb(
    sigma3_Pa: Sequence[float] | np.ndarray,
    sigma1_Pa: Sequence[float] | np.ndarray,
    cohesion: CohesionMode = "free",
) -> MohrCoulombFit:
    """Fit c and phi by least squares in the principal-stress plane.

    sigma1 = N sigma3 + 2 c sqrt(N), N = (1 + sin phi) / (1 - sin phi), is linear
    in sigma3 (slope N, intercept b = 2 c sqrt(N)), so ordinary least squares
    on (sigma3, sigma1) gives N and b with their covariance s^2 (X'X)^-1; the
    delta method carries it to phi = arcsin((N-1)/(N+1)) and c = b / (2 sqrt N).
    The noise model is iid error on sigma1 (the measured peak), sigma3 known.

    ``cohesion="free"`` imposes c >= 0: a negative unconstrained intercept is
    refitted through the origin and flagged ``cohesion_clamped``.
    ``cohesion="zero"`` forces c = 0 (slope-only fit). At least two distinct
    confining pressures are required in both modes; with exactly two points
    and free cohesion the line is exact and the standard errors are NaN.
    ``r_squared`` is 1 - SSR/SST with SST about the mean of sigma1 in both
    modes; ``rmse_Pa`` = sqrt(SSR / n).
    """
    if cohesion not in ("free", "zero"):
        raise ConfigError(f"cohesion must be 'free' or 'zero', got {cohesion!r}")
    try:
        x = np.asarray(sigma3_Pa, dtype=float).ravel()
        y = np.asarray(sigma1_Pa, dtype=float).ravel()
    except (TypeError, ValueError) as exc:
        raise FitError(f"stresses must be numeric: {exc}") from exc
    if x.size != y.size:
        raise FitError(f"sigma3_Pa has {x.size} values but sigma1_Pa has {y.size}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise FitError("non-finite (NaN/inf) stress in the Mohr-Coulomb fit input")
    n_distinct = np.unique(x).size
    if n_distinct < 2:
        raise FitError(
            f"a Mohr-Coulomb fit needs at least two distinct confining pressures, got "
            f"{n_distinct} ({x.size} point(s)); add tests at other sigma3"
        )
    if (y < x).any():
        i = int(np.flatnonzero(y < x)[0])
        raise FitError(
            f"sigma1 < sigma3 at point {i} (sigma3={x[i]:g} Pa, sigma1={y[i]:g} Pa): "
            "sigma1 must be the major principal stress (compression positive)"
        )
    n = x.size
    notes: list[str] = []
    clamped = False

    if cohesion == "free":
        x_mean = float(x.mean())
        dx = x - x_mean
        sxx = float(np.dot(dx, dx))
        n_phi = float(np.dot(dx, y - y.mean())) / sxx
        intercept = float(y.mean()) - n_phi * x_mean
        if intercept < 0.0:
            clamped = True
            notes.append(
                f"unconstrained intercept {intercept:.6g} Pa < 0 (negative cohesion); "
                "refitted with c = 0"
            )
        else:
            _check_slope(n_phi)
            resid = y - (n_phi * x + intercept)
            dof = n - 2
            if dof <= 0:
                se_phi = se_c = math.nan
                notes.append(
                    "exactly two points with free cohesion: the fit is exact, "
                    "standard errors are undefined (NaN)"
                )
            else:
                s2 = float(np.dot(resid, resid)) / dof
                var_n = s2 / sxx
                var_b = s2 * (1.0 / n + x_mean**2 / sxx)
                cov_nb = -x_mean * s2 / sxx
                root_n = math.sqrt(n_phi)
                dphi_dn = 1.0 / ((n_phi + 1.0) * root_n)
                dc_dn = -intercept / (4.0 * n_phi * root_n)
                dc_db = 1.0 / (2.0 * root_n)
                se_phi = math.degrees(dphi_dn * math.sqrt(var_n))
                var_c = dc_dn**2 * var_n + 2.0 * dc_dn * dc_db * cov_nb + dc_db**2 * var_b
                se_c = math.sqrt(max(var_c, 0.0))
            c = intercept / (2.0 * math.sqrt(n_phi))
    if cohesion == "zero" or clamped:
        n_phi, se_phi, _, resid = _fit_through_origin(x, y)
        intercept = 0.0
        c = 0.0
        se_c = 0.0  # fixed, not estimated

    ssr = float(np.dot(resid, resid))
    sst = float(np.dot(y - y.mean(), y - y.mean()))
    r2 = 1.0 - ssr / sst if sst > 0.0 else math.nan
    return MohrCoulombFit(
        friction_angle_deg=_phi_from_n(n_phi),
        cohesion_Pa=float(c),
        friction_angle_se_deg=float(se_phi),
        cohesion_se_Pa=float(se_c),
        n_points=int(n),
        r_squared=float(r2),
        rmse_Pa=math.sqrt(ssr / n),
        sigma3_Pa=tuple(float(v) for v in x),
        sigma1_Pa=tuple(float(v) for v in y),
        cohesion_mode=cohesion,
        cohesion_clamped=clamped,
        n_phi=float(n_phi),
        intercept_Pa=float(intercept),
        notes=tuple(notes),
    )


_DEVIATOR_COLUMN = {"peak": "peak_deviator_Pa", "critical": "critical_deviator_Pa"}


def fit_states(
    states: pd.DataFrame,
    which: StateKind = "peak",
    cohesion: CohesionMode = "free",
) -> MohrCoulombFit:
    """Fit the peak or critical envelope from an ``extract_states`` table (sigma1 = sigma3 + q)."""
    if which not in _DEVIATOR_COLUMN:
        raise ConfigError(f"which must be 'peak' or 'critical', got {which!r}")
    q_col = _DEVIATOR_COLUMN[which]
    for col in ("sigma3_Pa", q_col):
        if col not in states.columns:
            raise FitError(f"states table lacks column {col!r}; build it with extract_states")
    sigma3 = states["sigma3_Pa"].to_numpy(dtype=float)
    q = states[q_col].to_numpy(dtype=float)
    return fit_mohr_coulomb(sigma3, sigma3 + q, cohesion=cohesion)


def strength_summary(
    curves: pd.DataFrame,
    cohesion: CohesionMode = "free",
    *,
    critical_fraction: float = 0.2,
) -> dict[str, Any]:
    """Everything a ``strength.json`` holds: peak and critical fits and the per-test states.

    NaN values become None so the dict dumps as strict JSON.
    """
    states = extract_states(curves, critical_fraction=critical_fraction)
    records = [
        {k: (_json_float(v) if isinstance(v, float) else v) for k, v in rec.items()}
        for rec in states.to_dict(orient="records")
    ]
    return {
        "peak": fit_states(states, "peak", cohesion).to_dict(),
        "critical": fit_states(states, "critical", cohesion).to_dict(),
        "states": records,
        "critical_fraction": float(critical_fraction),
    }


# --------------------------------------------------------------------------- #
# Plots (Figure API, no pyplot state)
# --------------------------------------------------------------------------- #
def _new_figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    from regomech.util import save_figure_atomic

    return save_figure_atomic(fig, out, dpi=120)


def plot_stress_strain(curves: pd.DataFrame, path: str | Path) -> Path:
    """Deviator and volumetric strain vs axial strain, one line per sigma3, saved as PNG."""
    data = validate_triaxial_curves(curves)
    fig = _new_figure(11.0, 4.5)
    ax_q, ax_v = fig.subplots(1, 2)
    has_vol = "volumetric_strain" in data.columns
    for s3, group in data.groupby("sigma3_Pa", sort=True):
        label = f"σ3 = {s3 / 1e3:g} kPa"
        eps_pct = 100.0 * group["axial_strain"].to_numpy()
        ax_q.plot(eps_pct, group["deviator_stress_Pa"].to_numpy() / 1e3, label=label)
        if has_vol:
            ax_v.plot(eps_pct, 100.0 * group["volumetric_strain"].to_numpy(), label=label)
    ax_q.set_xlabel("axial strain ε_a [%]")
    ax_q.set_ylabel("deviator stress q = σ1 − σ3 [kPa]")
    ax_q.grid(True, alpha=0.3)
    ax_q.legend(fontsize="small")
    ax_v.set_xlabel("axial strain ε_a [%]")
    ax_v.set_ylabel("volumetric strain ε_v [%] (contraction +)")
    ax_v.grid(True, alpha=0.3)
    if has_vol:
        ax_v.axhline(0.0, color="0.5", lw=0.8)
        ax_v.legend(fontsize="small")
    else:
        ax_v.text(0.5, 0.5, "no volumetric strain", ha="center", va="center",
                  transform=ax_v.transAxes)
    return _save(fig, path)


def plot_mohr_circles(
    states: pd.DataFrame,
    fit: MohrCoulombFit,
    path: str | Path,
    which: StateKind = "peak",
) -> Path:
    """Mohr circles of the (peak) states with the fitted envelope tau = c + sigma tan phi, PNG."""
    if which not in _DEVIATOR_COLUMN:
        raise ConfigError(f"which must be 'peak' or 'critical', got {which!r}")
    sigma3 = states["sigma3_Pa"].to_numpy(dtype=float) / 1e3
    sigma1 = sigma3 + states[_DEVIATOR_COLUMN[which]].to_numpy(dtype=float) / 1e3
    fig = _new_figure(8.0, 5.0)
    ax = fig.subplots()
    theta = np.linspace(0.0, math.pi, 181)
    for s3, s1 in zip(sigma3, sigma1):
        centre, radius = 0.5 * (s1 + s3), 0.5 * (s1 - s3)
        ax.plot(centre + radius * np.cos(theta), radius * np.sin(theta),
                label=f"σ3 = {s3:g} kPa")
    s_max = 1.1 * float(sigma1.max())
    sig = np.linspace(0.0, s_max, 50)
    tau = np.asarray(fit.shear_strength_Pa(sig * 1e3)) / 1e3
    ax.plot(sig, tau, "k--",
            label=f"τ = {fit.cohesion_Pa / 1e3:.3g} kPa + σ tan {fit.friction_angle_deg:.3g}°")
    r_max = float(0.5 * (sigma1 - sigma3).max())
    ax.set_xlim(0.0, s_max)
    ax.set_ylim(0.0, 1.3 * r_max if r_max > 0 else 1.0)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("normal stress σ [kPa]")
    ax.set_ylabel("shear stress τ [kPa]")
    ax.set_title(f"Mohr-Coulomb envelope ({which})")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="upper left")
    return _save(fig, path)
