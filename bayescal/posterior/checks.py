"""The model checks that keep the posterior honest on real data: degree-3 harmonics, the discrepancy's
marginal likelihood, the Ljung–Box test and the batch-means variance ratio.

:meth:`bayescal.posterior.problem.Problem.check_dependence` applies them to one sensor (and
:mod:`bayescal.pair.posterior` to the invariant of a pair); the functions here are plain numpy.

Honest on real data (correlated residuals)
------------------------------------------
An i.i.d. likelihood over thousands of rows of a real recording gives
intervals far too narrow: residuals are correlated in time (slow hand motion,
vibration) and part of them is model error, a smooth function of direction
that biases the parameters differently for different coverage. Measured on the
recordings in ``shared/realdata``, the offsets of the first and second half of
one recording differ by up to 47 of their i.i.d. standard deviations. Two
model checks, each applied only when the data fail it (``dependence="auto"``;
``"iid"`` turns both off):

1. **Model discrepancy on the sphere.** The residual gets a Gaussian term
   ``δ(u) = Σ c_j Y_3j(u)`` in the seven degree-3 spherical harmonics of the
   calibrated direction ``u`` (degrees 0–2 are the ellipsoid itself), with
   ``c_j ~ N(0, s²)``, marginalised exactly (Woodbury), so the likelihood is
   ``N(0, σ² I + s² Φ Φᵀ)``. ``s`` is fixed at its maximum marginal
   likelihood at the i.i.d. mode and kept only if the likelihood-ratio test
   against ``s = 0`` rejects at 1 %. Under full coverage the term is
   orthogonal to the parameters; under partial coverage it widens exactly
   the parameters that the uncovered directions would need.
2. **Correlation in time.** If the Ljung–Box test (10 lags) on the remaining
   residuals in row order rejects at 1 %, the variance of the score is
   estimated by batch means over 10 contiguous blocks, and the likelihood is
   raised to the power ``w = 1 / max_j r_j``, where ``r_j`` is the ratio of
   the batch-means (sandwich) variance of parameter ``j`` to the model-based
   one. ``w·n`` is the effective number of independent readings; it is
   reported.

Simulated sessions (i.i.d. rows) pass both checks almost always, and their
intervals are the plain Bayesian ones (see the coverage test). On the real
recordings (9, 27 offsets) the split-halves z-scores fall from RMS 15.0
(max 46.8) with the i.i.d. likelihood to RMS 1.25 (max 3.5), while the offset
sd of the whole full-coverage recordings stays below 0.5 % of the field.
(Block methods alone, the residual autocorrelation time or batch means, left
values of 5 to 7 on the sunsided set-1 magnetometer, whose first half lacks
the ±x directions: the discrepancy term is what widens that half's x offset.)
"""

from __future__ import annotations

import math

import numpy as np

BLOCKS = 10  # batch means
LJUNG_BOX_LAGS = 10
ALPHA = 0.01  # level of both model checks
LR_CRIT = 6.635  # χ²₁ 99 %


DISCREPANCY_TERMS = 7  # the columns of harmonics3


def harmonics3(u) -> np.ndarray:
    """The seven real degree-3 spherical harmonics at unit vectors ``u`` (n×3), with mean square 1 over the sphere."""
    return harmonics3_rows(*np.asarray(u, dtype=float).T).T


def harmonics3_rows(x, y, z) -> np.ndarray:
    """:func:`harmonics3` (the same numbers) of the unit vectors' axes ``x``, ``y``, ``z``, a harmonic a row (7×n):
    contiguous rows, where the columns of an n×3 array are strided (at 10⁵ readings 1.5 against 3.0 ms)."""
    k = math.sqrt(4 * math.pi)
    return np.stack([
        k * (0.25 * math.sqrt(35 / (2 * math.pi)) * y * (3 * x * x - y * y)),
        k * (0.5 * math.sqrt(105 / math.pi) * x * y * z),
        k * (0.25 * math.sqrt(21 / (2 * math.pi)) * y * (5 * z * z - 1)),
        k * (0.25 * math.sqrt(7 / math.pi) * z * (5 * z * z - 3)),
        k * (0.25 * math.sqrt(21 / (2 * math.pi)) * x * (5 * z * z - 1)),
        k * (0.25 * math.sqrt(105 / math.pi) * z * (x * x - y * y)),
        k * (0.25 * math.sqrt(35 / (2 * math.pi)) * x * (x * x - 3 * y * y)),
    ])


