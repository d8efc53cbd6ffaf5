"""Tests of the Mohr-Coulomb fitting of triaxial tests (regomech.analysis.mohr_coulomb)."""
from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from regomech.errors import ConfigError, FitError
from regomech.analysis.mohr_coulomb import (
    MohrCoulombFit,
    extract_states,
    fit_mohr_coulomb,
    fit_states,
    plot_mohr_circles,
    plot_stress_strain,
    read_triaxial_csv,
    strength_summary,
    validate_triaxial_curves,
)


def n_phi(phi_deg: float) -> float:
    s = math.sin(math.radians(phi_deg))
    return (1.0 + s) / (1.0 - s)


def mc_sigma1(sigma3: np.ndarray, phi_deg: float, c_pa: float) -> np.ndarray:
    """Exact sigma1 at failure for a Mohr-Coulomb material."""
    n = n_phi(phi_deg)
    return n * np.asarray(sigma3, dtype=float) + 2.0 * c_pa * math.sqrt(n)


SIGMA3 = np.array([10e3, 25e3, 50e3, 75e3, 100e3, 150e3, 200e3, 300e3])


# --------------------------------------------------------------------------- #
# fit_mohr_coulomb
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("phi,c", [(35.0, 5e3), (20.0, 50e3), (42.0, 0.0), (0.0, 30e3)])
def test_exact_circles_recover_c_and_phi(phi: float, c: float) -> None:
    fit = fit_mohr_coulomb(SIGMA3, mc_sigma1(SIGMA3, phi, c))
    assert fit.friction_angle_deg == pytest.approx(phi, abs=1e-9)
    assert fit.cohesion_Pa == pytest.approx(c, abs=1e-6)
    assert fit.r_squared == pytest.approx(1.0)
    assert fit.rmse_Pa == pytest.approx(0.0, abs=1e-6)
    assert fit.n_points == SIGMA3.size
    assert not fit.cohesion_clamped
    assert fit.cohesion_mode == "free"


def test_exact_circles_tangent_to_envelope() -> None:
    """Each Mohr circle touches tau = c + sigma tan(phi): distance centre-line == radius."""
    phi, c = 33.0, 12e3
    s1 = mc_sigma1(SIGMA3, phi, c)
    fit = fit_mohr_coulomb(SIGMA3, s1)
    t = math.radians(fit.friction_angle_deg)
    centre, radius = 0.5 * (s1 + SIGMA3), 0.5 * (s1 - SIGMA3)
    dist = (fit.cohesion_Pa + centre * math.tan(t)) * math.cos(t)
    np.testing.assert_allclose(dist, radius, rtol=1e-10)


def _noisy(seed: int, phi: float = 34.0, c: float = 20e3, sd: float = 3e3):
    rng = np.random.default_rng(seed)
    s1 = mc_sigma1(SIGMA3, phi, c) + rng.normal(0.0, sd, SIGMA3.size)
    return fit_mohr_coulomb(SIGMA3, s1)


def test_noisy_within_three_standard_errors() -> None:
    fit = _noisy(12345)
    assert fit.friction_angle_se_deg > 0 and fit.cohesion_se_Pa > 0
    assert abs(fit.friction_angle_deg - 34.0) < 3 * fit.friction_angle_se_deg
    assert abs(fit.cohesion_Pa - 20e3) < 3 * fit.cohesion_se_Pa
    assert 0.99 < fit.r_squared < 1.0
    assert fit.rmse_Pa > 0


def test_standard_error_coverage_over_seeds() -> None:
    """Delta-method SEs are honest: ~91% within 2 SE expected for 6 dof (t-distribution)."""
    hits_phi = hits_c = 0
    reps = 200
    for seed in range(reps):
        fit = _noisy(seed)
        hits_phi += abs(fit.friction_angle_deg - 34.0) < 2 * fit.friction_angle_se_deg
        hits_c += abs(fit.cohesion_Pa - 20e3) < 2 * fit.cohesion_se_Pa
    assert hits_phi / reps >= 0.80
    assert hits_c / reps >= 0.80
    # and not absurdly conservative either
    assert hits_phi / reps <= 0.995
    assert hits_c / reps <= 0.995


