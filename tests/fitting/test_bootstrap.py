"""Where PSIS rejects the Laplace approximation, the parametric bootstrap gives intervals that hold.

The sessions are the benchmark's strong-soft-iron magnetometer on a band (a board kept within 15°
of level, any heading; dip 60°), 1 % noise, noise isotropic in the raw frame.
"""

from __future__ import annotations

import numpy as np
import pytest

import bayescal
from bayescal import model as _model
from bayescal.fitting import bootstrap, pointfit
from bayescal.sim.sensor import random_truth, simulate

Z90 = 1.6448536269514722


def band_session(seed: int, n: int = 1000):
    truth = random_truth("mag", np.random.default_rng([seed, 7919]), model="symmetric", soft_iron=0.3)
    return simulate("mag", n=n, noise=0.01, coverage="band", seed=seed, noise_in="raw", truth=truth)


def z_scores(cal, truth) -> dict:
    """(estimate − truth) / se per group of the 9 free parameters (symmetric gauge), the prior-held ones left out."""
    true = _model.derived(_model.theta_from(truth["offset"], truth["matrix"], "symmetric"), "symmetric", np)
    share = cal.quality["prior_share"]
    out = {}
    for key in ("offset", "scale"):
        z = (np.asarray(getattr(cal, key)) - true[key]) / np.asarray(cal.uncertainty[key])
        out[key] = [v for v, s in zip(z, np.asarray(share[key])) if s <= pointfit.PRIOR_HELD]
    out["misalignment"] = [(cal.misalignment[i, j] - true["misalignment"][i, j]) / cal.uncertainty["misalignment"][i, j]
                           for i, j in ((1, 0), (2, 0), (2, 1))
                           if np.asarray(share["misalignment"])[i, j] <= pointfit.PRIOR_HELD]
    return out


def coverage(seeds, n=1000, by_group=None) -> tuple[float, list, list]:
    """Pooled 90 % coverage over ``seeds``; each group's z-scores are appended to ``by_group`` when given."""
    zs, escalations, cals = [], [], []
    for seed in seeds:
        s = band_session(seed, n)
        cal = bayescal.fit(s.readings, sensor="mag", field=1.0)
        groups = z_scores(cal, s.truth)
        zs += [v for g in groups.values() for v in g]
        for key, v in groups.items() if by_group is not None else ():
            by_group.setdefault(key, []).extend(v)
        escalations.append(cal.quality["laplace_check"]["escalated"])
        cals.append(cal)
    return float(np.mean(np.abs(np.asarray(zs)) <= Z90)), escalations, cals


def test_widened_is_at_least_both_covariances_and_no_more():
    rng = np.random.default_rng(0)
    lap = np.array([[1.0, 0.6, 0.0], [0.6, 1.0, 0.0], [0.0, 0.0, 0.0]])  # the third parameter fixed by the gauge
    thetas = rng.normal(size=(400, 3)) @ np.array([[2.0, 0, 0], [1.0, 0.5, 0], [0, 0, 0]])
    cov = bootstrap.widened(lap, thetas)
    boot = np.cov(thetas, rowvar=False)
    assert np.linalg.eigvalsh(cov - lap).min() > -1e-12  # ≥ the Laplace covariance
    assert np.linalg.eigvalsh(cov - boot).min() > -1e-12  # ≥ the bootstrap covariance
    assert np.linalg.eigvalsh(cov - lap).max() < np.linalg.eigvalsh(boot).max()  # widened only where needed
    assert cov[2, 2] == 0 and cov[0, 2] == 0
    narrow = rng.normal(size=(400, 3)) * [0.1, 0.1, 0.0]  # a bootstrap narrower everywhere leaves Laplace as it is
    np.testing.assert_allclose(bootstrap.widened(lap, narrow), lap, atol=1e-12)


# seeds of the band whose Laplace check fails (k̂ > 0.7) at n = 1000
ESCALATED = (3, 9, 10)


def _escalated_and_never_narrower(monkeypatch, seeds) -> float:
    """Each of ``seeds`` escalates to the bootstrap, which converges, and widens the Laplace intervals of the same
    fit, never narrows them; returns the pooled 90 % coverage."""
    widened, escalations, cals = coverage(seeds)
    assert all(e and e["method"] == "parametric bootstrap" and e["converged"] >= 80 for e in escalations)
    monkeypatch.setattr(pointfit, "PARETO_K_MAX", float("inf"))  # the same fits with the Laplace intervals as they are
    _, plain, laplace = coverage(seeds)
    assert plain == [None] * len(seeds)
    for w, lap in zip(cals, laplace):  # never narrower than the Laplace intervals
        np.testing.assert_array_equal(w.theta, lap.theta)
        assert np.all(np.diag(w.cov) >= np.diag(lap.cov) * (1 - 1e-9))
    return widened


def test_a_band_fit_that_fails_the_laplace_check_gets_the_bootstrap_and_wider_intervals(monkeypatch):
    """The mechanism on one session (the fast suite); the coverage over the three is the slow test below."""
    _escalated_and_never_narrower(monkeypatch, ESCALATED[:1])


@pytest.mark.slow
def test_band_fits_that_fail_the_laplace_check_get_intervals_that_hold(monkeypatch):
    assert _escalated_and_never_narrower(monkeypatch, ESCALATED) >= 0.85


@pytest.mark.slow
def test_band_interval_coverage_over_24_sessions():
    """90 % intervals hold 85–97 % of each group's free parameters over 24 sessions (n = 1000 and 5000).
    Measured when written: offset 95.8 %, scale 91.7 %, misalignment 90.3 % (72 parameters each)."""
    groups = {}
    coverage(range(12), 1000, groups)
    coverage(range(12), 5000, groups)
    cover = {key: float(np.mean(np.abs(np.asarray(z)) <= Z90)) for key, z in groups.items()}
    assert all(0.85 <= c <= 0.97 for c in cover.values()), cover
