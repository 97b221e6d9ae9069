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

from bayescal.medians import median

__all__ = ["ndtri", "z_scale", "ess_bulk", "ess_mean", "rhat", "diagnose", "hdi", "summary", "autocorr_time"]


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


def _ranks(x) -> np.ndarray:
    """Ranks 1…n along the last axis of ``x``, ties given their average rank (scipy's ``rankdata(method="average")``
    of each row)."""
    x = np.asarray(x, dtype=float)
    rows, n = int(np.prod(x.shape[:-1])), x.shape[-1]
    flat = x.reshape(rows, n)
    order = np.argsort(flat, axis=1)  # any order within ties: they share their average rank
    s = np.take_along_axis(flat, order, 1)
    first = np.ones((rows, n), dtype=bool)
    first[:, 1:] = s[:, 1:] != s[:, :-1]  # a row starts a group: groups never span rows
    starts = np.flatnonzero(first)
    counts = np.diff(np.append(starts, rows * n))
    ranked = np.empty((rows, n))
    np.put_along_axis(ranked, order, np.repeat(starts % n + (counts + 1) / 2.0, counts).reshape(rows, n), 1)
    return ranked.reshape(x.shape)


def z_scale(x) -> np.ndarray:
    """Rank-normalised ``x``: the normal quantiles of its Blom-offset ranks, over the whole array."""
    x = np.asarray(x, dtype=float)
    return _z_rows(x.reshape(1, -1)).reshape(x.shape)


def _z_rows(x) -> np.ndarray:
    """:func:`z_scale` of each row of the 2-d ``x``: average ranks are multiples of ½, so the quantiles come from one
    table of the 2n − 1 possible ranks (the same numbers as computing each)."""
    n = x.shape[-1]
    table = ndtri((np.arange(2, 2 * n + 1) / 2.0 - 0.375) / (n + 0.25))
    return table[(2.0 * _ranks(x)).astype(np.int64) - 2]


def _split(x) -> np.ndarray:
    """Each chain (axis -2 of ``x``, draws on -1) split into its first and last halves: twice the chains."""
    half = x.shape[-1] // 2
    return np.concatenate((x[..., :half], x[..., x.shape[-1] - half:]), axis=-2)


def _autocov(x) -> np.ndarray:
    """Autocovariance along the last axis of ``x`` at every lag (FFT, zero-padded to a linear correlation), over n."""
    n = x.shape[-1]
    m = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(x - x.mean(axis=-1, keepdims=True), n=m, axis=-1)
    return np.fft.irfft(f * np.conjugate(f), n=m, axis=-1)[..., :n] / n


def _geyer(acov, chain_means, size) -> float:
    """The effective sample size from the chains' mean autocovariance ``acov`` (lags 0…n−1) and their means, by
    Geyer's initial monotone sequence (ArviZ's ``_ess``)."""
    chains, n = len(chain_means), len(acov)
    mean_var = acov[0] * n / (n - 1.0)
    var_plus = mean_var * (n - 1.0) / n
    if chains > 1:
        var_plus += np.var(chain_means, ddof=1)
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
    tau = -1.0 + 2.0 * np.sum(rho[:max_t + 1]) + np.sum(rho[max_t + 1:max_t + 2])
    tau = max(tau, 1.0 / math.log10(size))
    return float("nan") if np.isnan(rho).any() else size / tau


def _ess_rows(x) -> np.ndarray:
    """The effective sample size of each (chain, draw) slab of ``x`` (k, chain, draw)."""
    acov = _autocov(x).mean(axis=1)
    means = x.mean(axis=-1)
    out = np.empty(len(x))
    for i, v in enumerate(x):
        if np.max(v) - np.min(v) < np.finfo(float).resolution:
            out[i] = v.size
        else:
            with np.errstate(invalid="ignore", divide="ignore"):
                out[i] = _geyer(acov[i], means[i], v.size)
    return out


def _rhat_rows(x) -> np.ndarray:
    """The plain R-hat of each (chain, draw) slab of ``x`` (k, chain, draw)."""
    n = x.shape[-1]
    with np.errstate(invalid="ignore", divide="ignore"):  # a constant entry: 0/0, NaN as in ArviZ
        between = n * np.var(x.mean(axis=-1), axis=-1, ddof=1)
        within = np.mean(np.var(x, axis=-1, ddof=1), axis=-1)
        return np.sqrt((between / within + n - 1) / n)


