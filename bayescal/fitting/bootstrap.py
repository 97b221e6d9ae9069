"""The parametric bootstrap that checks, and widens, the Laplace intervals where PSIS says they cannot be trusted.

On a thin band of directions (a magnetometer turned only about its vertical axis, say) the
likelihood is a curved ridge: the centre along the band's axis and the overall size trade off,
and the Laplace width, read off the local curvature, is only a guess at the estimator's spread. PSIS from the Laplace
approximation flags these fits (k̂ above 0.7), but a short emcee run does not help there: on a
band the ensemble mixes badly (acceptance 0.09, τ ≈ 200 steps on the 1 %-noise band of
``benchmarks/``), and its spread came out narrower than the Laplace one.

:func:`replicates` simulates what the same session would have looked like if the fitted
calibration were the truth: each reading moved onto the fitted ellipsoid along its calibrated
direction, plus isotropic noise of the fitted σ in the raw frame (the noise the geometric
residual assumes). Each replicate is fitted again by :func:`bayescal.fitting.geometric.solve_map`
(the same MAP solve at fixed σ, from the estimate) in one compiled, batched call.
:func:`widened` turns the replicates into the reported covariance: the Laplace one, widened in
the directions where the bootstrap spread is wider (the Laplace one carries the real-data checks
and the prior, which a replicate of i.i.d. noise does not, so it is never narrowed).

On the strong-soft-iron magnetometer band at 1 % noise (24 sessions, n = 1000 and 5000), 90 %
intervals hold 95.8 / 91.7 / 90.3 % of the offsets / scales / misalignments this way (the slow
test of ``tests/fitting/test_bootstrap.py`` asserts 85–97 %), against 87.5 / 72.2 / 88.9 % measured
with the short emcee run it replaces, before it was removed (docs/verdict.md).

Importing this module imports jax; import it lazily.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from bayescal import model
from bayescal.fitting import geometric
from bayescal.runtime import jax, jnp

REPLICATES = 100
# a replicate is solved to 1e-7 (the point fit to 1e-10): only the replicates' spread is kept, 0.01-0.16 in
# normalised units on 1 %-noise bands and caps of 128-512 rows, so 1e-7 is below 1e-4 of it; the mean steps
# per replicate go from 27 to 15 there, and a bootstrap takes about a fifth less time
REPLICATE_TOL = 1e-7
MIN_OK = 0.8  # share of replicates that must converge for the bootstrap to be used
BATCH_ROWS = 2 ** 21  # readings per batched solve (memory: the Jacobian is rows × p)


def replicates(th_n, sigma_n: float, rn, mask, shift, diag, prior_arr, gauge: str, count: int = REPLICATES,
               seed: int = 0) -> tuple[np.ndarray, int]:
    """``(θ' of the converged replicates, number converged)`` in normalised coordinates.

    ``th_n`` and ``sigma_n`` are the estimate and its noise σ in the normalised reading units of
    ``rn`` (padded to a compiled size; ``mask`` marks the real rows).
    """
    th_n = np.asarray(th_n, dtype=float)
    a = np.asarray(model.matrix(jnp.asarray(th_n), gauge, jnp))
    b = th_n[:3]
    rn = np.asarray(rn, dtype=float)
    c = (rn - b) @ a.T
    c /= np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-300)
    on_ellipsoid = b + np.linalg.solve(a, c.T).T
    rng = np.random.default_rng([seed, 4099])
    sims = on_ellipsoid[None] + sigma_n * rng.normal(size=(count,) + on_ellipsoid.shape)
    batch = max(1, min(count, BATCH_ROWS // len(rn)))
    th, ok = _solve_all(jnp.asarray(th_n), jnp.asarray(sims), mask, shift, diag, prior_arr, jnp.asarray(float(sigma_n)),
                        gauge=gauge, batch=batch)
    th, ok = np.asarray(th), np.asarray(ok) & np.all(np.isfinite(np.asarray(th)), axis=1)
    return th[ok], int(ok.sum())


@partial(jax.jit, static_argnames=("gauge", "batch"))
def _solve_all(th_n, sims, mask, shift, diag, prior_arr, sigma, gauge, batch):
    """Every replicate solved in one compiled program per shape (an eager ``lax.map`` compiled anew on each
    call: thousands of programs in a long benchmark run, until the JIT ran out of memory maps)."""

    def one(rr):
        value, ok, _, _ = geometric.solve_map(th_n, rr, mask, shift, diag, prior_arr, sigma, gauge, tol=REPLICATE_TOL)
        return value, ok

    return jax.lax.map(one, sims, batch_size=batch)


def widened(cov_laplace, thetas) -> np.ndarray:
    """The Laplace covariance widened in the directions where the bootstrap spread of ``thetas`` (S×p)
    is wider, and only there.

    With ``Σ_L = L Lᵀ`` and ``L⁻¹ Σ_B L⁻ᵀ = V Λ Vᵀ``, the result is ``L V max(Λ, 1) Vᵀ Lᵀ``: the
    smallest such matrix that is at least both ``Σ_L`` and the bootstrap covariance ``Σ_B`` (in the
    positive semi-definite order). Where the bootstrap is narrower (a prior-held or time-correlated
    fit, whose Laplace covariance carries what an i.i.d. replicate cannot), it is ``Σ_L`` itself.
    """
    cov_l = 0.5 * (np.asarray(cov_laplace, dtype=float) + np.asarray(cov_laplace, dtype=float).T)
    cov_b = np.cov(np.asarray(thetas, dtype=float), rowvar=False)
    free = np.diag(cov_l) > 0  # parameters the gauge fixes have zero variance in both
    out = np.zeros_like(cov_l)
    chol = np.linalg.cholesky(cov_l[np.ix_(free, free)])
    m = np.linalg.solve(chol, np.linalg.solve(chol, cov_b[np.ix_(free, free)]).T)
    lam, v = np.linalg.eigh(0.5 * (m + m.T))
    root = chol @ v * np.sqrt(np.maximum(lam, 1.0))
    out[np.ix_(free, free)] = root @ root.T
    return out
