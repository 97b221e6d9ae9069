"""Posterior of every calibration parameter and the noise, sampled with emcee; ArviZ's summaries and significance.

``sample(cal, readings, samples=N)`` fills a :class:`~bayescal.calibration.Calibration`
from :func:`bayescal.fit` in place (``bayescal.fit(..., samples=N)`` calls it):

- ``cal.posterior``: sampler settings, autocorrelation time, the
  likelihood actually used, the priors, and for ``offset``, ``scale``,
  ``misalignment``, ``matrix`` (same shapes as the values) and ``sigma`` the
  ``mean``, ``sd``, ``hdi_low``, ``hdi_high`` (94 %), ``ess_bulk`` and ``r_hat``;
- ``cal.significance``: per offset and coupling term whether the 94 %
  HDI excludes 0 and the posterior probability of its sign; PSIS-LOO of the
  chosen model against ``diagonal`` (the paper's model);
- ``cal.draws``: the ArviZ ``xarray.DataTree``, built when first read (in memory only; ``cal.summary()`` renders the
  posterior's table and sentences from ``posterior`` and ``significance``).

The calibration's own values stay the point fit's: by default the posterior mode of the same
density (:mod:`bayescal.fitting.pointfit`), from which the walkers start.

The pieces, one module each:

- :mod:`bayescal.posterior.likelihood`: the log posterior and likelihood (the distance to the
  ellipsoid, Gaussian or Student-t), pointwise terms, the compiled functions;
- :mod:`bayescal.posterior.problem`: :class:`~bayescal.posterior.problem.Problem`, the data and
  settings of one posterior, its mode, Laplace approximation, model checks and chain;
- :mod:`bayescal.posterior.sampler`: emcee from the Laplace approximation, its moves, damped Newton;
- :mod:`bayescal.posterior.checks`: the model checks that keep the intervals honest on real data;
- :mod:`bayescal.posterior.summary`: ArviZ summaries, what the prior holds, the report, the chain file;
- :mod:`bayescal.posterior.significance`: HDI and sign of each term, PSIS-LOO against ``diagonal``;
- :mod:`bayescal.posterior.priors`: the weakly informative priors.

The command-line options (``bayescal fit --samples N ...``) are :mod:`bayescal.cli.posterior_options`.
"""

from __future__ import annotations

import numpy as np

from bayescal.posterior import priors as _priors
from bayescal.posterior.problem import Problem
from bayescal.posterior.sampler import check_ess, sampling_options
from bayescal.posterior.significance import compare_diagonal, significance, significance_sentences
from bayescal.posterior.summary import save_chain, summarise, to_datatree
from bayescal.vocabulary import ESS_DEFAULT


def sample(cal, readings, samples: int = 2000, walkers: int | None = None, robust: bool = False, prior=None,
           seed: int = 0, progress=None, chain=None, dependence: str = "auto", compare: bool = True,
           ess: float | None = ESS_DEFAULT):
    """Sample the posterior of ``cal``'s parameters from ``readings`` and fill ``cal`` in place (returned too).

    ``samples`` is the most ensemble steps (each walker takes that many); with ``ess`` (default
    :data:`~bayescal.vocabulary.ESS_DEFAULT`, 400) the chain stops sooner, once every
    coordinate's effective sample size reaches it; ``ess=None`` or 0 runs all ``samples`` steps.
    ``walkers`` defaults to twice the number of dimensions plus 4 (24 for 9 parameters and σ).
    ``prior``: None (defaults), a dict of settings, a :class:`~bayescal.posterior.priors.Prior`
    or the path of a TOML/JSON file (:mod:`bayescal.posterior.priors`). ``progress``:
    None shows a bar only when stdout is a terminal. ``chain``: a path to save
    the samples as netCDF (``.nc``) through ArviZ. ``dependence``: ``"auto"``
    (the two model checks of :mod:`bayescal.posterior.checks`) or ``"iid"``. ``compare``:
    also sample the ``diagonal`` model and compare by PSIS-LOO.
    """
    samples, progress = sampling_options(samples, dependence, progress)
    r = np.asarray(readings, dtype=float)
    pr = _priors.resolve(_priors.prior_for(cal.sensor, prior), r, cal.field)
    kind = "student-t" if robust else "gaussian"

    prob = Problem.build(r, cal.field, cal.model, pr, kind)
    phi_iid = prob.find_mode(prob.starts(cal.theta))
    checks = prob.check_dependence(phi_iid) if dependence == "auto" else {"applied": False}
    phi = prob.find_mode([phi_iid]) if checks["applied"] else phi_iid
    run = prob.run_emcee(phi, samples, walkers, seed, progress, check_ess(ess))

    draws = to_datatree(prob, run)
    post = summarise(draws, prob, run, checks)
    sig = significance(draws, prob, post)
    if compare and prob.gauge != "diagonal":
        sig["loo"] = compare_diagonal(prob, run, samples, seed)
    sig["sentences"] = significance_sentences(sig, prob.gauge)

    cal.posterior, cal.significance, cal.draws = post, sig, draws  # the DataTree is built when cal.draws is read
    if chain:
        save_chain(draws, chain)
    return cal
