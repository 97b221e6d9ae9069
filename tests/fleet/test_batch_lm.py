"""The batched Levenberg–Marquardt of the fleet fit (bayescal.fleet.batch_lm) against optimistix's (bayescal.fitting.nlls).

Sessions of every gauge and coverage, one batch each, padded to one length: the
closed-form Jacobian equals nlls's; where optimistix converges batch_lm converges
and, after the polish, lands on the same point to 1e-10 relative; the iteration is
the same (equal step counts on most solves: rounding moves the last accepted
steps); a solve that runs off is reported as not converged at its budget.
"""

from __future__ import annotations

import numpy as np
import pytest

from bayescal import model
from bayescal.fitting import nlls
from bayescal.fitting.ols import closed_form_starts
from bayescal.fleet import batch_lm
from bayescal.sim import sensor as sim

N_PAD = 256
CASES = [(sensor, gauge, coverage, seed)
         for sensor, gauge in (("accel", "triangular"), ("mag", "symmetric"), ("accel", "diagonal"))
         for coverage in ("full", "band", "cap") for seed in (1, 2)]


def _normalised(sensor, gauge, coverage, seed, n=200):
    r = sim.simulate(sensor, n=n, noise=0.01, coverage=coverage, seed=seed, model=gauge).readings
    norm = nlls.Normaliser.of(r, 1.0)
    padded = np.empty((N_PAD, 3))
    padded[:n] = norm.readings(r)
    padded[n:] = padded[0]
    mask = np.zeros(N_PAD)
    mask[:n] = 1.0
    name, theta0 = next(iter(closed_form_starts(r, 1.0, gauge)))
    return norm.to_normalised(theta0, gauge), padded, mask


@pytest.fixture(scope="module")
def problems():
    out = {}
    for sensor, gauge, coverage, seed in CASES:
        out.setdefault(gauge, []).append(_normalised(sensor, gauge, coverage, seed))
    return out


@pytest.mark.parametrize("gauge", model.GAUGES)
def test_the_closed_form_columns_are_nlls_jacobian(gauge, problems):
    theta0, padded, mask = (np.stack(x) for x in zip(*problems[gauge]))
    rng = np.random.default_rng(0)
    theta = theta0 + 0.01 * rng.normal(size=theta0.shape)
    xyz = np.asarray(batch_lm.soa(padded))
    for b in range(len(theta)):
        e, cols = batch_lm.columns(theta[b], xyz[b], gauge)
        e_ref, jac_ref, _ = nlls.residuals_and_jacobian(theta[b], padded[b], gauge)
        np.testing.assert_allclose(np.asarray(e), e_ref, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(np.stack([np.asarray(c) for c in cols], axis=-1), jac_ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("gauge", model.GAUGES)
def test_batched_lm_lands_where_optimistix_does(gauge, problems):
    theta0, padded, mask = (np.stack(x) for x in zip(*problems[gauge]))
    state = batch_lm.run(batch_lm.init(theta0, N_PAD), batch_lm.soa(padded), mask, gauge, nlls.MAX_STEPS)
    done, steps = np.asarray(state.done), np.asarray(state.steps)
    theta, cost = (np.asarray(x) for x in batch_lm.polish(state.y, batch_lm.soa(padded), mask, gauge))
    same_steps = 0
    for b in range(len(theta0)):
        th_ref, ok_ref, steps_ref, cost_ref = (np.asarray(x) for x in
                                               nlls.solve_normalised(theta0[b], padded[b], mask[b], gauge))
        assert bool(done[b]) == bool(ok_ref), (gauge, CASES[b], int(steps[b]), int(steps_ref))
        if ok_ref:
            assert np.max(np.abs(theta[b] - th_ref) / np.maximum(np.abs(th_ref), 1.0)) < 1e-10, (gauge, b)
            assert abs(cost[b] - cost_ref) <= 1e-10 * cost_ref
        else:
            assert steps[b] == nlls.MAX_STEPS
        same_steps += int(steps[b] == steps_ref)
        # at a converged point either solver can reject rounding-level trial steps until its damping has grown
        # (measured: optimistix 18 steps against batch_lm's 8; batch_lm 24 against 10 after the starts' least
        # squares changed at the 1e-12 level), which the equal theta and cost above show changed nothing; the
        # damping grows geometrically, so that is bounded
        assert abs(int(steps[b]) - int(steps_ref)) <= 16, (gauge, b, int(steps[b]), int(steps_ref))
    assert same_steps >= len(theta0) // 2  # the same iteration: most step counts are equal


def test_padding_and_the_batch_do_not_change_a_solve(problems):
    theta0, padded, mask = (np.stack(x) for x in zip(*problems["triangular"]))
    full = batch_lm.run(batch_lm.init(theta0, N_PAD), batch_lm.soa(padded), mask, "triangular", 32)
    one = batch_lm.run(batch_lm.init(theta0[:1], N_PAD), batch_lm.soa(padded[:1]), mask[:1], "triangular", 32)
    assert int(one.steps[0]) == int(full.steps[0]) and bool(one.done[0]) == bool(full.done[0])
    np.testing.assert_allclose(np.asarray(one.y[0]), np.asarray(full.y[0]), rtol=1e-12, atol=1e-14)


def test_a_budget_stops_a_solve_and_continuing_it_is_the_same_solve(problems):
    theta0, padded, mask = (np.stack(x) for x in zip(*problems["triangular"]))
    xyz = batch_lm.soa(padded)
    straight = batch_lm.run(batch_lm.init(theta0, N_PAD), xyz, mask, "triangular", 20)
    part = batch_lm.run(batch_lm.init(theta0, N_PAD), xyz, mask, "triangular", 4)
    assert np.all(np.asarray(part.steps)[~np.asarray(part.done)] == 4)
    resumed = batch_lm.run(part, xyz, mask, "triangular", 20)
    for a, b in zip(resumed, straight):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
