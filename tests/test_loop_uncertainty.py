"""The loop's uncertainty statistics without the engine (regomech.calibration.uncertainty, .realisations).

Issue 15 item 4: intervals valid through the noise -- the realisation scatter of several bed seeds
in each bin's variance, the surrogate's own error, a Birge-ratio inflation of a poor fit, a
bootstrap over the seeds for the scatter's correlation -- and a flat profile reported as not
identifiable with its range, never a sigma.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from regomech.calibration.compare import Comparison
from regomech.calibration.loop import LoopRun
from regomech.calibration.measured import load_measured
from regomech.calibration.realisations import (
    DEFAULT_REPLICATES, SMOOTH_BINS, deviations, is_replicate, loo_residuals, loo_variance, pair_differences,
    level_quad, level_solve, level_split, realisation_variance, replicate_index, replicate_role, smooth_per_series,
)
from regomech.calibration.surrogate import fit_bounded
from regomech.calibration.uncertainty import (
    DELTA_CHI2_IDENTIFIED, NOT_IDENTIFIABLE, assess, birge_factor, profile, profile_interval, seed_sigma, t_factor,
)
from regomech.study.load import read_study_dict

REPO = Path(__file__).resolve().parent.parent
MEASURED = REPO / "studies" / "measured"
GRID = np.linspace(0.3, 0.7, 41)


def _parabola(centre: float, curvature: float) -> np.ndarray:
    """A Delta chi2 profile curvature * (x - centre)^2 on GRID."""
    return curvature * (GRID - centre) ** 2


# ---------------------------------------------------------------- identifiability
def test_a_flat_profile_is_not_identifiable_and_gets_its_range_not_a_sigma() -> None:
    d = 0.9 * np.sin(np.linspace(0, 3, len(GRID))) ** 2  # wiggles, but never 1 above its minimum
    v = assess(0.6, GRID, d, DELTA_CHI2_IDENTIFIED, 0.01, (0.3, 0.7))
    assert v["identifiable"] is False and v["sigma"] is None and v["interval"] is None
    assert v["range"] == [0.3, 0.7] and v["note"].startswith(NOT_IDENTIFIABLE)


def test_a_sharp_profile_gives_its_delta_chi2_interval() -> None:
    d = _parabola(0.5, 1.0 / 0.02**2)  # Delta chi2 = 1 at 0.5 +- 0.02
    v = assess(0.5, GRID, d, DELTA_CHI2_IDENTIFIED, None, (0.3, 0.7))
    assert v["identifiable"] is True
    assert v["interval"] == pytest.approx([0.48, 0.52], abs=2e-3) and v["sigma"] == pytest.approx(0.02, abs=1e-3)


def test_a_seed_scatter_that_fills_the_range_makes_it_not_identifiable() -> None:
    """A sharp profile but a seed bootstrap spanning the range: not identifiable, whatever the curvature says."""
    d = _parabola(0.5, 1.0 / 0.02**2)
    v = assess(0.5, GRID, d, DELTA_CHI2_IDENTIFIED, 0.3, (0.3, 0.7))
    assert v["identifiable"] is False and v["sigma"] is None and "fills the whole range" in v["note"]


def test_the_seed_scatter_adds_in_quadrature() -> None:
    d = _parabola(0.5, 1.0 / 0.03**2)
    v = assess(0.5, GRID, d, DELTA_CHI2_IDENTIFIED, 0.04, (0.3, 0.7))
    assert v["interval"] == pytest.approx([0.45, 0.55], abs=3e-3)  # hypot(0.03, 0.04) = 0.05


def test_an_interval_against_a_bound_says_so() -> None:
    d = _parabola(0.3, 1.0 / 0.05**2)
    v = assess(0.3, GRID, d, DELTA_CHI2_IDENTIFIED, None, (0.3, 0.7))
    assert v["identifiable"] is True and v["interval"][0] == 0.3 and v["interval"][1] == pytest.approx(0.35, abs=2e-3)
    assert "bounded by the range" in v["note"]


def test_the_interval_holds_the_estimate_even_off_the_profile_minimum() -> None:
    d = _parabola(0.5, 1.0 / 0.02**2)
    v = assess(0.56, GRID, d, DELTA_CHI2_IDENTIFIED, None, (0.3, 0.7))  # the best DEM run is not the surrogate's minimum
    lo, hi = v["interval"]
    assert lo == pytest.approx(0.48, abs=2e-3) and hi >= 0.56


def test_profile_interval_linear_crossings() -> None:
    grid = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    d = np.array([4.0, 1.5, 0.0, 0.5, 2.5])
    lo, hi = profile_interval(grid, d, 1.0)
    assert lo == pytest.approx(1.0 + 0.5 / 1.5) and hi == pytest.approx(3.25)


# ---------------------------------------------------------------- a poor fit widens the interval
def test_birge_factor_is_chi2_per_dof_never_below_one() -> None:
    assert birge_factor(50.0, 10) == pytest.approx(5.0)
    assert birge_factor(3.0, 10) == 1.0


def test_noise_inflation_widens_the_interval() -> None:
    """A fit with chi2/dof = 4 (Birge ratio 2): the Delta chi2 threshold is 4, the interval twice as wide."""
    d = _parabola(0.5, 1.0 / 0.02**2)
    good = assess(0.5, GRID, d, DELTA_CHI2_IDENTIFIED * birge_factor(10.0, 10), None, (0.3, 0.7))
    poor = assess(0.5, GRID, d, DELTA_CHI2_IDENTIFIED * birge_factor(40.0, 10), None, (0.3, 0.7))
    assert poor["sigma"] == pytest.approx(2.0 * good["sigma"], rel=0.05)
    # and a profile that rose by 2 across its range (identified at Delta chi2 = 1) is flat within a noise 4 x larger
    shallow = 2.0 * (GRID - 0.3) / 0.4
    assert assess(0.3, GRID, shallow, 1.0, None, (0.3, 0.7))["identifiable"] is True
    assert assess(0.3, GRID, shallow, 4.0, None, (0.3, 0.7))["identifiable"] is False


def test_profile_refits_the_other_parameters() -> None:
    """chi2 = (a - 1)^2 / 0.01 + (b - a)^2 / 1e-4: along a, b follows; the profile is a's own term."""
    def f(u: np.ndarray) -> float:
        return float((u[0] - 1.0) ** 2 / 0.01 + (u[1] - u[0]) ** 2 / 1e-4)

    grid, vals = profile(f, np.array([1.0, 1.0]), [(0.5, 1.5), (0.0, 2.0)], 0, n=11)
    np.testing.assert_allclose(vals, (grid - 1.0) ** 2 / 0.01, atol=1e-3)