def discrepancy_ml(e, basis) -> tuple[float, float]:
    """``(s², LR)``: maximum marginal likelihood of ``e ~ N(0, σ² I + s² ΦΦᵀ)`` over ``s`` (σ profiled out),
    and the likelihood-ratio statistic against ``s = 0``."""
    e = np.asarray(e, dtype=float)
    n = len(e)
    g, v = np.linalg.eigh(basis.T @ basis)
    g = np.clip(g, 0, None)
    bt = v.T @ (basis.T @ e)
    ee = float(e @ e)
    scale = ee / n
    grid = scale * np.exp(np.linspace(math.log(1e-8), math.log(10.0), 121))
    lls = _profiles(np.concatenate([[0.0], grid]), bt ** 2, g, ee, n)  # s = 0 first, then the grid
    i = int(np.argmax(lls[1:]))
    return float(grid[i]), float(max(0.0, 2 * (lls[1 + i] - lls[0])))


def _profiles(s2d, b2, g, ee: float, n: int) -> np.ndarray:
    """The profile log marginal likelihood at each discrepancy variance of ``s2d``, σ² by its fixed-point
    iteration (each point stops when its own σ² moves by less than 1e-13 of itself): all points at once."""
    s = s2d[:, None]
    sig2 = np.full(len(s2d), ee / n)
    done = np.zeros(len(s2d), dtype=bool)
    for _ in range(50):
        new = (ee - np.sum(b2 * s / (sig2[:, None] + s * g), axis=1)) / n
        now = ~done & (np.abs(new - sig2) < 1e-13 * sig2)
        sig2 = np.where(done, sig2, np.where(now, new, np.maximum(new, 1e-300)))
        done |= now
        if done.all():
            break
    quad = (ee - np.sum(b2 * s / (sig2[:, None] + s * g), axis=1)) / sig2
    return -0.5 * (n * np.log(sig2) + np.sum(np.log1p(s * g / sig2[:, None]), axis=1) + quad)


def chi2_sf(q: float, k: int) -> float:
    """``P(χ²_k > q)`` for a whole number ``k`` of degrees of freedom, in closed form.

    The regularised upper incomplete gamma function ``Q(k/2, q/2)``: for even ``k``
    ``e^{−x} Σ_{i<k/2} x^i / i!`` (``x = q/2``); for odd ``k`` ``erfc(√x)`` plus
    ``Σ_{j=1}^{(k−1)/2} x^{j−1/2} e^{−x} / Γ(j + 1/2)``. Every term is positive, so there is no cancellation;
    they are summed from their logarithms, so none overflows. The same numbers as
    ``scipy.special.chdtrc`` (to about 1e-14, relative: tests/posterior/test_checks.py), without importing
    scipy.special (some 0.04 s of every point fit's start-up).
    """
    if math.isnan(q):
        return math.nan
    if q <= 0:
        return 1.0
    if math.isinf(q):
        return 0.0
    x = 0.5 * q
    log_x = math.log(x)
    if k % 2 == 0:
        return math.fsum(math.exp(i * log_x - math.lgamma(i + 1) - x) for i in range(k // 2))
    return math.erfc(math.sqrt(x)) + math.fsum(math.exp((j - 0.5) * log_x - math.lgamma(j + 0.5) - x)
                                               for j in range(1, (k + 1) // 2))


def ljung_box(e, lags: int) -> tuple[float, float]:
    """Ljung–Box statistic of ``e`` (in row order) over ``lags`` lags and its p-value (:func:`chi2_sf`)."""
    e = np.asarray(e, dtype=float) - np.mean(e)
    n = len(e)
    lags = max(1, min(lags, n // 4))
    denom = float(e @ e)
    if denom <= 0:
        return 0.0, 1.0
    rho = np.array([float(e[:-k] @ e[k:]) / denom for k in range(1, lags + 1)])
    q = float(n * (n + 2) * np.sum(rho ** 2 / (n - np.arange(1, lags + 1))))
    return q, chi2_sf(q, lags)


def batch_means_ratio(scores, h_lik, h_prior, blocks: int) -> np.ndarray:
    """Per parameter, the batch-means (sandwich) variance over the model-based one.

    ``scores`` (n×p) are per-reading score vectors; the variance of their sum is
    estimated from ``blocks`` contiguous block sums. Both variances are taken
    through the posterior precision ``h_lik + h_prior``, so parameters the prior
    holds are compared on what the data contribute.
    """
    n, p = scores.shape
    blocks = max(2, min(blocks, n // 2))
    sums = np.array([scores[idx].sum(axis=0) for idx in np.array_split(np.arange(n), blocks)])
    sums = sums - sums.mean(axis=0)
    v = blocks / (blocks - 1) * sums.T @ sums
    hp = np.linalg.inv(0.5 * (h_lik + h_prior + (h_lik + h_prior).T))
    sandwich = np.diag(hp @ v @ hp)
    modelled = np.diag(hp @ h_lik @ hp)
    return np.where(modelled > 0, sandwich / np.where(modelled > 0, modelled, 1.0), 1.0)

