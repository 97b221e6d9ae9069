"""bayescal's numpy k̂ is ArviZ's."""

import numpy as np
import pytest

from bayescal.posterior.psis import pareto_k


@pytest.mark.parametrize("draws", [100, 1000, 4000])
@pytest.mark.parametrize("df", [1.5, 3.0, 30.0])
def test_pareto_k_matches_arviz(draws, df):
    from arviz_stats.base import array_stats

    rng = np.random.default_rng(draws + int(10 * df))
    log_ratio = np.log(np.abs(rng.standard_t(df, size=draws))) * 2  # heavier tails for smaller df
    _, k_arviz = array_stats.psislw(-log_ratio)  # ArviZ takes the negated log ratios (LOO's log-likelihood)
    assert pareto_k(log_ratio) == pytest.approx(float(k_arviz), abs=1e-12)


def test_pareto_k_orders_tails():
    rng = np.random.default_rng(0)
    light = pareto_k(rng.normal(size=1000) * 0.1)
    heavy = pareto_k(np.log(rng.pareto(0.8, size=1000) + 1))  # tail index 0.8: k = 1.25
    assert light < 0.3 < 0.7 < heavy


def test_loo_pointwise_matches_arviz():
    import arviz as az

    from bayescal.posterior.psis import loo_pointwise

    rng = np.random.default_rng(5)
    chains, draws, n = 24, 12, 300
    theta = rng.normal(size=(chains, draws, 1)) * 0.1
    y = rng.standard_t(3, size=n)
    ll = -0.5 * (y[None, None, :] - theta) ** 2 - 0.5 * np.log(2 * np.pi)
    ll[..., :5] *= 40  # a few readings with heavy importance tails (k̂ above 0.7)
    tree = az.from_dict({"posterior": {"theta": theta[..., 0]}, "log_likelihood": {"e": ll}}, dims={"e": ["reading"]})
    ref = az.loo(tree, pointwise=True)
    from arviz_stats.base import array_stats

    r_eff = float(array_stats.ess(theta[..., 0], chain_axis=-2, draw_axis=-1, method="mean")) / (chains * draws)
    elpd_i, k = loo_pointwise(ll.reshape(-1, n), r_eff)
    np.testing.assert_allclose(elpd_i, np.asarray(ref.elpd_i), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(k, np.asarray(ref.pareto_k), rtol=1e-10, atol=1e-10)
    assert np.max(k) > 0.7
