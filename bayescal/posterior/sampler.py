"""The sampler: emcee from a Laplace approximation, its moves, and the damped Newton steps to the mode.

Shared by the single-sensor posterior (:class:`bayescal.posterior.problem.Problem`) and the joint
accelerometer + magnetometer one (:mod:`bayescal.pair.posterior`): :func:`run_ensemble` takes any
jitted log density of half the ensemble, :func:`newton` any function returning value, gradient and
Hessian, :func:`laplace_covariance` the Hessian at the mode. Also the checks of the sampler's
arguments (:func:`sampling_options`, :func:`check_int`), the sizes readings are padded to
(:func:`padded_size`) and emcee's import without scipy.stats (:func:`import_emcee`).

Sampling
--------
Everything runs in the normalised coordinates of :mod:`bayescal.fitting.nlls` (every
parameter of order one) with ``log σ`` as the last coordinate. The walkers
start from the least-squares optimum, moved to the posterior mode by damped
Newton steps (the two coincide when the data determine every parameter; under
partial coverage least squares runs off, so a sphere fit is tried as a second
start and the prior holds the mode), and the sampler works in coordinates
whitened by the Laplace covariance there (the inverse Hessian of the log
posterior, finite even where least squares is not). The first fifth of the
steps adapts: the coordinates are whitened again by the covariance of that
pilot, which matters where the posterior is curved. In whitened coordinates
the posterior is close to a standard normal, so the moves are not emcee's
affine-invariant stretch but an independence proposal from a multivariate t
(5 degrees of freedom) on the whitened Laplace approximation, mixed 0.7 / 0.3
with differential-evolution moves that follow the ensemble where the
approximation is poor (autocorrelation time about 3 steps on well-determined
data, against about 90 for the stretch move; ``benchmarks/bench_posterior.py``).
The log-probability is jitted and vmapped over walkers (``vectorize=True``:
emcee passes half the ensemble at a time; the independence move is split into
halves too, so one compiled shape serves both), evaluated in float64, and the
readings are padded (masked) to a few sizes so one compilation serves many
sessions. Burn-in is two autocorrelation times after the adaptation and the
thinning half of one; a chain shorter than 50 autocorrelation times (emcee's
rule) is reported with the number of steps that would suffice.
"""

from __future__ import annotations

import math
import sys
import threading
import warnings
from dataclasses import dataclass

import numpy as np

from bayescal.errors import InputError
from bayescal.linalg import floored_inverse
from bayescal.posterior.diagnostics import autocorr_time, diagnose
from bayescal.runtime import bucket, to_device

TAU_FACTOR = 50  # emcee: trust the autocorrelation time only for chains longer than 50 τ


@dataclass
class Run:
    """What one emcee run produced: draws in sensor units, and the sampler's diagnostics."""

    phis: np.ndarray  # (walkers, draws, p + 1), normalised coordinates
    lp: np.ndarray  # (walkers, draws)
    tau: np.ndarray  # per whitened coordinate, steps
    walkers: int
    steps: int
    burn: int
    thin: int
    acceptance: float
    moves: str
    mode: np.ndarray | None = None  # the posterior mode the walkers started from
    kept_steps: int = 0  # steps after adaptation: the chain whose autocorrelation time is measured
    max_steps: int = 0  # the cap (--samples N); steps is what ran
    ess_target: float | None = None  # the effective sample size the run stopped at (None: ran every step)


