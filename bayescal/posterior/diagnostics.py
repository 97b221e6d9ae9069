"""ArviZ's summary of a chain in numpy: mean, sd, 94 % HDI, rank-normalised ess_bulk and r_hat.

The same numbers as ``arviz_stats.summary(..., ci_kind="hdi", kind="all")`` (Vehtari, Gelman, Simpson,
Carpenter and Bürkner 2021, "Rank-normalization, folding, and localization"; the HDI of the nearest draws)
for what the calibration file keeps, to rounding (tests/posterior/test_diagnostics.py compares them on
real chains). Importing ``arviz_stats`` brings scipy.stats, xarray and pandas, about a second at start-up,
and its summary also works out tail ESS and Monte Carlo errors nobody reads here; every ``--samples``
run and the early stop at a target ESS (:func:`bayescal.posterior.sampler.run_ensemble`) use these.

Arrays are ``(..., chain, draw)``: the walkers are the chains.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["ndtri", "z_scale", "ess_bulk", "ess_mean", "rhat", "hdi", "summary"]


# Wichura (1988), Algorithm AS 241 (PPND16): the normal quantile to about 1e-16 (the coefficients of CPython's
# statistics.NormalDist.inv_cdf)
_CENTRAL = ((2.509080928730122673e+3, 3.343057558358812811e+4, 6.726577092700870085e+4, 4.592195393154987146e+4,
             1.373169376550946113e+4, 1.971590950306551443e+3, 1.331416678917843775e+2, 3.387132872796366608e+0),
            (5.226495278852854561e+3, 2.872908573572194267e+4, 3.930789580009271061e+4, 2.121379430158659587e+4,
             5.394196021424751108e+3, 6.871870074920579083e+2, 4.231333070160091125e+1, 1.0))
_NEAR = ((7.745450142783414076e-4, 2.272384498926918458e-2, 2.417807251774506118e-1, 1.270458252452368383e+0,
          3.647848324763204605e+0, 5.769497221460691406e+0, 4.630337846156545296e+0, 1.423437110749683577e+0),
         (1.050750071644416843e-9, 5.475938084995344946e-4, 1.519866656361645720e-2, 1.481039764274800746e-1,
          6.897673349851000046e-1, 1.676384830183803849e+0, 2.053191626637758822e+0, 1.0))
_FAR = ((2.010334399292288133e-7, 2.711555568743487578e-5, 1.242660947388078439e-3, 2.653218952657612309e-2,
         2.965605718285048912e-1, 1.784826539917291336e+0, 5.463784911164114370e+0, 6.657904643501103777e+0),
        (2.044263103389939786e-15, 1.421511758316445887e-7, 1.846318317510054682e-5, 7.868691311456132591e-4,
         1.487536129085061485e-2, 1.369298809227358053e-1, 5.998322065558879377e-1, 1.0))


def _ratio(coefs, r):
    num, den = (np.polyval(c, r) for c in coefs)
    return num / den


def ndtri(p) -> np.ndarray:
    """The standard normal quantile of ``p`` in (0, 1) (scipy's ``ndtri``, ``norm.ppf``), elementwise."""
    p = np.asarray(p, dtype=float)
    q = p - 0.5
    central = np.abs(q) <= 0.425
    out = np.empty_like(p)
    rc = 0.180625 - q[central] ** 2
    out[central] = q[central] * _ratio(_CENTRAL, rc)
    qt = q[~central]
    r = np.sqrt(-np.log(np.where(qt <= 0, p[~central], 1.0 - p[~central])))
    x = np.where(r <= 5.0, _ratio(_NEAR, r - 1.6), _ratio(_FAR, r - 5.0))
    out[~central] = np.where(qt < 0, -x, x)
    return out


def _rank_average(x) -> np.ndarray:
    """Ranks 1…n of the flattened ``x``, ties given their average rank (scipy's ``rankdata(method="average")``)."""
    flat = np.asarray(x, dtype=float).ravel()
    order = np.argsort(flat, kind="mergesort")
    s = flat[order]
    first = np.concatenate([[True], s[1:] != s[:-1]])
    starts = np.flatnonzero(first)
    counts = np.diff(np.append(starts, len(s)))
    ranks = np.empty(len(s))
    ranks[order] = np.repeat(starts + (counts + 1) / 2.0, counts)
    return ranks.reshape(np.shape(x))


def z_scale(x) -> np.ndarray:
    """Rank-normalised ``x``: the normal quantiles of its Blom-offset ranks, over the whole array."""
    return ndtri((_rank_average(x) - 0.375) / (np.size(x) + 0.25))


def _split(x) -> np.ndarray:
    """Each chain (rows of the 2-d ``x``) split into its first and last halves: twice the chains."""
    half = x.shape[1] // 2
    return np.vstack((x[:, :half], x[:, x.shape[1] - half:]))


def _valid(x, min_chains: int) -> bool:
    return x.ndim == 2 and x.shape[0] >= min_chains and x.shape[1] >= 4 and not np.any(np.isnan(x))


def _autocov(x) -> np.ndarray:
    """Autocovariance of each row of ``x`` at every lag (FFT, zero-padded to a linear correlation), over n."""
    n = x.shape[1]
    m = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(x - x.mean(axis=1, keepdims=True), n=m, axis=1)
    return np.fft.irfft(f * np.conjugate(f), n=m, axis=1)[:, :n] / n


def _ess(x) -> float:
    """The effective sample size of a 2-d (chain, draw) array by Geyer's initial monotone sequence (ArviZ's)."""
    x = np.asarray(x, dtype=float)
    if np.max(x) - np.min(x) < np.finfo(float).resolution:
        return float(x.size)
    chains, n = x.shape
    acov = _autocov(x).mean(axis=0)
    mean_var = acov[0] * n / (n - 1.0)
    var_plus = mean_var * (n - 1.0) / n
    if chains > 1:
        var_plus += np.var(x.mean(axis=1), ddof=1)
    rho = np.zeros(n)
    rho[0] = even = 1.0
    rho[1] = odd = 1.0 - (mean_var - acov[1]) / var_plus
    t = 1
    while t < n - 3 and even + odd > 0.0:
        even = 1.0 - (mean_var - acov[t + 1]) / var_plus
        odd = 1.0 - (mean_var - acov[t + 2]) / var_plus
        if even + odd >= 0:
            rho[t + 1], rho[t + 2] = even, odd
        t += 2
    max_t = t - 2
    if even > 0:
        rho[max_t + 1] = even
    t = 1
    while t <= max_t - 2:  # monotone
        if rho[t + 1] + rho[t + 2] > rho[t - 1] + rho[t]:
            rho[t + 1] = rho[t + 2] = (rho[t - 1] + rho[t]) / 2.0
        t += 2
    size = chains * n
    tau = -1.0 + 2.0 * np.sum(rho[:max_t + 1]) + np.sum(rho[max_t + 1:max_t + 2])
    tau = max(tau, 1.0 / math.log10(size))
    return float("nan") if np.isnan(rho).any() else size / tau


def _rhat_plain(x) -> float:
    n = x.shape[1]
    between = n * np.var(x.mean(axis=1), ddof=1)
    within = np.mean(np.var(x, axis=1, ddof=1))
    return float(np.sqrt((between / within + n - 1) / n))


def _per_variable(fn, x):
    x = np.asarray(x, dtype=float)
    lead = x.shape[:-2]
    flat = x.reshape((-1,) + x.shape[-2:])
    return np.array([fn(v) for v in flat], dtype=float).reshape(lead)


def ess_bulk(x) -> np.ndarray:
    """Bulk effective sample size (rank-normalised split chains) of ``x`` (..., chain, draw)."""
    return _per_variable(lambda v: _ess(z_scale(_split(v))) if _valid(v, 1) else np.nan, x)


def ess_mean(x) -> np.ndarray:
    """Effective sample size of the mean (split chains, no rank normalisation) of ``x`` (..., chain, draw)."""
    return _per_variable(lambda v: _ess(_split(v)) if _valid(v, 1) else np.nan, x)


def _rhat_rank(v) -> float:
    if not _valid(v, 2):
        return float("nan")
    s = _split(v)
    return max(_rhat_plain(z_scale(s)), _rhat_plain(z_scale(np.abs(s - np.median(s)))))


def rhat(x) -> np.ndarray:
    """Rank-normalised split R-hat, the larger of the bulk and the folded (tail) one, of ``x`` (..., chain, draw)."""
    with np.errstate(invalid="ignore", divide="ignore"):  # a constant entry: 0/0, NaN as in ArviZ
        return _per_variable(_rhat_rank, x)


def hdi(x, prob: float) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)``: the narrowest interval holding ``prob`` of the draws of ``x`` (..., chain, draw), per entry."""
    x = np.asarray(x, dtype=float)
    s = np.sort(x.reshape(x.shape[:-2] + (-1,)), axis=-1)
    n = s.shape[-1]
    inc = min(int(np.floor(prob * n)), n - 1)
    width = s[..., inc:] - s[..., :n - inc]
    lo = np.argmin(width, axis=-1)[..., None]
    return np.take_along_axis(s, lo, -1)[..., 0], np.take_along_axis(s, lo + inc, -1)[..., 0]


def summary(x, prob: float) -> dict:
    """``{mean, sd, hdi_low, hdi_high, ess_bulk, r_hat}`` of draws ``x`` (chain, draw, *shape), each of ``shape``
    (sd with ddof 1, as ArviZ)."""
    x = np.moveaxis(np.asarray(x, dtype=float), (0, 1), (-2, -1))
    flat = x.reshape(x.shape[:-2] + (-1,))
    lo, hi = hdi(x, prob)
    return {"mean": flat.mean(axis=-1), "sd": flat.std(axis=-1, ddof=1), "hdi_low": lo, "hdi_high": hi,
            "ess_bulk": ess_bulk(x), "r_hat": rhat(x)}
