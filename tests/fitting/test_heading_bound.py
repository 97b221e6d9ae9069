"""The heading bound: 95 % level-compass heading error caused by a calibration's own parameter uncertainty."""

import numpy as np
import pytest

import bayescal
from bayescal.fitting.heading_bound import heading_error_deg, heading_error_from_draws, heading_errors_of_draws
from bayescal.sim.sensor import random_truth, simulate

DIP = 60.0
PSI = 2 * np.pi * np.arange(72) / 72


def level_field(dip_deg=DIP, psi=PSI):
    """Body-frame field (x forward, y right, z down) of a level board at headings ``psi``."""
    i = np.deg2rad(dip_deg)
    return np.column_stack([np.cos(i) * np.cos(psi), -np.cos(i) * np.sin(psi), np.sin(i) * np.ones_like(psi)])


def wrap(deg):
    return np.mod(deg + 180.0, 360.0) - 180.0


@pytest.fixture(scope="module")
def truth():
    return random_truth("mag", np.random.default_rng(4), model="symmetric")


@pytest.fixture(scope="module")
def one_fit(truth):
    return bayescal.fit(simulate("mag", n=500, noise=0.01, coverage="full", seed=11, truth=truth).readings, sensor="mag")


@pytest.mark.slow
def test_bound_matches_spread_of_headings_over_noise_draws(truth):
    # Fit 150 noise draws of one magnetometer; compare each fit's headings with the TRUE ones (the true
    # raw reading at heading ψ is b + A⁻¹ h(ψ), whose true heading is ψ). The simulated bound is
    # 1.96 × the rms heading error at the worst heading (rms about 0, so any bias counts); the 95th
    # percentile of |error| at the worst heading is checked too. Measured: 0.98 and 0.95 (rms, p95).
    # With 60 draws the worst-heading estimate is biased up by the max over 72 noisy headings (ratios ≈ 0.75–0.85).
    raw_true = truth["offset"] + level_field() @ np.linalg.inv(truth["matrix"]).T
    errors, bounds = [], []
    for s in range(150):
        cal = bayescal.fit(simulate("mag", n=500, noise=0.01, coverage="full", seed=4000 + s, truth=truth).readings,
                           sensor="mag")
        c = cal.apply(raw_true)
        errors.append(wrap(np.rad2deg(np.arctan2(-c[:, 1], c[:, 0]) - PSI)))
        bounds.append(heading_error_deg(cal.theta, cal.cov, cal.model, field=1.0, dip_deg=DIP))
    errors = np.array(errors)
    typical = np.median(bounds)
    rms_bound = 1.96 * np.max(np.sqrt(np.mean(errors**2, axis=0)))
    p95_bound = np.max(np.percentile(np.abs(errors), 95, axis=0))
    assert 0.7 <= typical / rms_bound <= 1.3, (typical, rms_bound)
    assert 0.7 <= typical / p95_bound <= 1.3, (typical, p95_bound)
    # the bound of each fit is stable: the fits are of the same sensor with the same noise
    assert np.max(bounds) / np.min(bounds) < 1.6


def test_inf_and_zero_covariance(one_fit):
    theta, p = one_fit.theta, one_fit.theta.size
    assert heading_error_deg(theta, np.full((p, p), np.inf), "symmetric") == np.inf
    undetermined = one_fit.cov.copy()
    undetermined[2, :] = undetermined[:, 2] = np.inf  # b_z moves the level heading under soft iron
    assert heading_error_deg(theta, undetermined, "symmetric") == np.inf
    assert heading_error_deg(theta, np.zeros((p, p)), "symmetric") == 0.0
    assert 0 < heading_error_deg(theta, one_fit.cov, "symmetric") < np.inf


def test_diagonal_gauge_ignores_parameters_a_level_heading_does_not_see():
    theta = np.array([10.0, -20.0, 5.0, 330.0, 340.0, 320.0])  # b, k
    cov = np.diag([1.0, 1.0, 1.0, 4.0, 4.0, 4.0])
    z_free = cov.copy()
    z_free[[2, 5], [2, 5]] = np.inf  # b_z, k_z: c_z does not enter a level heading
    assert heading_error_deg(theta, z_free, "diagonal") == pytest.approx(heading_error_deg(theta, cov, "diagonal"))
    x_free = cov.copy()
    x_free[0, 0] = np.inf
    assert heading_error_deg(theta, x_free, "diagonal") == np.inf