# ---------------------------------------------------------------- several replicates in the variance
def test_several_replicates_scatter_enters_each_bins_variance() -> None:
    rng = np.random.default_rng(3)
    n = 40
    scale = np.linspace(1.0, 3.0, n)  # the scatter grows along the series (torque with sinkage)
    ys = [scale * rng.normal(size=n) for _ in range(1 + DEFAULT_REPLICATES)]
    v = realisation_variance(ys, [slice(0, n)], window=1, floor_fraction=0.0)
    np.testing.assert_allclose(v, 2.0 * np.var(np.vstack(ys), axis=0, ddof=1))
    # one replicate is the squared difference of the pair (the old estimate, bin by bin)
    np.testing.assert_allclose(realisation_variance(ys[:2], [slice(0, n)], 1, 0.0), (ys[1] - ys[0]) ** 2)
    # many realisations recover 2 x the true variance, and its growth along the series
    many = [scale * rng.normal(size=n) for _ in range(400)]
    vm = realisation_variance(many, [slice(0, n)])
    np.testing.assert_allclose(vm, 2.0 * scale**2, rtol=0.25)


def test_smoothing_stays_within_a_series_and_floors_a_lucky_bin() -> None:
    v = np.array([1.0, 1.0, 0.0, 1.0, 1.0, 100.0, 100.0, 100.0])
    out = smooth_per_series(v, [slice(0, 5), slice(5, 8)], window=1, floor_fraction=0.25)
    assert out[2] == pytest.approx(0.25 * 0.8)  # floored at a quarter of its series' mean
    np.testing.assert_allclose(out[5:], 100.0)  # the second series does not leak into the first
    sm = smooth_per_series(v, [slice(0, 5), slice(5, 8)], window=SMOOTH_BINS, floor_fraction=0.0)
    assert sm[2] == pytest.approx(0.8) and sm[4] == pytest.approx(2.0 / 3.0)


