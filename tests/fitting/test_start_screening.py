"""The radial least squares' screened starts (``nlls.solve_starts``): the start of least cost is solved first,
the others only when that solve does not converge; the fit is the one every start would have given."""

import numpy as np
import pytest

from bayescal import fit, model
from bayescal.fitting import nlls, ols
from bayescal.fitting.sensor import best_solve
from bayescal.sim.sensor import simulate

GRID = [(sensor, coverage, options, noise, n, seed)
        for sensor in ("accel", "mag")
        for coverage, options in (("full", {}), ("cap", {"cap_deg": 45}), ("cap", {"cap_deg": 90}), ("band", {}))
        for noise, n, seed in ((0.003, 60, 1), (0.02, 300, 2), (0.06, 800, 3))
        if (sensor, coverage) != ("accel", "band")]  # a level accelerometer shows no ellipsoid: refused


def _every_start(r, gauge):
    """The policy before screening: every closed-form start solved, the best kept."""
    norm = nlls.Normaliser.of(r, 1.0)
    return best_solve([nlls.solve(r, 1.0, gauge, t, start=name, norm=norm)
                       for name, t in ols.closed_form_starts(r, 1.0, gauge)])


@pytest.mark.parametrize("sensor,coverage,options,noise,n,seed", GRID)
def test_screening_keeps_the_solve_every_start_gives(sensor, coverage, options, noise, n, seed):
    r = simulate(sensor, n=n, noise=noise, coverage=coverage, seed=seed, noise_in="raw", **options).readings
    cal = fit(r, sensor=sensor, residual="radial")
    starts = cal.quality["starts"]
    assert starts and set(starts) <= {"paper", "algebraic", "sphere"}  # one that cannot be computed is left out
    first = min(starts, key=lambda k: starts[k]["start_cost"])
    assert starts[first]["solved"]
    if starts[first]["converged"]:  # the others are screened out, and say so
        assert [k for k, v in starts.items() if v["solved"]] == [first]
        assert all(v["converged"] is None and v["cost"] is None for k, v in starts.items() if k != first)
    else:  # it did not converge: every start is solved, as before
        assert all(v["solved"] and v["converged"] is not None for v in starts.values())
    best = _every_start(np.asarray(r, dtype=float), cal.model)
    assert cal.converged == best.converged
    if best.converged:  # the same minimum (a run-off one ends wherever its last step took it, either way)
        np.testing.assert_allclose(cal.theta, best.theta, rtol=1e-8, atol=1e-10 * np.max(np.abs(best.theta)))


def test_start_costs_are_each_sessions_own_in_a_batch():
    rs = [simulate("accel", n=300, seed=k, noise=0.01, coverage=c).readings
          for k, c in enumerate(["full", "cap", "band"] * 3)]
    for gauge in model.GAUGES:
        readings, thetas, alone = [], [], []
        for r in rs:
            norm = nlls.Normaliser.of(r, 1.0)
            th = np.stack([norm.to_normalised(t, gauge) for _, t in ols.closed_form_starts(r, 1.0, gauge)])
            alone.append(nlls.start_costs(norm.readings(r)[None], th[None], gauge)[0])
            readings.append(norm.readings(r))
            thetas.append(th)
            e = model.residuals(th[0], norm.readings(r), 1.0, gauge, np)
            assert alone[-1][0] == pytest.approx(float(e @ e), rel=1e-12)  # Σe² at the start
        assert np.array_equal(nlls.start_costs(np.stack(readings), np.stack(thetas), gauge), np.stack(alone))


def test_a_start_that_is_not_finite_costs_inf_and_comes_last():
    r = simulate("accel", n=100, seed=0).readings
    norm = nlls.Normaliser.of(r, 1.0)
    th = np.stack([norm.to_normalised(t, "triangular") for _, t in ols.closed_form_starts(r, 1.0, "triangular")])
    th[0, 3] = 0.0  # a zero scale: A has 1/0
    costs = nlls.start_costs(norm.readings(r)[None], th[None], "triangular")[0]
    assert costs[0] == np.inf and np.all(np.isfinite(costs[1:]))
    assert nlls.screened(costs)[-1] == 0


MAP_GRID = [("accel", "full", {}, 0.01, 500), ("accel", "cap", {"cap_deg": 60}, 0.01, 300),
            ("mag", "band", {}, 0.02, 800), ("mag", "cap", {"cap_deg": 45}, 0.06, 60), ("mag", "full", {}, 0.003, 20000)]


@pytest.mark.parametrize("sensor,coverage,options,noise,n", MAP_GRID)
def test_the_default_fit_screens_its_starts_and_keeps_the_mode_every_start_gives(monkeypatch, sensor, coverage,
                                                                                options, noise, n):
    from bayescal.fitting import pointfit

    r = simulate(sensor, n=n, noise=noise, coverage=coverage, seed=5, noise_in="raw", **options).readings
    screened = fit(r, sensor=sensor)
    starts = screened.quality["starts"]
    solved = [k for k, v in starts.items() if v.get("solved", True)]
    if len(solved) == 1:  # the others screened out: each says so, with its cost at the start
        assert all(v["solved"] is False and v["converged"] is None and v["start_cost"] is not None
                   for k, v in starts.items() if k not in solved)
    every = pointfit._solved_starts
    monkeypatch.setattr(pointfit, "_solved_starts", lambda prob, prior_arr, screen=True: every(prob, prior_arr, False))
    alone = fit(r, sensor=sensor)
    assert all(v.get("solved", True) for v in alone.quality["starts"].values())
    assert screened.converged == alone.converged
    if alone.converged:
        # the same mode, within Newton's own tolerance (gᵀH⁻¹g < 1e-6: 1e-3 standard errors), and its covariance
        sd = np.sqrt(np.diag(alone.cov))
        assert np.all(np.abs(screened.theta - alone.theta) <= 1e-3 * sd)
        np.testing.assert_allclose(np.sqrt(np.diag(screened.cov)), sd, rtol=1e-3)
    if coverage == "full":
        assert solved and len(solved) == 1  # a well-covered session: one start solved


def test_the_screening_order_is_numpys_stable_argsort():
    """``nlls.screened`` sorts a few start costs in Python: the order numpy's stable argsort gives, ties in the order
    given, infinities in place and NaN last, on 5 000 drawn lists."""
    rng = np.random.default_rng(4)
    values = [0.0, 1.0, 2.5, 2.5, np.inf, -np.inf, np.nan, 1e-300]
    for _ in range(5000):
        costs = list(rng.choice(values, int(rng.integers(0, 6))))
        assert nlls.screened(costs) == np.argsort(np.asarray(costs, dtype=float), kind="stable").tolist(), costs
