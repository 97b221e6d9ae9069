"""Above 16 384 rows the starts race on a subsample, Newton on every row starts from its mode; above 4 096 the
PSIS check runs on a subsample weighted to stand for the whole."""

import numpy as np

import bayescal
from bayescal.fitting import geometric, pointfit
from bayescal.posterior import priors, problem
from bayescal.sim.sensor import simulate
from bayescal.vocabulary import DEFAULT_MODEL


def test_subsampled_starts_and_psis_find_the_same_mode(monkeypatch):
    s = simulate("accel", n=20000, noise=0.01, seed=12, noise_in="raw")
    fast = bayescal.fit(s.readings, sensor="accel")
    assert fast.quality["laplace_check"]["rows"] == pointfit.PSIS_ROWS < fast.n
    assert fast.quality["laplace_check"]["weighted"] is True
    assert f"(on {pointfit.PSIS_ROWS} evenly spaced readings standing for all {fast.n})" in fast.summary()
    monkeypatch.setattr(pointfit, "START_ROWS", 10 ** 9)  # every start solved on every row
    monkeypatch.setattr(pointfit, "PSIS_ROWS", 10 ** 9)
    full = bayescal.fit(s.readings, sensor="accel")
    assert full.quality["laplace_check"]["rows"] == full.n and full.quality["laplace_check"]["weighted"] is False
    se = np.asarray(full.uncertainty["offset"])
    assert np.max(np.abs(np.asarray(fast.offset) - full.offset) / se) < 1e-4  # the same mode, to 1e-4 sd
    np.testing.assert_allclose(fast.uncertainty["scale"], full.uncertainty["scale"], rtol=1e-4)
    assert fast.quality["verdict"] == full.quality["verdict"] == "good"


def _mode(sensor, n, seed, **sim):
    s = simulate(sensor, n=n, noise=0.01, seed=seed, noise_in="raw", **sim)
    pr = priors.resolve(priors.prior_for(sensor, None), s.readings, s.field)
    gauge = DEFAULT_MODEL[sensor]
    prob = problem.Problem.build(s.readings, s.field, gauge, pr, "gaussian")
    prior_arr = geometric.prior_arrays(priors.params(pr, gauge))
    phi = pointfit._mode(prob, prior_arr, pr, screen=True)[0]  # fit's mode (under partial coverage not the sphere start's)
    return prob, phi, pointfit.checked_laplace(prob, phi)


def test_psis_runs_on_a_weighted_subsample_unless_a_check_applied():
    """Above PSIS_ROWS readings k̂ is that of a subsample whose likelihood is weighted to stand for the whole
    (near the full check's on a near-Gaussian posterior); with a real-data check applied, every reading."""
    prob, phi, cov = _mode("mag", 20000, 5)
    k_all = pointfit.laplace_pareto_k(prob, phi, cov, 0)
    k_sub = pointfit.subsample_pareto_k(prob, phi, pointfit.PSIS_ROWS)
    assert pointfit.laplace_check(prob, phi, cov, 0, applied=False) == (k_sub, pointfit.PSIS_ROWS)
    assert pointfit.laplace_check(prob, phi, cov, 0, applied=True) == (k_all, prob.n)
    assert k_all < pointfit.PARETO_K_MAX and abs(k_sub - k_all) < 0.05


def test_a_cap_the_unweighted_subsample_passed_fails_as_the_whole_does():
    """A 45° cap of 20 000 magnetometer readings: the full check fails (k̂ 1.09), and so does the weighted
    subsample; 4 096 readings at their own weight (the rule before) passed it (0.65): their posterior is wider,
    and under partial coverage a wider posterior is nearer a Gaussian."""
    prob, phi, cov = _mode("mag", 20000, 100, coverage="cap", cap_deg=45)
    k_all = pointfit.laplace_pareto_k(prob, phi, cov, 0)
    k, rows = pointfit.laplace_check(prob, phi, cov, 0, applied=False)
    assert rows == pointfit.PSIS_ROWS < prob.n
    assert k_all > pointfit.PARETO_K_MAX and k > pointfit.PARETO_K_MAX
    assert pointfit.subsample_pareto_k(prob, phi, pointfit.PSIS_ROWS, weighted=False) <= pointfit.PARETO_K_MAX


def test_chord_reaches_the_mode_where_the_value_stops_falling(monkeypatch):
    """A 90° cap of 5·10⁴ readings: near the mode the sum of 5·10⁴ log densities rounds by more than a chord step
    lowers it, so the steps are judged by the decrement there; Newton on every row then confirms the mode with the
    one Hessian its Laplace covariance needs (judged by the value alone, it took two more Newton steps)."""
    from bayescal.posterior import likelihood

    likelihood.compiled("vgh")
    real = likelihood.compiled._funcs["vgh"]
    rows = []
    monkeypatch.setitem(likelihood.compiled._funcs, "vgh", lambda phi, a, settings: rows.append(a["r"].shape[0])
                        or real(phi, a, settings))
    prob, phi, cov = _mode("accel", 50000, 5, coverage="cap", cap_deg=90)
    assert cov is not None  # a mode: the gradient vanishes there and the Hessian is positive definite
    assert rows.count(prob.args["r"].shape[0]) == 1


def test_figures_computed_beside_the_fit_are_the_ones_computed_after_it(monkeypatch):
    """From OVERLAP_ROWS readings the estimate's figures (quality report, MotionCal's) run on a worker thread while
    the fit finishes its covariance, checks and PSIS, and the sample noise there from the fit's start: the same
    calibration file, to the bit, and both did run on the worker."""
    import json
    import threading

    from bayescal.fitting import sensor
    from bayescal.fitting import verdict as _verdict

    r = simulate("mag", n=600, noise=0.01, seed=21).readings
    r = r[r[:, 2] > np.median(r[:, 2])]  # a cap: the prior holds directions, the checks have work
    monkeypatch.setattr(sensor, "OVERLAP_ROWS", 10**9)
    inline = json.dumps(bayescal.fit(r, sensor="mag").to_json(), default=str)
    where, real = [], sensor.estimate_figures

    def recorded(*args):
        where.append(threading.current_thread().name)
        return real(*args)

    noise_where, real_noise = [], _verdict.sample_noise

    def noise_recorded(rows):
        noise_where.append(threading.current_thread().name)
        return real_noise(rows)

    monkeypatch.setattr(sensor, "OVERLAP_ROWS", 100)
    monkeypatch.setattr(sensor, "estimate_figures", recorded)
    monkeypatch.setattr(_verdict, "sample_noise", noise_recorded)
    beside = json.dumps(bayescal.fit(r, sensor="mag").to_json(), default=str)
    assert len(where) == 1 and where[0].startswith("bayescal-figures")
    assert len(noise_where) == 1 and noise_where[0].startswith("bayescal-figures")  # once: not again in add_verdict
    assert beside == inline