def test_standard_errors_match_empirical_scatter() -> None:
    fits = [_noisy(1000 + s) for s in range(300)]
    phis = np.array([f.friction_angle_deg for f in fits])
    cs = np.array([f.cohesion_Pa for f in fits])
    se_phi = np.median([f.friction_angle_se_deg for f in fits])
    se_c = np.median([f.cohesion_se_Pa for f in fits])
    assert phis.std() == pytest.approx(se_phi, rel=0.25)
    assert cs.std() == pytest.approx(se_c, rel=0.25)


def test_single_confining_pressure_refused() -> None:
    with pytest.raises(FitError, match="two distinct confining pressures"):
        fit_mohr_coulomb([100e3], [400e3])
    with pytest.raises(FitError, match="two distinct"):
        fit_mohr_coulomb([100e3, 100e3, 100e3], [390e3, 400e3, 410e3])
    with pytest.raises(FitError, match="two distinct"):
        fit_mohr_coulomb([100e3], [400e3], cohesion="zero")


def test_two_points_exact_fit_has_nan_standard_errors() -> None:
    s3 = np.array([50e3, 150e3])
    fit = fit_mohr_coulomb(s3, mc_sigma1(s3, 30.0, 10e3))
    assert fit.friction_angle_deg == pytest.approx(30.0)
    assert fit.cohesion_Pa == pytest.approx(10e3)
    assert math.isnan(fit.friction_angle_se_deg) and math.isnan(fit.cohesion_se_Pa)
    assert any("exact" in n for n in fit.notes)
    d = fit.to_dict()
    assert d["friction_angle_se_deg"] is None and d["cohesion_se_Pa"] is None
    json.dumps(d, allow_nan=False)


def test_non_finite_and_bad_input_refused() -> None:
    with pytest.raises(FitError, match="non-finite"):
        fit_mohr_coulomb([10e3, 20e3, np.nan], [40e3, 80e3, 120e3])
    with pytest.raises(FitError, match="non-finite"):
        fit_mohr_coulomb([10e3, 20e3], [40e3, np.inf])
    with pytest.raises(FitError, match="has 2 values"):
        fit_mohr_coulomb([10e3, 20e3], [40e3, 80e3, 1.0])
    with pytest.raises(FitError, match="major principal"):
        fit_mohr_coulomb([10e3, 20e3], [40e3, 10e3])
    with pytest.raises(FitError, match="negative"):
        # slope < 1: sigma1 grows slower than sigma3
        fit_mohr_coulomb([10e3, 100e3], [200e3, 210e3])
    with pytest.raises(ConfigError):
        fit_mohr_coulomb(SIGMA3, mc_sigma1(SIGMA3, 30, 0), cohesion="fixed")  # type: ignore[arg-type]


def test_zero_cohesion_mode() -> None:
    s1 = mc_sigma1(SIGMA3, 38.0, 0.0)
    fit = fit_mohr_coulomb(SIGMA3, s1, cohesion="zero")
    assert fit.cohesion_mode == "zero"
    assert fit.cohesion_Pa == 0.0 and fit.cohesion_se_Pa == 0.0
    assert fit.friction_angle_deg == pytest.approx(38.0, abs=1e-9)
    assert fit.intercept_Pa == 0.0
    # with real cohesion in the data, forcing c = 0 raises the apparent phi
    forced = fit_mohr_coulomb(SIGMA3, mc_sigma1(SIGMA3, 30.0, 20e3), cohesion="zero")
    assert forced.friction_angle_deg > 30.0
    assert forced.rmse_Pa > 0 and forced.friction_angle_se_deg > 0
    # two points suffice (one residual dof), SE defined
    two = fit_mohr_coulomb([50e3, 100e3], [150e3, 310e3], cohesion="zero")
    assert math.isfinite(two.friction_angle_se_deg)


