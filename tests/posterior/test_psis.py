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
