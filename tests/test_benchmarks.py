"""The benchmark code runs (tiny grid), the CRLB is right, and the faster solver gives the same answers."""

import sys
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bayescal import model  # noqa: E402
from bayescal.fitting import nlls, ols
from bayescal.sim import sensor as simulate
from benchmarks import accuracy, crlb, peers, run, speed  # noqa: E402
from benchmarks.common import Config, kbar_of, phi, session  # noqa: E402


def _accuracy_asserts(results):
    cells = results["accuracy"]["cells"]
    full = cells["misaligned|full|0.01|60"]["estimators"]
    # least squares never fails on full coverage and is near the bound; the paper's diagonal OLS is not
    assert full["ls"]["failure_rate"] == 0
    assert 0.3 < full["ls"]["efficiency"] < 3
    assert full["paper"]["efficiency"] < 0.2 * full["ls"]["efficiency"]
    # on a cap, any least-squares failure is flagged, never silent
    cap = cells["misaligned|cap|0.01|60"]["estimators"]["ls"]
    assert cap["silent_failure_rate"] == 0
    mag = cells["soft_iron|full|0.01|60"]["estimators"]["ls"]
    assert mag["heading_rms_deg"] < 2.0


def _solver_asserts(points, bat):
    """The faster solver lands where scipy's LM does; the batched solve is the loop's."""
    assert all(np.isfinite(r["speedup"]) and r["scipy_lm_maxrel"] < 1e-6 for r in points)
    assert bat["converged"] == bat["sensors"]
    assert bat["max_rel_batch_vs_loop"] < 1e-8


def test_tiny_grid_accuracy_sections_and_the_solver_speed_points(tmp_path):
    """The report's first three sections on the tiny grid, and the speed section's two parts that check answers
    (the faster solver against scipy's LM, the batched solve against the loop); the whole section, its timed
    commands included, is the slow test below."""
    config = Config.tiny(tmp_path, peers=False)
    results = run.run(config, sections=("accuracy", "crlb", "coverage"))
    text = (tmp_path / "RESULTS.md").read_text()
    for heading in ("## 1. Accuracy", "## 2. The Cramér–Rao bound", "## 3. Credible", "CPUs"):
        assert heading in text
    assert (tmp_path / "accuracy_efficiency.png").stat().st_size > 1000
    _accuracy_asserts(results)
    _solver_asserts(speed.point_fits(config), speed.batch(config))


@pytest.mark.slow
def test_tiny_grid_runs_every_section_and_writes_the_report(tmp_path):
    config = Config.tiny(tmp_path, peers=False)
    results = run.run(config)
    text = (tmp_path / "RESULTS.md").read_text()
    for heading in ("## 1. Accuracy", "## 2. The Cramér–Rao bound", "## 3. Credible", "## 4. Speed", "CPUs"):
        assert heading in text
    assert (tmp_path / "accuracy_efficiency.png").stat().st_size > 1000
    assert (tmp_path / "speed.png").stat().st_size > 1000
    assert (tmp_path / "results.json").exists()
    _accuracy_asserts(results)

    sp = results["speed"]
    _solver_asserts(sp["points"], sp["batch"])
    assert sp["end_to_end"]["rc"] == 0 and sp["end_to_end"]["warm_s"] > 0


def test_heading_error_is_zero_for_the_truth_and_grows_with_a_wrong_offset():
    s = session("soft_iron", "full", 0.01, 50, 0)
    t = s.truth
    assert accuracy.heading_rms_deg(t["offset"], t["matrix"], t) < 1e-9
    # a rotated A (another gauge of the same AᵀA) is not an error
    q = simulate.rotation_zyx(0.3, 0.2, -0.1)
    assert accuracy.heading_rms_deg(t["offset"], q @ t["matrix"], t) < 1e-9
    shifted = t["offset"] + 0.05 * kbar_of(t) * np.array([1.0, 0, 0])
    assert accuracy.heading_rms_deg(shifted, t["matrix"], t) > 1.0