def test_negative_intercept_is_clamped_to_zero_cohesion() -> None:
    s1 = n_phi(32.0) * SIGMA3 - 15e3  # unconstrained fit: negative cohesion
    free = fit_mohr_coulomb(SIGMA3, s1, cohesion="free")
    origin = fit_mohr_coulomb(SIGMA3, s1, cohesion="zero")
    assert free.cohesion_clamped
    assert free.cohesion_mode == "free"
    assert free.cohesion_Pa == 0.0
    assert free.friction_angle_deg == pytest.approx(origin.friction_angle_deg)
    assert free.friction_angle_se_deg == pytest.approx(origin.friction_angle_se_deg)
    assert any("refitted with c = 0" in n for n in free.notes)
    assert free.to_dict()["cohesion_clamped"] is True
    assert not fit_mohr_coulomb(SIGMA3, mc_sigma1(SIGMA3, 32, 1e3)).cohesion_clamped


def test_to_dict_is_json_friendly() -> None:
    fit = _noisy(7)
    d = fit.to_dict()
    text = json.dumps(d, allow_nan=False)
    back = json.loads(text)
    assert back["n_points"] == SIGMA3.size
    assert back["sigma3_Pa"] == pytest.approx(list(SIGMA3))
    assert set(back) >= {
        "friction_angle_deg", "cohesion_Pa", "friction_angle_se_deg", "cohesion_se_Pa",
        "n_points", "r_squared", "rmse_Pa", "sigma3_Pa", "sigma1_Pa", "cohesion_mode",
        "cohesion_clamped",
    }
    assert isinstance(fit, MohrCoulombFit)


# --------------------------------------------------------------------------- #
# Synthetic triaxial curves
# --------------------------------------------------------------------------- #
EPS_PEAK = 0.02
EPS_MAX = 0.30
SOFTEN = 0.01  # strain scale of post-peak softening
R_DIL = -0.6  # d eps_v / d eps_a in the dilating branch
EPS_CONTRACT = 0.004  # end of the initial contraction


def synthetic_curve(sigma3: float, q_peak: float, q_crit: float, n: int = 3001) -> pd.DataFrame:
    """Hyperbolic pre-peak q = eps / (a + b eps) to q_peak at EPS_PEAK, exponential softening
    to q_crit; eps_v contracts (slope +0.5) then dilates linearly with slope R_DIL."""
    eps = np.linspace(0.0, EPS_MAX, n)
    assert np.any(np.isclose(eps, EPS_PEAK))
    eps[np.argmin(np.abs(eps - EPS_PEAK))] = EPS_PEAK
    a = EPS_PEAK / (3.0 * q_peak)  # initial modulus 3 q_peak / eps_peak
    b = (EPS_PEAK / q_peak - a) / EPS_PEAK
    q = np.where(
        eps <= EPS_PEAK,
        eps / (a + b * eps),
        q_crit + (q_peak - q_crit) * np.exp(-(eps - EPS_PEAK) / SOFTEN),
    )
    eps_v = np.where(
        eps <= EPS_CONTRACT, 0.5 * eps, 0.5 * EPS_CONTRACT + R_DIL * (eps - EPS_CONTRACT)
    )
    return pd.DataFrame(
        {
            "sigma3_Pa": sigma3,
            "axial_strain": eps,
            "deviator_stress_Pa": q,
            "volumetric_strain": eps_v,
            "void_ratio": 0.6 + 0.5 * eps_v,
        }
    )


def expected_e50(q_peak: float) -> float:
    a = EPS_PEAK / (3.0 * q_peak)
    b = (EPS_PEAK / q_peak - a) / EPS_PEAK
    q_half = 0.5 * q_peak
    return q_half / (a * q_half / (1.0 - b * q_half))


PHI_PEAK, C_PEAK, PHI_CS = 38.0, 8e3, 31.0
S3_TESTS = (25e3, 50e3, 100e3, 200e3)