def test_comparison_takes_the_replicates_variance(tmp_path: Path) -> None:
    """On a shipped dataset's bins: the model variance of 4 realisations, and a chi2 that shrinks as it grows."""
    comp = Comparison(load_measured(MEASURED / "wheel_plain.toml"))
    rng = np.random.default_rng(0)
    y0 = comp.meas.copy()
    reps = [y0 + 0.01 * rng.normal(size=comp.size) * np.abs(y0) for _ in range(3)]
    comp.set_model_noise(y0, *reps)
    slices = [slice(s.offset, s.offset + len(s.meas)) for s in comp.series]
    v, levels = level_split([y0, *reps], slices)
    np.testing.assert_allclose(comp.model_var, v)
    assert comp.levels == levels and [(a, b) for a, b, _ in levels] == [(sl.start, sl.stop) for sl in slices]
    for a, b, var in levels:  # each series' level: 2 x the variance of the realisations' series means
        means = [float(np.mean(y[a:b])) for y in (y0, *reps)]
        assert var == pytest.approx(2.0 * np.var(means, ddof=1))
    assert comp.model_noise["realisations"] == 4 and "4 DEM realisations" in comp.model_noise["method"]
    y = comp.meas * 1.05
    chi_small = comp.chi2(y)
    comp.set_model_noise(y0, *[y0 + 10 * (r - y0) for r in reps])
    assert comp.chi2(y) < chi_small


def test_level_quad_is_the_dense_covariance_chi2() -> None:
    """Sherman-Morrison per series equals r^T C^-1 r with C built densely."""
    rng = np.random.default_rng(5)
    n = 12
    diag = rng.uniform(0.5, 2.0, size=n)
    levels = [(0, 5, 0.7), (5, 11, 3.0)]  # bin 11 has no level
    cov = np.diag(diag)
    for a, b, var in levels:
        cov[a:b, a:b] += var
    r = rng.normal(size=n)
    assert level_quad(r, diag, levels) == pytest.approx(float(r @ np.linalg.solve(cov, r)), rel=1e-12)
    np.testing.assert_allclose(level_solve(r, diag, levels), np.linalg.solve(cov, r), rtol=1e-12)
    assert level_quad(r, diag, []) == pytest.approx(float(np.sum(r * r / diag)))


def test_log_det_is_the_dense_covariances() -> None:
    """``Comparison.log_det`` (per series ``det D (1 + var sum 1/d)``) equals ``slogdet`` of C built
    densely, on a shipped dataset's bins with its levels; a larger scatter raises it."""
    comp = Comparison(load_measured(MEASURED / "wheel_plain.toml"))
    rng = np.random.default_rng(3)
    y0 = comp.meas.copy()
    reps = [y0 + 0.02 * rng.normal() * np.abs(y0) + 0.01 * rng.normal(size=comp.size) * np.abs(y0) for _ in range(3)]
    comp.set_model_noise(y0, *reps)
    assert comp.levels and all(var > 0 for _, _, var in comp.levels)
    cov = np.diag(comp.variance())
    for a, b, var in comp.levels:
        cov[a:b, a:b] += var
    sign, dense = np.linalg.slogdet(cov)
    assert sign > 0 and comp.log_det() == pytest.approx(dense, rel=1e-10, abs=1e-8)
    small = comp.log_det()
    comp.set_model_noise(y0, *[y0 + 3 * (r - y0) for r in reps])
    assert comp.log_det() > small


