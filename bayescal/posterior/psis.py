"""Pareto-smoothed importance sampling in numpy: k̂ for the point fit, PSIS-LOO for the model comparison.

The same estimate as ArviZ's ``arviz_stats.base.array_stats.psislw`` (Vehtari, Simpson, Gelman, Yao
and Gabry, "Pareto smoothed importance sampling", 2024): the generalized Pareto fit of Zhang and
Stephens (2009) to the largest ``3√S`` importance ratios, with the weakly informative prior on k
centred at ½. :func:`pareto_k` gives k̂ alone (the point fit needs the diagnostic, not the weights,
and importing ``arviz_stats`` costs about a second at start-up, which a point fit should not pay);
:func:`loo_pointwise` gives PSIS-LOO for every reading at once. ``tests/posterior/test_psis.py``
checks both against ArviZ's (to 1e-12 and 1e-10).
"""

from __future__ import annotations

import math

import numpy as np

PRIOR_BS = 3
PRIOR_K = 10


def tail_length(draws: int, r_eff: float = 1.0) -> int:
    """How many of the largest ratios the generalized Pareto fit takes (ArviZ's rule)."""
    tail = int(math.floor(3 * math.sqrt(draws / r_eff))) if draws * r_eff > 225 else draws // 5
    if tail < 5:
        raise ValueError("PSIS needs at least 25 draws")
    return tail


def pareto_k(log_ratios) -> float:
    """k̂ of the importance ratios ``exp(log_ratios)`` (one per draw; r_eff = 1)."""
    lr = np.asarray(log_ratios, dtype=float).ravel()
    n = len(lr)
    tail = tail_length(n)
    ordered = np.sort(lr - np.max(lr))
    draws_tail = ordered[n - tail:]
    if abs(draws_tail[-1] - draws_tail[0]) < np.finfo(float).tiny:
        raise ValueError("all tail values are the same")
    k, _ = _gpd_fit_columns((np.exp(draws_tail) - math.exp(ordered[n - tail - 1]))[:, None])
    return float(k[0])


def loo_pointwise(log_lik, r_eff: float = 1.0, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """``(elpd_i, k̂_i)`` of PSIS-LOO for a (draws × readings) log-likelihood, every reading at once.

    The same numbers as ``arviz_stats.loo`` (smoothed log weights from the generalized Pareto fit to the
    largest ratios, ``r_eff`` as ArviZ takes it), which loops over the readings in Python: for 2 000
    readings and two models that was 3 s of a 7 s ``bayescal fit --samples``.
    """
    ll = np.asarray(log_lik, dtype=float)
    s, n = ll.shape
    tail = tail_length(s, r_eff)
    elpd, ks = np.empty(n), np.empty(n)
    for lo in range(0, n, chunk):
        elpd[lo:lo + chunk], ks[lo:lo + chunk] = _loo_block(ll[:, lo:lo + chunk], tail)
    return elpd, ks


def _loo_block(ll, tail):
    s, n = ll.shape
    lw = -ll - np.max(-ll, axis=0)
    order = np.argsort(lw, axis=0)
    cols = np.arange(n)
    tail_idx = order[s - tail:]  # (tail, n): the largest ratios, ascending
    log_tail = lw[tail_idx, cols]
    log_cut = lw[order[s - tail - 1], cols]
    x = np.exp(log_tail) - np.exp(log_cut)
    k, sigma = _gpd_fit_columns(x)
    p = (np.arange(tail) + 0.5) / tail
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(k == 0, -sigma * np.log1p(-p)[:, None],
                     sigma * np.expm1(-k * np.log1p(-p)[:, None]) / np.where(k == 0, 1.0, k))
        smoothed = np.log(np.exp(log_cut) + np.where(sigma > 0, q, np.nan))
    smoothed = np.minimum(smoothed, log_tail.max(axis=0))
    ok = np.isfinite(k)
    lw[tail_idx[:, ok], cols[ok]] = smoothed[:, ok]
    m = lw.max(axis=0)
    lw = lw - (m + np.log(np.sum(np.exp(lw - m), axis=0)))
    a = lw + ll
    am = a.max(axis=0)
    return am + np.log(np.sum(np.exp(a - am), axis=0)), k


def _gpd_fit_columns(x):
    """``(k̂, σ̂)`` of the generalized Pareto fit (Zhang and Stephens, ArviZ's prior on k) for each column of
    ``x`` (sorted ascending exceedances): NaN where the first quartile is the minimum, inf where the fit fails."""
    n, cols = x.shape
    m_est = 30 + int(n ** 0.5)
    xstar = x[int((n / 4 + 0.5) - 1)]
    with np.errstate(divide="ignore", invalid="ignore"):  # a column of zeros is marked bad below
        b = (1 - np.sqrt(m_est / (np.arange(1, m_est + 1, dtype=float) - 0.5)))[:, None] / (PRIOR_BS * xstar) + 1 / x[-1]
        k = np.mean(np.log1p(-b[:, None, :] * x[None, :, :]), axis=1)  # (m_est, cols)
        len_scale = n * (np.log(-b / k) - k - 1)
        w = np.exp(len_scale - len_scale.max(axis=0))
        w /= w.sum(axis=0)
        w = np.where(w >= 10 * np.finfo(float).eps, w, 0.0)  # negligible weights dropped, as ArviZ does
        w /= w.sum(axis=0)
        b_post = np.sum(b * w, axis=0)
        kappa = np.mean(np.log1p(-b_post * x), axis=0)
        sigma = -kappa / b_post
    kappa = (n * kappa + PRIOR_K * 0.5) / (n + PRIOR_K)
    bad = ~(xstar > x[0])  # the first quartile at the minimum: far from a generalized Pareto distribution
    kappa = np.where(bad, np.nan, np.where(np.isnan(kappa), np.inf, kappa))
    return kappa, np.where(bad, np.nan, sigma)