def synthetic_curves() -> pd.DataFrame:
    frames = []
    for s3 in S3_TESTS:
        q_p = float(mc_sigma1(np.array([s3]), PHI_PEAK, C_PEAK)[0]) - s3
        q_c = float(mc_sigma1(np.array([s3]), PHI_CS, 0.0)[0]) - s3
        frames.append(synthetic_curve(s3, q_p, q_c))
    return pd.concat(frames, ignore_index=True)


def test_extract_states_recovers_known_values() -> None:
    curves = synthetic_curves()
    states = extract_states(curves)
    assert list(states["sigma3_Pa"]) == list(S3_TESTS)
    expected_psi = math.degrees(math.asin(-R_DIL / (2.0 - R_DIL)))
    for row in states.itertuples():
        s3 = row.sigma3_Pa
        q_p = float(mc_sigma1(np.array([s3]), PHI_PEAK, C_PEAK)[0]) - s3
        q_c = float(mc_sigma1(np.array([s3]), PHI_CS, 0.0)[0]) - s3
        assert row.peak_deviator_Pa == pytest.approx(q_p, rel=1e-12)
        assert row.axial_strain_at_peak == pytest.approx(EPS_PEAK)
        assert row.critical_deviator_Pa == pytest.approx(q_c, rel=1e-8)
        assert row.e50_Pa == pytest.approx(expected_e50(q_p), rel=1e-3)
        assert row.e50_Pa == pytest.approx(2.0 * q_p / EPS_PEAK, rel=1e-3)
        assert row.dilatancy_angle_deg == pytest.approx(expected_psi, abs=1e-8)
        assert row.critical_void_ratio == pytest.approx(
            0.6 + 0.5 * (0.5 * EPS_CONTRACT + R_DIL * (0.9 * EPS_MAX - EPS_CONTRACT)), rel=1e-6
        )
        assert row.n_samples == 3001


def test_dilatancy_sign_and_missing_volumetric_strain() -> None:
    curves = synthetic_curves()
    contracting = curves.assign(volumetric_strain=0.3 * curves["axial_strain"])
    psi = extract_states(contracting)["dilatancy_angle_deg"]
    assert np.allclose(psi, math.degrees(math.asin(-0.3 / 1.7)))
    assert (psi < 0).all()
    no_vol = curves.drop(columns=["volumetric_strain"])
    assert extract_states(no_vol)["dilatancy_angle_deg"].isna().all()


def test_extract_states_uses_measured_sigma3_and_fraction() -> None:
    curves = synthetic_curves()
    rng = np.random.default_rng(3)
    curves["sigma3_meas_Pa"] = curves["sigma3_Pa"] * 1.01 + rng.normal(0, 10.0, len(curves))
    states = extract_states(curves)
    np.testing.assert_allclose(states["sigma3_Pa"], np.array(S3_TESTS) * 1.01, rtol=1e-3)
    np.testing.assert_allclose(states["sigma3_nominal_Pa"], S3_TESTS)
    # a window reaching back to the peak raises the 'critical' mean
    wide = extract_states(curves, critical_fraction=1.0)
    assert (wide["critical_deviator_Pa"] > states["critical_deviator_Pa"]).all()
    with pytest.raises(ConfigError, match="critical_fraction"):
        extract_states(curves, critical_fraction=0.0)


def test_critical_mean_is_strain_weighted() -> None:
    """Uneven sampling in the critical window must not bias the mean."""
    eps = np.concatenate([np.linspace(0, 0.8, 50), np.linspace(0.8, 0.9, 400)[1:], [1.0]])
    q = np.where(eps < 0.8, 100.0 * eps, 80.0 + 100.0 * (eps - 0.8))  # linear in window
    curves = pd.DataFrame({"sigma3_Pa": 1e3, "axial_strain": eps, "deviator_stress_Pa": q})
    st = extract_states(curves)
    assert st["critical_deviator_Pa"].iloc[0] == pytest.approx(90.0, rel=1e-9)