def test_a_level_counts_once_not_once_per_bin() -> None:
    """A constant residual L over n bins: n L^2 / v per bin alone, but L^2 / (s_L^2 + v / n) with the
    series' level; with the realisations shifted as wholes, the level carries their scatter."""
    for n in (5, 20, 80):
        diag = np.full(n, 1.0)
        r = np.full(n, 2.0)
        assert level_quad(r, diag, []) == pytest.approx(4.0 * n)
        assert level_quad(r, diag, [(0, n, 1.0)]) == pytest.approx(4.0 / (1.0 + 1.0 / n))
    rng = np.random.default_rng(2)
    base = np.linspace(1.0, 2.0, 30)
    ys = [base + rng.normal(scale=0.1) + rng.normal(scale=0.001, size=30) for _ in range(6)]
    v, levels = level_split(ys, [slice(0, 30)], window=1, floor_fraction=0.0)
    (a, b, var), = levels
    assert (a, b) == (0, 30) and 0.002 < var < 0.08  # 2 x 0.1^2, from 6 draws
    assert float(np.max(v)) < 1e-4 < var  # the rest is the small per-bin noise
    np.testing.assert_allclose(v + var, realisation_variance(ys, [slice(0, 30)], 1, 0.0), rtol=0.3)


def test_pair_differences_of_n_realisations() -> None:
    ys = [np.full(3, float(i)) for i in range(4)]
    d = pair_differences(ys)
    assert len(d) == 6 and sorted(float(x[0]) for x in d) == [-3.0, -2.0, -2.0, -1.0, -1.0, -1.0]


# ---------------------------------------------------------------- the seed bootstrap
def test_deviations_carry_one_realisations_variance_and_its_correlation() -> None:
    rng = np.random.default_rng(5)
    n = 30
    # each bed shifts the whole curve (correlated) plus a little bin noise; true single-run variance 1 + 0.01
    ys = [np.full(n, rng.normal()) + 0.1 * rng.normal(size=n) for _ in range(2000)]
    devs = deviations(ys)
    assert len(devs) == 2000
    np.testing.assert_allclose(np.var(np.vstack(devs), axis=0), 1.01, rtol=0.1)
    c = np.corrcoef(np.vstack(devs)[:, 0], np.vstack(devs)[:, -1])[0, 1]
    assert c > 0.9  # first and last bin move together, as the beds made them
    two = deviations(ys[:2])
    np.testing.assert_allclose(two[0], (ys[0] - ys[1]) / np.sqrt(2.0))  # sqrt(2/1) x half the difference
    with pytest.raises(ValueError):
        deviations(ys[:1])


def test_seed_bootstrap_sees_a_correlated_realisation_error_that_bin_variances_hide() -> None:
    """Model y = p * g on n bins; the realisations differ by a whole-curve offset (a denser bed). The
    per-bin variance makes the curvature interval shrink as 1/sqrt(n); refitting on each difference
    of two realisations moves p by the offset / g, whatever n is."""
    n = 200
    g = np.linspace(1.0, 2.0, n)
    offsets = np.array([0.0, 0.3, -0.2, 0.1])
    ys = [1.0 * g + c for c in offsets]  # the model at p = 1 on four beds
    meas = 1.0 * g
    var = np.full(n, 2.0 * np.var(offsets, ddof=1))

    def fit(shift: np.ndarray) -> np.ndarray:
        def chi2(u: np.ndarray) -> float:
            return float(np.sum((u[0] * g + shift - meas) ** 2 / var))
        return fit_bounded(chi2, [(0.0, 2.0)], [1.0])[0]

    draws = [fit(s * d) for d in pair_differences(ys) for s in (1.0, -1.0)]
    sig = seed_sigma(draws, np.array([1.0]))
    assert sig is not None
    curvature_sigma = float(np.sqrt(1.0 / np.sum(g**2 / var)))
    assert sig[0] > 5.0 * curvature_sigma
    rms_shift = np.sqrt(np.mean([(d @ g / (g @ g)) ** 2 for d in pair_differences(ys)]))
    assert sig[0] == pytest.approx(rms_shift, rel=0.02)
    assert seed_sigma([], np.array([1.0])) is None