def test_phi_is_gauge_invariant():
    s = session("misaligned", "full", 0.01, 50, 1)
    b, a = s.truth["offset"], s.truth["matrix"]
    q = simulate.rotation_zyx(1.0, -0.4, 0.7)
    k = kbar_of(s.truth)
    np.testing.assert_allclose(phi(b, q @ a, k), phi(b, a, k), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(phi(b, a, k)[6:], s.truth["theta"][6:], rtol=1e-10)


def test_crlb_matches_finite_difference_fisher_information():
    s = session("misaligned", "cap", 0.01, 15, 2)
    theta = model.theta_from(s.truth["offset"], s.truth["matrix"], "triangular")
    sigma = 0.01 * kbar_of(s.truth)
    fast = crlb.information(theta, s.directions, 1.0, sigma)
    slow = crlb.dense_information_fd(theta, s.directions, 1.0, sigma)
    # compare in the dimensionless coordinates, where every entry is of similar size
    d = crlb.phi_scaling(kbar_of(s.truth))
    fast, slow = fast * np.outer(d, d), slow * np.outer(d, d)
    assert np.max(np.abs(fast - slow)) < 1e-6 * np.max(np.abs(slow))
    np.testing.assert_allclose(np.diag(fast), np.diag(slow), rtol=1e-6)


def test_crlb_matches_least_squares_covariance_on_full_coverage():
    """200 noise draws of one session (n = 200, 1 % noise): the sampling sd of each variance ratio is
    about 10 %, so 20 % is a two-sigma band; fixed seeds make the outcome deterministic."""
    chk = crlb.empirical_check(Config.quick(crlb_seeds=200, crlb_n=200))
    assert chk["converged"] == 200
    ratio = np.array(chk["emp_var"]) / np.array(chk["crlb_var"])
    assert np.all((ratio > 0.8) & (ratio < 1.2)), ratio
    assert 0.8 < chk["trace_emp"] / chk["trace_crlb"] < 1.2
    assert chk["trace_crlb"] / chk["mse"] > 0.9  # least squares is efficient here


def test_crlb_is_infinite_where_the_data_cannot_tell():
    # directions on a plane: the offset along the normal is not determined
    u = simulate.directions(40, "full", np.random.default_rng(0))
    u[:, 2] = 0
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    truth = simulate.random_truth("accel", np.random.default_rng(1))
    bound = crlb.crlb_phi(truth, u, 1.0, 0.01)
    assert not np.isfinite(bound[2, 2])


def test_closed_form_jacobian_matches_autodiff_for_every_gauge():
    rng = np.random.default_rng(3)
    r = jnp.asarray(rng.normal(size=(30, 3)))
    mask = jnp.asarray(rng.uniform(size=30))
    for gauge, theta in (("triangular", [0.1, -0.2, 0.05, 1.1, 0.9, 1.05, 0.02, -0.03, 0.01]),
                         ("symmetric", [0.1, -0.2, 0.05, 1.1, 0.02, -0.01, 0.9, 0.03, 1.05]),
                         ("diagonal", [0.1, -0.2, 0.05, 1.1, 0.9, 1.05])):
        th = jnp.asarray(theta)
        plain = lambda t, x, m: model.residuals(t, x, 1.0, gauge) * m  # noqa: E731
        fast = lambda t, x, m: nlls.masked_residuals(gauge, t, x, m)  # noqa: E731
        for argnum in (0, 1, 2):
            for jac in (jax.jacfwd, jax.jacrev):
                np.testing.assert_allclose(jac(fast, argnum)(th, r, mask), jac(plain, argnum)(th, r, mask),
                                           rtol=1e-12, atol=1e-13)


@partial(jax.jit, static_argnames=("gauge",))
def _reference_solve(theta0, r, mask, gauge):
    """optimistix's LM as it comes (QR, autodiff Jacobian) at the tolerances nlls used before the speed work."""
    import optimistix as optx

    fn = lambda t, args: model.residuals(t, args[0], 1.0, gauge) * args[1]  # noqa: E731
    sol = optx.least_squares(fn, optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12), theta0, args=(r, mask),
                             max_steps=nlls.MAX_STEPS, throw=False)
    return sol.value, sol.result == optx.RESULTS.successful