def test_fit_states_and_strength_summary() -> None:
    curves = synthetic_curves()
    states = extract_states(curves)
    peak = fit_states(states, "peak")
    crit = fit_states(states, "critical")
    assert peak.friction_angle_deg == pytest.approx(PHI_PEAK, abs=1e-6)
    assert peak.cohesion_Pa == pytest.approx(C_PEAK, rel=1e-6)
    assert crit.friction_angle_deg == pytest.approx(PHI_CS, abs=1e-5)
    assert crit.cohesion_Pa == pytest.approx(0.0, abs=1.0)
    crit0 = fit_states(states, "critical", cohesion="zero")
    assert crit0.friction_angle_deg == pytest.approx(PHI_CS, abs=1e-6)
    with pytest.raises(ConfigError):
        fit_states(states, "residual")  # type: ignore[arg-type]

    summary = strength_summary(curves)
    text = json.dumps(summary, allow_nan=False)
    back = json.loads(text)
    assert set(back) >= {"peak", "critical", "states"}
    assert back["peak"]["friction_angle_deg"] == pytest.approx(PHI_PEAK, abs=1e-6)
    assert len(back["states"]) == len(S3_TESTS)
    assert back["states"][0]["sigma3_Pa"] == pytest.approx(S3_TESTS[0])

    single = curves[curves["sigma3_Pa"] == S3_TESTS[0]]
    with pytest.raises(FitError, match="two distinct"):
        strength_summary(single)


# --------------------------------------------------------------------------- #
# read_triaxial_csv
# --------------------------------------------------------------------------- #
def _write(tmp_path: Path, df: pd.DataFrame, name: str = "tx.csv") -> Path:
    p = tmp_path / name
    df.to_csv(p, index=False)
    return p


def test_read_round_trip(tmp_path: Path) -> None:
    curves = synthetic_curves()
    p = _write(tmp_path, curves)
    back = read_triaxial_csv(p)
    pd.testing.assert_frame_equal(back, curves, check_dtype=False)


def test_read_missing_column_named(tmp_path: Path) -> None:
    p = _write(tmp_path, synthetic_curves().drop(columns=["deviator_stress_Pa"]))
    with pytest.raises(ConfigError, match="deviator_stress_Pa") as info:
        read_triaxial_csv(p)
    assert str(p) in str(info.value)


def test_read_nan_named(tmp_path: Path) -> None:
    df = synthetic_curves()
    df.loc[17, "axial_strain"] = np.nan
    p = _write(tmp_path, df)
    with pytest.raises(ConfigError, match="axial_strain.*NaN.*row 18") as info:
        read_triaxial_csv(p)
    assert str(p) in str(info.value)


def test_read_non_numeric_named(tmp_path: Path) -> None:
    p = tmp_path / "bad.csv"
    p.write_text("sigma3_Pa,axial_strain,deviator_stress_Pa\n1e5,0.0,0\n1e5,0.01,abc\n")
    with pytest.raises(ConfigError, match="deviator_stress_Pa.*non-numeric"):
        read_triaxial_csv(p)


def test_read_decreasing_strain_named(tmp_path: Path) -> None:
    df = synthetic_curves()
    i = 3001 + 100  # inside the second test
    df.loc[i, "axial_strain"] = df.loc[i - 1, "axial_strain"] - 1e-3
    p = _write(tmp_path, df)
    # one message format for measured files and lab CSVs (regomech.analysis.triaxial_data): "sigma3_Pa = 50000"
    with pytest.raises(ConfigError, match="axial_strain.*decreases.*sigma3_Pa = 50000.*line 3103") as info:
        read_triaxial_csv(p)
    assert str(p) in str(info.value)