def test_t_factor_for_few_seeds() -> None:
    assert t_factor(2) == pytest.approx(1.8373, abs=1e-3)
    assert t_factor(4) == pytest.approx(1.1968, abs=1e-3)
    assert t_factor(1000) == pytest.approx(1.0, abs=2e-3)


# ---------------------------------------------------------------- the surrogate's own error
def test_leave_one_out_of_an_exact_quadratic_is_zero_and_sees_a_noisy_level() -> None:
    xs = np.array([0.0, 0.3, 0.6, 1.0])
    dys = np.vstack([2.0 * x**2 - x + np.zeros(5) for x in xs])
    assert all(np.allclose(r, 0.0, atol=1e-10) for r in loo_residuals(xs, dys))
    noisy = dys.copy()
    noisy[1] += 0.1
    res = loo_residuals(xs, noisy)
    assert len(res) == 2 and np.allclose(np.abs(res[0]), 0.1, rtol=0.5)  # the level left out is predicted by the others
    v, n = loo_variance([(xs, noisy)], 5, [slice(0, 5)])
    assert n == 2 and np.all(v > 0)
    assert loo_residuals(xs[:2], dys[:2]) == [] and loo_variance([(xs[:2], dys[:2])], 5, [slice(0, 5)])[1] == 0


# ---------------------------------------------------------------- replicate runs
def test_replicate_roles_and_their_bed_seeds() -> None:
    assert [replicate_role(k) for k in (1, 2, 3)] == ["replicate", "replicate-2", "replicate-3"]
    assert [replicate_index(r) for r in ("replicate", "replicate-3", "reference", "design:crust")] == [1, 3, 0, 0]
    assert is_replicate("replicate-2") and not is_replicate("baseline-confirm")
    m = load_measured(MEASURED / "triax_plain.toml")
    base = read_study_dict(MEASURED / "base_triaxial.toml")
    lp = LoopRun(m, base, None, [], lambda msg: None, 1, True, replicates=3)  # type: ignore[arg-type]
    ref = lp.reference_params()
    reqs, _ = lp.batch1_requests(ref)
    roles = [r for _, r in reqs]
    assert roles.count("replicate") == 1 and "replicate-2" in roles and "replicate-3" in roles
    seed = int(lp.study_for(ref, "reference")["bed"]["seed"])
    assert [int(lp.study_for(ref, replicate_role(k))["bed"]["seed"]) for k in (1, 2, 3)] == [seed + 1, seed + 2, seed + 3]
    off = LoopRun(m, base, None, [], lambda msg: None, 1, False, replicates=3)  # type: ignore[arg-type]
    assert not any(is_replicate(r) for _, r in off.batch1_requests(ref)[0])


def test_a_measurements_own_apparatus_parameter_reads_as_its_off_value() -> None:
    """In a joint loop an apparatus effect is ``<effect>@<measurement>``; a run without it reads the
    effect's off value (it raised 'unknown effect' before, once such an effect was added)."""
    from regomech.calibration.surrogate import param_value

    assert param_value({}, "drawbar_pull_offset@yawed:offset_N", {}) == 0.0
    assert param_value({"drawbar_pull_offset@yawed:offset_N": 1.5}, "drawbar_pull_offset@yawed:offset_N", {}) == 1.5