@pytest.mark.parametrize("sensor,coverage,gauge", [("accel", "full", "triangular"), ("mag", "full", "symmetric"),
                                                   ("mag", "band", "symmetric"), ("accel", "full", "diagonal")])
def test_faster_solver_gives_the_previous_answers(sensor, coverage, gauge):
    s = simulate.simulate(sensor, n=400, noise=0.01, coverage=coverage, seed=4, noise_in="raw")
    norm = nlls.Normaliser.of(s.readings, 1.0)
    r = jnp.asarray(norm.readings(s.readings))
    b, a = ols.algebraic_fit(s.readings)
    th0 = jnp.asarray(norm.to_normalised(model.theta_from(b, a, gauge), gauge))
    new, ok, _, _ = nlls.solve_normalised(th0, r, jnp.ones(len(r)), gauge)
    old, ok_old = _reference_solve(th0, r, jnp.ones(len(r)), gauge)
    assert bool(ok) == bool(ok_old) == (coverage == "full")  # band: both run off, along the same path
    np.testing.assert_allclose(np.asarray(new), np.asarray(old), rtol=1e-8, atol=1e-10)


def test_scipy_side_uses_a_correct_analytic_jacobian():
    r, th0, _ = speed.problem(50)
    th = th0 + 0.01
    _, jac = speed.residual_and_jacobian_np(th, r)
    auto = jax.jacfwd(lambda t: model.residuals(t, jnp.asarray(r), 1.0, "triangular"))(jnp.asarray(th))
    np.testing.assert_allclose(jac, np.asarray(auto), rtol=1e-10, atol=1e-12)


@pytest.mark.skipif(not peers.python_path().exists(), reason="benchmarks/.peers-venv not made (make bench makes it)")
def test_peers_run_in_their_own_venv_and_map_to_the_sphere():
    if not peers.available():
        pytest.skip("peers venv present but mag_cal / ctef do not import")
    sessions = [simulate.simulate("mag", n=n, noise=0.005, seed=i, noise_in="raw") for i, n in enumerate((300, 80))]
    out = peers.fit([s.readings for s in sessions], [["mag_cal"], ["mag_cal", "ctef"]])
    for s, res in zip(sessions, out):
        for peer, r in res.items():
            assert "error" not in r, r
            c = model.apply(s.readings, r["offset"], r["matrix"])
            assert abs(np.mean(np.linalg.norm(c, axis=1)) - 1) < 0.01
            assert np.max(np.abs(r["offset"] - s.truth["offset"])) < 0.05 * kbar_of(s.truth)


def test_psis_subsample_summary_counts_agreement_and_the_old_rules_misses():
    from benchmarks.psis_subsample import summary

    sessions = [  # k̂ per draw seed; above 16 384 readings the unweighted subsamples too
        {"all": [0.9, 0.8, 0.6], "4096w": [0.95, 0.5, 0.65], "4096": [0.5], "16384": [0.75]},
        {"all": [0.2, 0.3, 0.1], "4096w": [0.2, 0.31, 0.1]},
    ]
    s = summary(sessions)
    assert s["full check fails (seed 0)"] == 1 and s["full check fails above 16 384 readings"] == 1
    assert s["of those, passed by 4 096 at their own weight"] == 1
    assert s["of those, passed by 16 384 at their own weight"] == 0 and s["of those, passed by 4 096 weighted"] == 0
    assert s["4096 weighted vs full, same seed"] == (5, 6)  # one pair apart: session 1 at seed 1 (0.5 vs 0.8)
    assert s["full vs full, another seed (agree, pairs)"] == (4, 6)
    assert abs(s["median |dk| full, seed 0 vs seed 1"] - 0.1) < 1e-12