def test_read_negative_sigma3_and_missing_file(tmp_path: Path) -> None:
    df = synthetic_curves()
    df.loc[0, "sigma3_Pa"] = -5.0
    with pytest.raises(ConfigError, match="sigma3_Pa.*negative"):
        read_triaxial_csv(_write(tmp_path, df))
    with pytest.raises(ConfigError, match="not found"):
        read_triaxial_csv(tmp_path / "nope.csv")


def test_read_kpa_hint(tmp_path: Path) -> None:
    df = synthetic_curves()
    df["sigma3_Pa"] /= 1e3
    df["deviator_stress_Pa"] /= 1e3
    p = _write(tmp_path, df)
    with pytest.warns(UserWarning, match="kPa"):
        read_triaxial_csv(p)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_triaxial_csv(p, warn_units=False)
        read_triaxial_csv(_write(tmp_path, synthetic_curves(), "pa.csv"))


def test_one_rule_set_with_measured_data(tmp_path: Path) -> None:
    """read_triaxial_csv and the loop's measured-data reader share regomech.analysis.triaxial_data's rules.

    Before, a peak sigma3 below 1 kPa was only a warning here while measured.py refused one below
    50 Pa: now below 50 Pa is an error for both (no cell is modelled there; kPa typed as Pa), and
    50 Pa - 1 kPa stays a warning."""
    df = synthetic_curves()
    df["sigma3_Pa"] /= 1e4  # 2.5 .. 20 "Pa": kPa / 10
    df["deviator_stress_Pa"] /= 1e4
    with pytest.raises(ConfigError, match="sigma3_Pa.*below 50 Pa.*kPa"):
        read_triaxial_csv(_write(tmp_path, df))
    pct = synthetic_curves()
    pct["axial_strain"] *= 100
    with pytest.raises(ConfigError, match="axial_strain.*percent"):
        read_triaxial_csv(_write(tmp_path, pct, "pct.csv"))
    with pytest.raises(ConfigError, match="'sigma3_kPa'.*'sigma3_Pa'.*multiply by 1000"):
        read_triaxial_csv(_write(tmp_path, synthetic_curves().rename(columns={"sigma3_Pa": "sigma3_kPa"}), "k.csv"))
    short = synthetic_curves().iloc[list(range(10)) + [3001, 3002]]
    with pytest.raises(ConfigError, match="sigma3_Pa = 50000 has 2 row"):
        validate_triaxial_curves(short)
    text = synthetic_curves()
    text["volumetric_strain"] = text["volumetric_strain"].astype(object)
    text.loc[5, "volumetric_strain"] = "x"
    with pytest.raises(ConfigError, match="volumetric_strain.*'x'.*data row 6"):
        validate_triaxial_curves(text)
    missing_optional = synthetic_curves()
    missing_optional.loc[5, "volumetric_strain"] = np.nan  # optional: missing is allowed in a frame
    assert np.isnan(validate_triaxial_curves(missing_optional)["volumetric_strain"].iloc[5])


def test_validate_in_memory_frame() -> None:
    with pytest.raises(ConfigError, match="sigma3_Pa"):
        validate_triaxial_curves(pd.DataFrame({"axial_strain": [0.0], "deviator_stress_Pa": [0]}))
    with pytest.raises(ConfigError, match="no data"):
        validate_triaxial_curves(
            pd.DataFrame(columns=["sigma3_Pa", "axial_strain", "deviator_stress_Pa"])
        )


# --------------------------------------------------------------------------- #
# Plots
# --------------------------------------------------------------------------- #
def test_plots_written(tmp_path: Path) -> None:
    curves = synthetic_curves()
    states = extract_states(curves)
    fit = fit_states(states, "peak")
    ss = plot_stress_strain(curves, tmp_path / "plots" / "stress_strain.png")
    mc = plot_mohr_circles(states, fit, tmp_path / "mohr.png")
    for p in (ss, mc):
        assert p.exists()
        assert p.stat().st_size > 10_000
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    no_vol = plot_stress_strain(curves.drop(columns=["volumetric_strain"]), tmp_path / "nv.png")
    assert no_vol.stat().st_size > 5_000
