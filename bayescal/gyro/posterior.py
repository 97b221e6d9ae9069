"""The gyroscope's posterior (``fit --sensor imu --samples N``): emcee over the nine scale and
misalignment parameters, summarised as ArviZ does (bayescal.posterior.diagnostics).

The log posterior is ``−½ |res(θ)|²`` with the residuals of :mod:`bayescal.gyro.fit` (the motions'
gravity misses over the noise ``σ`` found by the point fit, and the weak prior). The bias is not
sampled: it is the mean of the static rows, Gaussian with the standard error of
:mod:`bayescal.gyro.motions`. The walkers (``2·9 + 4`` by default) start about the point fit, spread
by its Laplace covariance. They move by an independence Metropolis–Hastings proposal from that
Gaussian widened by 1.2 (70 %: a near-Gaussian posterior mixes in a few steps) and by differential
evolution (30 %: the tails the Gaussian misses); the first quarter of the ``N`` steps is burn-in. The summary holds, per
entry of ``scale``, ``misalignment`` and ``matrix``, the mean, sd, 94 % HDI, ess_bulk and r_hat.
"""

from __future__ import annotations

import numpy as np

from bayescal.draws import Draws
from bayescal.gyro import fit as _fit
from bayescal.posterior.sampler import import_emcee
from bayescal.posterior.summary import summary_stats
from bayescal.runtime import jax, jnp

WIDEN = 1.2


def _independence(theta, cov):
    """emcee's Metropolis–Hastings move with proposals drawn from N(θ̂, (1.2)² Σ), whatever the state."""
    emcee = import_emcee()

    mean = np.asarray(theta, dtype=float)
    chol = WIDEN * np.linalg.cholesky(np.asarray(cov) + 1e-18 * np.eye(len(mean)))
    inv = np.linalg.inv(chol)

    def log_q(x):
        z = (x - mean) @ inv.T
        return -0.5 * np.sum(z * z, axis=-1)

    def propose(x0, random):
        x1 = mean + random.normal(size=x0.shape) @ chol.T
        return x1, log_q(x0) - log_q(x1)

    return emcee.moves.MHMove(propose)


@jax.jit
def _log_posterior(thetas, args):
    return jax.vmap(lambda th: -0.5 * jnp.sum(_fit.residuals(th, args) ** 2))(thetas)


def sample_gyro(args, theta, cov, samples: int, walkers: int | None = None, seed: int = 0):
    """``(posterior summary for the file, its draws)`` (a :class:`~bayescal.draws.Draws`); ``args`` as
    :func:`bayescal.gyro.fit.residuals` takes them."""
    emcee = import_emcee()

    p = len(theta)
    w = int(walkers or 2 * p + 4)
    w += w % 2
    rng = np.random.default_rng(seed)
    spread = np.linalg.cholesky(np.asarray(cov) + 1e-18 * np.eye(p))
    start = np.asarray(theta)[None, :] + rng.normal(size=(w, p)) @ spread.T

    def log_prob(x):
        return np.asarray(_log_posterior(jnp.asarray(x), args))

    moves = [(_independence(theta, cov), 0.7), (emcee.moves.DEMove(), 0.3)]
    sampler = emcee.EnsembleSampler(w, p, log_prob, vectorize=True, moves=moves)
    sampler.random_state = np.random.RandomState(seed).get_state()
    sampler.run_mcmc(start, int(samples), progress=False)
    burn = int(samples) // 4
    chain = np.swapaxes(sampler.get_chain(discard=burn), 0, 1)  # (walkers, draws, 9)
    lp = np.swapaxes(sampler.get_log_prob(discard=burn), 0, 1)
    k = chain[..., :3]
    m = np.broadcast_to(np.eye(3), chain.shape[:2] + (3, 3)).copy()
    for idx, (i, j) in enumerate(_fit.OFF):
        m[..., i, j] = chain[..., 3 + idx]
    draws = {"scale": k, "misalignment": m, "matrix": m / k[..., None, :]}
    dims = {"scale": ["axis"], "misalignment": ["axis", "column"], "matrix": ["axis", "column"]}
    idata = Draws(draws, lp, dims)
    out = {"sampled": True, "sampler": "emcee", "walkers": w, "steps": int(samples), "burn_in": burn,
           "draws": int(chain.shape[0] * chain.shape[1]), "acceptance": float(np.mean(sampler.acceptance_fraction)),
           "ci_prob": 0.94, "bias": "not sampled: the mean of the static rows, with its standard error"}
    out.update(summary_stats(idata, ("scale", "misalignment", "matrix")))
    return out, idata
