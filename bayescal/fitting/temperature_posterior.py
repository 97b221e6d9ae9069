"""The offset slopes' posterior (``fit --samples N`` on a file with a temperature column).

The slopes are sampled with the calibration parameters they trade off with, in the model that their
Laplace errors and the likelihood-ratio test use (:mod:`bayescal.fitting.temperature`): θ and the slopes
(and the curvature) together, from the radial residuals ``e_i`` of ``|A (r_i − b(T_i))| − F`` on the same rows.

- **Density.** ``log p = −(w n / 2) log Σ e_i²``: the Gaussian likelihood with σ integrated out under
  the prior ``1/σ``, tempered by the point fit's likelihood weight ``w`` (as the test and the Laplace
  covariance are). The prior is flat in θ and the slopes: the slopes are sampled only where the
  temperature range determines them (not *undetermined*).
- **Sampler.** emcee by :func:`bayescal.posterior.sampler.run_ensemble`, the sampler of the other
  posteriors: the walkers start from the fit with slopes, whitened by its Laplace covariance, with the
  same moves, adaptation and stop at the target effective sample size (``--ess``).
- **Summary.** ``temperature.posterior`` holds the sampler's settings and diagnostics, and for
  ``offset_slope`` (and ``offset_curvature``) the mean, sd, 94 % HDI, ess_bulk and r_hat per axis,
  and whether each HDI excludes 0.
- **Significance from the posterior.** One joint test over the 3 (or 6) slope terms, not three
  separate HDIs (three 94 % intervals would call a drift-free session significant about 17 % of
  the time): the smallest highest-density region of the posterior's normal approximation (the
  draws' mean ``μ`` and covariance ``C``) that contains 0 has probability ``1 − P(χ²_d > μᵀC⁻¹μ)``;
  the drift is significant when 0 lies outside the 99 % region, ``p < 0.01``. With ``--samples`` this
  decides ``temperature.significant`` (``decided_by: "posterior"``); the likelihood-ratio test is kept
  beside it in ``temperature.test``.
- **A chain that did not mix decides nothing.** When a slope's r_hat is above :data:`RHAT_MAX` or its
  ess_bulk below :data:`ESS_MIN` (under partial coverage, where the flat prior lets θ wander along
  the weak directions), ``test.used`` is false with the reason, and the likelihood-ratio test keeps
  deciding: more ``--samples`` may fix it.
"""

from __future__ import annotations

import numpy as np

from bayescal.draws import Draws
from bayescal.fitting.temperature import SIGNIFICANCE_P, SlopeFit, residuals
from bayescal.posterior.checks import chi2_sf
from bayescal.posterior.sampler import check_ess, run_ensemble, sampling_options
from bayescal.posterior.summary import sampler_summary, summary_stats
from bayescal.runtime import jax, jnp, to_device
from bayescal.vocabulary import ESS_DEFAULT

NAMES = ("offset_slope", "offset_curvature")
RHAT_MAX = 1.05  # unmixed (band coverage: 1.3-1.4); at 400 steps r_hat reads ~1.01 with ess_bulk 2400
ESS_MIN = 100.0  # effective draws below which a 99 % region is not read from the chain


def _log_posterior(phi, arrays, k: int, gauge: str, weight, n):
    e = residuals(phi, arrays, k, gauge)
    return -0.5 * weight * n * jnp.log(jnp.sum(e * e))


def _batch(z, mean, chol, arrays, weight, n, k: int, gauge: str):
    phis = mean[None, :] + z @ chol.T
    out = jax.vmap(lambda phi: _log_posterior(phi, arrays, k, gauge, weight, n))(phis)
    return jnp.where(jnp.isfinite(out), out, -jnp.inf)


_batch_jit = jax.jit(_batch, static_argnames=("k", "gauge"))


def sample_slopes(fit: SlopeFit, samples: int = 2000, walkers: int | None = None, seed: int = 0,
                  progress=None, ess: float | None = ESS_DEFAULT) -> tuple[dict, object]:
    """``(posterior section, the draws (:class:`~bayescal.draws.Draws`))`` of the slopes of ``fit``
    (:func:`bayescal.fitting.temperature.solve_slopes`);
    ``samples`` the most ensemble steps, stopping once every coordinate's ess_bulk reaches ``ess``."""
    samples, progress = sampling_options(samples, "iid", progress)
    arrays, k, gauge = fit.arrays, fit.k, fit.gauge
    weight, n = to_device(max(fit.weight, 1e-12)), to_device(float(fit.n))

    def log_prob_half(z, mean_j, chol_j):
        return _batch_jit(to_device(z), mean_j, chol_j, arrays, weight, n, k, gauge)

    cov = 0.5 * (fit.cov_phi + fit.cov_phi.T) + 1e-12 * np.eye(len(fit.phi))
    run = run_ensemble(log_prob_half, fit.phi, cov, samples, walkers, seed, progress, check_ess(ess))
    scale = np.asarray(arrays[4])
    p = len(fit.phi) - 3 * k
    slopes = (run.phis[..., p:] * scale[p:]).reshape(run.phis.shape[:2] + (k, 3))
    draws = {NAMES[j]: slopes[..., j, :] for j in range(k)}
    idata = Draws(draws, run.lp, {name: ["axis"] for name in draws})
    out = sampler_summary(run)
    out["density"] = ("radial residuals of the model with slopes, sigma integrated out (prior 1/sigma), tempered by "
                      "the likelihood weight; flat prior in theta and the slopes")
    stats = summary_stats(idata, tuple(draws))
    for name, entry in stats.items():
        entry = {key: np.asarray(v, dtype=float).tolist() for key, v in entry.items()}
        entry["hdi_excludes_zero"] = [bool(lo > 0 or hi < 0) for lo, hi in zip(entry["hdi_low"], entry["hdi_high"])]
        out[name] = entry
    flat = slopes.reshape(-1, 3 * k)
    mu, c = flat.mean(axis=0), np.cov(flat, rowvar=False)
    stat = float(mu @ np.linalg.solve(c, mu))
    pval = chi2_sf(stat, 3 * k)
    out["test"] = {"kind": "posterior: the highest-density region of the slopes (joint, normal approximation of the "
                           "draws) that reaches 0", "statistic": stat, "dof": 3 * k, "p_value": pval,
                   "excludes_zero_at": 1 - SIGNIFICANCE_P, "significant": bool(pval < SIGNIFICANCE_P), "used": True}
    rhat = max(max(out[name]["r_hat"]) for name in draws)
    ess_low = min(min(out[name]["ess_bulk"]) for name in draws)
    if not (rhat <= RHAT_MAX and ess_low >= ESS_MIN):
        out["test"]["used"] = False
        out["test"]["why_not"] = (f"the chain did not mix (largest r_hat {rhat:.3f}, smallest ess_bulk {ess_low:.0f}; "
                                  f"it needs r_hat <= {RHAT_MAX:g} and ess_bulk >= {ESS_MIN:g}): the likelihood-ratio "
                                  "test decides; more --samples may mix it")
    return out, idata