def _as_slabs(x):
    """``x`` (..., chain, draw) as (k, chain, draw), the leading shape, and which slabs are valid (finite, at
    least 4 draws)."""
    x = np.asarray(x, dtype=float)
    lead = x.shape[:-2]
    slabs = x.reshape((-1,) + x.shape[-2:])
    valid = np.ones(len(slabs), dtype=bool) if x.shape[-1] >= 4 else np.zeros(len(slabs), dtype=bool)
    return slabs, lead, valid & ~np.isnan(slabs).any(axis=(1, 2))


def _bulk(slabs):
    """Rank-normalised split chains of ``slabs`` (k, chain, draw): ``(z, split)``."""
    split = _split(slabs)
    k, c, d = split.shape
    return _z_rows(split.reshape(k, c * d)).reshape(k, c, d), split


def diagnose(x) -> tuple[np.ndarray, np.ndarray]:
    """``(ess_bulk, r_hat)`` of ``x`` (..., chain, draw), sharing their rank normalisation."""
    slabs, lead, valid = _as_slabs(x)
    ess, rh = np.full(len(slabs), np.nan), np.full(len(slabs), np.nan)
    constant = valid & (np.ptp(slabs, axis=(1, 2)) == 0)  # fixed by the gauge: ArviZ's size and NaN, unranked
    ess[constant] = slabs.shape[1] * 2 * (slabs.shape[2] // 2)
    valid &= ~constant
    if valid.any():
        z, split = _bulk(slabs[valid])
        ess[valid] = _ess_rows(z)
        k, c, d = split.shape
        folded = np.abs(split - median(split.reshape(k, -1), axis=1)[:, None, None])
        zf = _z_rows(folded.reshape(k, c * d)).reshape(k, c, d)
        rh[valid] = np.where(slabs.shape[1] >= 2, np.maximum(_rhat_rows(z), _rhat_rows(zf)), np.nan)
    return ess.reshape(lead), rh.reshape(lead)


def ess_bulk(x) -> np.ndarray:
    """Bulk effective sample size (rank-normalised split chains) of ``x`` (..., chain, draw)."""
    slabs, lead, valid = _as_slabs(x)
    out = np.full(len(slabs), np.nan)
    if valid.any():
        out[valid] = _ess_rows(_bulk(slabs[valid])[0])
    return out.reshape(lead)


def ess_mean(x) -> np.ndarray:
    """Effective sample size of the mean (split chains, no rank normalisation) of ``x`` (..., chain, draw)."""
    slabs, lead, valid = _as_slabs(x)
    out = np.full(len(slabs), np.nan)
    if valid.any():
        out[valid] = _ess_rows(_split(slabs[valid]))
    return out.reshape(lead)


def rhat(x) -> np.ndarray:
    """Rank-normalised split R-hat, the larger of the bulk and the folded (tail) one, of ``x`` (..., chain, draw)."""
    return diagnose(x)[1]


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
    ess, rh = diagnose(x)
    return {"mean": flat.mean(axis=-1), "sd": flat.std(axis=-1, ddof=1), "hdi_low": lo, "hdi_high": hi,
            "ess_bulk": ess, "r_hat": rh}


def autocorr_time(chain, c: float = 5.0) -> np.ndarray:
    """emcee's integrated autocorrelation time of ``chain`` (steps, walkers, ndim), per coordinate:
    ``emcee.autocorr.integrated_time(chain, c, tol=0)`` (Sokal's window, the walkers' autocorrelation
    functions averaged), with every walker and coordinate in one FFT instead of one each. NaN for a
    constant coordinate, as there."""
    x = np.asarray(chain, dtype=float)
    n_t, n_w, _ = x.shape
    n = 1 << max(n_t - 1, 0).bit_length()  # emcee's next power of two
    f = np.fft.fft(x - np.mean(x, axis=0), n=2 * n, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        acf = np.fft.ifft(f * np.conjugate(f), axis=0)[:n_t].real
        acf /= acf[0]
    mean = np.zeros(acf.shape[::2])
    for k in range(n_w):  # summed walker by walker, in emcee's order
        mean += acf[:, k]
    mean /= n_w
    taus = 2.0 * np.cumsum(mean, axis=0) - 1.0
    inside = np.arange(n_t)[:, None] < c * taus
    window = np.where(inside.any(axis=0), np.argmin(inside, axis=0), n_t - 1)
    return taus[window, np.arange(taus.shape[1])]