def test_full_session_bound_below_one_degree():
    s = simulate("mag", n=2000, noise=0.01, coverage="full", seed=3)
    cal = bayescal.fit(s.readings, sensor="mag")
    bound = heading_error_deg(cal.theta, cal.cov, cal.model)
    assert 0 < bound < 1.0


def test_from_draws_agrees_with_delta_method_for_gaussian_draws(one_fit):
    rng = np.random.default_rng(5)
    draws = rng.multivariate_normal(one_fit.theta, one_fit.cov, size=4000)
    linear = heading_error_deg(one_fit.theta, one_fit.cov, one_fit.model)
    sampled = heading_error_from_draws(draws, one_fit.theta, one_fit.model)
    assert sampled == pytest.approx(linear, rel=0.15)
    bad = draws.copy()
    bad[0, 0] = np.nan
    assert heading_error_from_draws(bad, one_fit.theta, one_fit.model) == np.inf


def test_convention_matches_the_package_heading(truth):
    # the fitted calibration taken as the truth reproduces ψ exactly, and the field h(ψ) used here has the
    # heading ψ under bayescal.pair.align.heading for a level board (specific force up = −z in x-fwd/y-right/z-down)
    from bayescal.pair.align import heading

    psi_deg, err = heading_errors_of_draws(truth["theta"][None, :], truth["theta"], "symmetric")
    np.testing.assert_allclose(psi_deg, np.rad2deg(PSI))
    np.testing.assert_allclose(err, 0.0, atol=1e-9)
    up = np.tile([0.0, 0.0, -1.0], (72, 1))
    np.testing.assert_allclose(wrap(heading(up, level_field()) - np.rad2deg(PSI)), 0.0, atol=1e-9)


def test_triangular_gauge_and_options(truth):
    s = simulate("mag", n=1000, noise=0.01, coverage="full", seed=8, truth=truth)
    cal = bayescal.fit(s.readings, sensor="mag", model="triangular")
    b = heading_error_deg(cal.theta, cal.cov, "triangular")
    assert 0 < b < 1.0
    # the field unit does not matter once theta is in it; a steeper dip leaves less horizontal field
    cal10 = bayescal.fit(s.readings, sensor="mag", model="triangular", field=10.0)
    assert heading_error_deg(cal10.theta, cal10.cov, "triangular", field=10.0) == pytest.approx(b, rel=1e-3)
    assert heading_error_deg(cal.theta, cal.cov, "triangular", dip_deg=75.0) > b


def test_bad_inputs(one_fit):
    theta, cov = one_fit.theta, one_fit.cov
    with pytest.raises(ValueError):
        heading_error_deg(theta[:6], cov, "symmetric")
    with pytest.raises(ValueError):
        heading_error_deg(theta, cov[:6, :6], "symmetric")
    with pytest.raises(ValueError):
        heading_error_deg(theta, cov, "symmetric", dip_deg=90.0)
    with pytest.raises(ValueError):
        heading_error_deg(theta, cov, "symmetric", headings=0)
    with pytest.raises(ValueError):
        heading_error_deg(theta, cov, "nonsense")


def test_compiles_once_per_gauge_and_shape(one_fit):
    from bayescal import runtime
    from bayescal.fitting.heading_bound import _kernels

    runtime.disable_compilation_cache()  # the jitted kernel itself, not a stored program (the next test turns it on)
    jac = _kernels()["jacobian"]
    jac = getattr(jac, "__wrapped__", jac)  # traced_once's wrapper: the jitted kernel inside
    if not hasattr(jac, "_cache_size"):
        pytest.skip("this jax has no jit cache size")
    heading_error_deg(one_fit.theta, one_fit.cov, "symmetric")
    before = jac._cache_size()
    for k in range(3):
        heading_error_deg(one_fit.theta * (1 + 1e-3 * k), one_fit.cov, "symmetric", field=1.0 + k, dip_deg=50.0 + k)
    assert jac._cache_size() == before
