"""k̂ of Pareto-smoothed importance sampling, in numpy.

The same estimate as ArviZ's ``arviz_stats.base.array_stats.psislw`` (Vehtari, Simpson, Gelman, Yao
and Gabry, "Pareto smoothed importance sampling", 2024): the generalized Pareto fit of Zhang and
Stephens (2009) to the largest ``3√S`` importance ratios, with the weakly informative prior on k
centred at ½. Only k̂ is computed (the point fit needs the diagnostic, not the smoothed weights), and
importing ``arviz_stats`` costs about a second at start-up, which a point fit should not pay.
``tests/posterior/test_psis.py`` checks it against ArviZ's to 1e-12.
"""

from __future__ import annotations

import math

import numpy as np

PRIOR_BS = 3
PRIOR_K = 10


def pareto_k(log_ratios) -> float:
    """k̂ of the importance ratios ``exp(log_ratios)`` (one per draw; r_eff = 1)."""
    lr = np.asarray(log_ratios, dtype=float).ravel()
    n = len(lr)
    tail = int(math.floor(3 * math.sqrt(n))) if n > 225 else n // 5
    if tail < 5:
        raise ValueError("PSIS needs at least 25 draws")
    lr = lr - np.max(lr)
    ordered = np.sort(lr)
    draws_tail = ordered[n - tail:]
    if abs(draws_tail[-1] - draws_tail[0]) < np.finfo(float).tiny:
        raise ValueError("all tail values are the same")
    cutoff = math.exp(ordered[n - tail - 1])
    return _gpd_k(np.exp(draws_tail) - cutoff)


def _gpd_k(x) -> float:
    """The shape estimate of the generalized Pareto fit to sorted exceedances ``x``."""
    n = len(x)
    m_est = 30 + int(n ** 0.5)
    xstar = x[int((n / 4 + 0.5) - 1)]  # first quartile
    if xstar <= x[0]:
        return math.nan
    b = 1 - np.sqrt(m_est / (np.arange(1, m_est + 1, dtype=float) - 0.5))
    b /= PRIOR_BS * xstar
    b += 1 / x[-1]
    k = np.mean(np.log1p(-b[:, None] * x), axis=1)
    len_scale = n * (np.log(-b / k) - k - 1)
    w = np.exp(len_scale - len_scale.max())
    w /= w.sum()
    keep = w >= 10 * np.finfo(float).eps  # negligible weights dropped, as ArviZ does
    w, b = w[keep], b[keep]
    w /= w.sum()
    kappa = np.mean(np.log1p(-np.sum(b * w) * x))
    kappa = (n * kappa + PRIOR_K * 0.5) / (n + PRIOR_K)
    return math.inf if math.isnan(kappa) else float(kappa)