def run_ensemble(log_prob_half, phi, cov, steps, walkers, seed, progress, ess: float | None = None) -> Run:
    """emcee from the Laplace approximation ``N(phi, cov)`` at the mode ``phi``, in two stages.

    ``log_prob_half(z, mean, chol)`` is the (jitted, vmapped) log posterior of half the ensemble at
    whitened positions ``z`` (``phi = mean + chol z``). The first fifth of the steps (at least 50) is
    adaptation: it starts in coordinates whitened by ``cov``, then the coordinates are whitened again
    by the covariance of its second half (a curved posterior, as under partial coverage, is wider
    than its Laplace approximation). The rest is the chain that is kept, less a burn-in of two
    autocorrelation times, thinned by half the shortest one. With ``ess``, the kept chain runs in
    blocks of :data:`ESS_BLOCK` steps and stops once every coordinate's effective sample size (ess_bulk,
    and r_hat of the sampled coordinates, :func:`_run_to_ess`) reaches ``ess``, or at ``steps`` in
    all. Shared by
    :class:`~bayescal.posterior.problem.Problem` and the joint
    accelerometer + magnetometer posterior (:mod:`bayescal.pair.posterior`).
    """
    emcee = import_emcee()

    ndim = len(phi)
    walkers = _walkers(walkers, ndim)
    half = walkers // 2
    rng = np.random.default_rng(seed)
    state = np.random.RandomState(seed).get_state()
    adapt = min(max(50, steps // 5), steps // 2, ESS_ADAPT if ess else steps)
    main = steps - adapt

    mean, chol = np.asarray(phi, dtype=float), np.linalg.cholesky(0.5 * (cov + cov.T))
    positions = mean + rng.normal(size=(walkers, ndim)) @ chol.T
    accepted = 0.0
    for stage, length in (("adapt", adapt), ("main", main)):
        mean_j, chol_j = to_device(mean), to_device(chol)

        def log_prob(z, mean_j=mean_j, chol_j=chol_j):
            # always half the ensemble per call (what emcee's red-blue moves pass): one compiled shape; the numpy
            # array itself, which jit takes faster than a device array made for it
            out = [np.asarray(log_prob_half(z[i:i + half], mean_j, chol_j))
                   for i in range(0, len(z), half)]
            return np.concatenate(out)

        sampler = emcee.EnsembleSampler(walkers, ndim, log_prob, vectorize=True, moves=make_moves(emcee, MOVES))
        sampler.random_state = state
        z0 = np.linalg.solve(chol, (positions - mean).T).T
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # -inf proposals outside the prior's domain
            if stage == "main" and ess:
                length = _run_to_ess(sampler, z0, length, walkers, ess, progress)
                main = length
            else:
                sampler.run_mcmc(z0, length, progress=bool(progress))
        state = sampler.random_state
        chain = mean + sampler.get_chain() @ chol.T  # (steps, walkers, ndim)
        positions = chain[-1]
        accepted += float(np.sum(sampler.acceptance_fraction)) * length
        if stage == "adapt":
            tail = chain[length // 2:].reshape(-1, ndim)
            sample_cov = np.cov(tail, rowvar=False)
            mix = 0.9 * sample_cov + 0.1 * cov  # keep the Laplace shape where the pilot saw little
            try:
                chol = np.linalg.cholesky(0.5 * (mix + mix.T))
                mean = tail.mean(axis=0)
            except np.linalg.LinAlgError:
                pass
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a constant coordinate: 0/0, taken as "main" below
        tau = autocorr_time(sampler.get_chain())
    tau = np.where(np.isfinite(tau), tau, main)
    burn = min(int(math.ceil(2 * tau.max())), main // 2)
    thin = max(1, int(0.5 * tau.min()))
    z = sampler.get_chain(discard=burn, thin=thin)  # (draws, walkers, ndim)
    lp = sampler.get_log_prob(discard=burn, thin=thin)
    phis = mean + z @ chol.T
    return Run(np.swapaxes(phis, 0, 1), np.swapaxes(lp, 0, 1), tau, walkers, adapt + main, adapt + burn, thin,
               accepted / (walkers * (adapt + main)), describe_moves(MOVES), np.asarray(phi), main, steps, ess)


def import_emcee():
    """``emcee``, imported without scipy.stats.

    emcee's ``moves`` package imports ``scipy.stats.gaussian_kde`` for its KDE move, which bayescal never
    uses, and scipy.stats takes about 0.7 s to import: half a ``bayescal fit --samples`` start-up. emcee
    guards that import (without scipy the KDE move says it needs it), so while emcee itself is imported
    ``scipy.stats`` is marked absent (``sys.modules[name] = None``, Python's documented way); afterwards the
    KDE move is given a function that imports ``gaussian_kde`` when first called, so it still works.
    Where scipy.stats or emcee is already imported, this is the plain import. Calls from several threads
    are serialised (one lock), so none returns before the KDE move is mended; a thread importing
    scipy.stats itself during the first call's few milliseconds would see it absent.
    """
    with _EMCEE_LOCK:
        if "emcee" in sys.modules or sys.modules.get("scipy.stats") is not None:
            import emcee

            return emcee
        sys.modules["scipy.stats"] = None
        try:
            import emcee
            import emcee.moves.kde as kde
        finally:
            del sys.modules["scipy.stats"]

        def gaussian_kde(*args, **kwargs):
            from scipy.stats import gaussian_kde as real

            return real(*args, **kwargs)

        if kde.gaussian_kde is None:
            kde.gaussian_kde = gaussian_kde
        return emcee


_EMCEE_LOCK = threading.Lock()


ESS_BLOCK = 100  # steps between effective-sample-size checks
ESS_MARGIN = 1.25  # the smallest ess_bulk (over the sampled coordinates) must exceed the target by this
RHAT_STOP = 1.008  # and the largest r_hat be below this (the report warns above 1.01)
ESS_ADAPT = 200  # adaptation steps at most when stopping at a target ESS
ESS_MIN_TAUS = 50  # and the kept chain at least this many autocorrelation times (emcee's advice for τ itself)


def _run_to_ess(sampler, z0, cap, walkers, ess, progress) -> int:
    """Run ``sampler`` from ``z0`` in blocks until the rank-normalised ess_bulk of every coordinate
    (the walkers as chains, after a burn-in of two autocorrelation times) reaches ``ess`` × the margin
    and its r_hat is below :data:`RHAT_STOP`, or for ``cap`` steps. Returns the steps run."""
    done = 0
    state = z0
    while done < cap:
        block = min(ESS_BLOCK, cap - done)
        state = sampler.run_mcmc(state, block, progress=bool(progress))
        done += block
        tau = autocorr_time(sampler.get_chain())
        if not np.all(np.isfinite(tau)) or done < ESS_MIN_TAUS * float(tau.max()):
            continue
        burn = min(int(math.ceil(2 * float(tau.max()))), done // 2)
        chains = sampler.get_chain(discard=burn).transpose(2, 1, 0)  # (ndim, walkers as chains, draws)
        e, rh = diagnose(chains)
        if np.all(np.isfinite(e)) and np.min(e) >= ESS_MARGIN * ess and np.max(rh) < RHAT_STOP:
            break
    return done


# Moves, in whitened coordinates where the posterior is close to N(0, I): an independence proposal from a
# Student-t centred on the Laplace approximation (near-independent draws when the approximation is good),
# mixed with differential-evolution moves, which follow the ensemble when it is not (partial coverage).
MOVES = (("independence", 0.7), ("de", 0.3))
INDEPENDENCE_DF = 5.0


def make_moves(emcee, spec):
    """emcee moves with weights from ``spec`` (pairs like :data:`MOVES`: ``independence``, ``de``, ``de-snooker``,
    ``stretch``)."""
    out = []
    for name, weight in spec:
        if name == "independence":
            out.append((emcee.moves.MHMove(_t_independence_proposal), weight))
        elif name == "de":
            out.append((emcee.moves.DEMove(), weight))
        elif name == "de-snooker":
            out.append((emcee.moves.DESnookerMove(), weight))
        elif name == "stretch":
            out.append((emcee.moves.StretchMove(), weight))
        else:
            raise ValueError(f"unknown move {name!r}")
    return out


def describe_moves(spec) -> str:
    """``spec`` in words, for ``posterior["moves"]``."""
    return " + ".join(f"{name} {weight:g}" for name, weight in spec) + " (whitened coordinates)"


def _t_independence_proposal(coords, random):
    """Independent multivariate-t draws (``INDEPENDENCE_DF``) and the MH log proposal ratio ``ln q(x) − ln q(x')``."""
    k, d = coords.shape
    nu = INDEPENDENCE_DF
    z = random.randn(k, d) / np.sqrt(random.chisquare(nu, size=(k, 1)) / nu)

    def logq(x):
        return -0.5 * (nu + d) * np.log1p(np.sum(x * x, axis=1) / nu)

    return z, logq(coords) - logq(z)


DECREMENT_TOL = 1e-12  # gᵀH⁻¹g at which Newton stops: within 1e-6 posterior sd of the mode


def _decrement(g, h) -> float:
    try:
        return float(g @ np.linalg.solve(h, g)) if np.all(np.isfinite(h)) else np.inf
    except np.linalg.LinAlgError:
        return np.inf


def newton(fun, phi, max_iter):
    """Damped Newton (Levenberg-style, on the diagonal of the Hessian) minimising ``fun`` from ``phi``.

    ``fun(phi)`` returns ``(value, gradient, Hessian)``; returns ``(phi, value)`` at the end, value
    ``inf`` when ``fun`` is not finite at the start.
    """
    f, g, h = fun(phi)
    if not np.isfinite(f):
        return phi, np.inf
    lam = 1e-3
    for _ in range(max_iter):
        if 0 <= _decrement(g, h) < DECREMENT_TOL:  # converged (a saddle gives a negative decrement)
            break
        d = np.abs(np.diag(h)) + 1e-12
        try:
            step = -np.linalg.solve(h + lam * np.diag(d), g)
        except np.linalg.LinAlgError:
            lam *= 10
            continue
        f_new, g_new, h_new = fun(phi + step)
        if np.isfinite(f_new) and f_new <= f:
            small = abs(f - f_new) < 1e-12 * (1 + abs(f)) and np.max(np.abs(step)) < 1e-9
            phi, f, g, h = phi + step, f_new, g_new, h_new
            lam = max(lam / 3, 1e-12)
            if small or np.max(np.abs(step)) < 1e-12:
                break
        else:
            lam *= 4
            if lam > 1e12:
                break
    return phi, f


def padded_size(n: int) -> int:
    """``n`` rounded up to 2^k or 1.5·2^k (at least 64): one compiled program serves many session sizes. Above
    2^16 readings, to a multiple of 2^(⌊log₂ n⌋ − 2) (four sizes an octave, all multiples of the Hessian's block,
    :data:`~bayescal.posterior.likelihood.HESSIAN_CHUNK`): 10⁵ readings are padded to 114 688, not 131 072."""
    if n <= 1 << 16:
        return bucket(n, 64)
    unit = 1 << (int(n).bit_length() - 3)
    return -(-n // unit) * unit


def laplace_covariance(h) -> np.ndarray:
    """The inverse of the Hessian ``h`` of the negative log posterior at the mode (symmetrised), its eigenvalues
    floored at 1e-12 of the largest (or of 1): finite even where the data leave directions undetermined."""
    return floored_inverse(h, 1e-12)


def steps_needed(run) -> int:
    """``--samples`` for a kept chain of 50 autocorrelation times (emcee's rule), adaptation included."""
    kept = TAU_FACTOR * float(np.max(run.tau))
    return int(math.ceil(max(kept + 50, 1.25 * kept)))


def _walkers(walkers, ndim):
    """The walker count: default ``max(16, 2 ndim + 4)``, at least ``2 ndim + 2``, rounded up to even."""
    if walkers is None:
        walkers = max(16, 2 * ndim + 4)
    walkers = check_int(walkers, "walkers", 2 * ndim + 2)
    return walkers + (walkers % 2)


def check_int(value, name, minimum):
    """``value`` as an int, or :class:`~bayescal.errors.InputError` naming the option ``--name``: a whole number
    (not a bool) of at least ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"--{name} must be a whole number, not {value!r}")
    if value < minimum:
        raise InputError(f"--{name} must be at least {minimum}, not {value}")
    return int(value)


def check_ess(ess) -> float | None:
    """``ess`` checked: None or 0 (run every step), else a number of effective samples of at least 20."""
    if ess is None or ess == 0:
        return None
    if isinstance(ess, bool) or not isinstance(ess, (int, float)) or not math.isfinite(ess) or ess < 20:
        raise ValueError(f"ess must be 0 (no early stop) or a number of at least 20, not {ess!r}")
    return float(ess)


def sampling_options(samples, dependence, progress):
    """``(samples, progress)`` checked: ``samples`` a whole number of at least 20 steps, ``dependence``
    ``"auto"`` or ``"iid"``; ``progress`` None becomes whether stdout is a terminal."""
    samples = check_int(samples, "samples", 20)
    if dependence not in ("auto", "iid"):
        raise ValueError(f"dependence must be 'auto' or 'iid', not {dependence!r}")
    if progress is None:
        progress = bool(getattr(sys.stdout, "isatty", lambda: False)())
    return samples, progress
