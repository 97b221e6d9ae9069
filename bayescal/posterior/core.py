"""Posterior of every calibration parameter and the noise, sampled with emcee; summaries and significance with ArviZ.

``sample(cal, readings, samples=N)`` fills a :class:`~bayescal.calibration.Calibration`
from :func:`bayescal.fit` in place (``bayescal.fit(..., samples=N)`` calls it):

- ``cal.extra["posterior"]``: sampler settings, autocorrelation time, the
  likelihood actually used, the priors, and for ``offset``, ``scale``,
  ``misalignment``, ``matrix`` (same shapes as the values) and ``sigma`` the
  ``mean``, ``sd``, ``hdi_low``, ``hdi_high`` (94 %), ``ess_bulk`` and ``r_hat``;
- ``cal.extra["significance"]``: per offset and coupling term whether the 94 %
  HDI excludes 0 and the posterior probability of its sign; PSIS-LOO of the
  chosen model against ``diagonal`` (the paper's model);
- ``cal.extra["_idata"]``: the ArviZ ``xarray.DataTree`` (in memory only);
- ``cal.extra["_report_lines"]``: the table and sentences for ``cal.summary()``.

The calibration's own values stay the point fit's: by default the posterior mode of the same
density (:mod:`bayescal.fitting.pointfit`), from which the walkers start.

Model
-----
``e_i = |A(θ)(r_i − b)| − F``. The likelihood is Gaussian with unknown σ, or
Student-t with ``nu`` = 4 (``robust=True``) for outliers such as motion during
an accelerometer capture, on the radial residual expressed in reading units,
``d_i = e_i / |Aᵀ ĉ_i|`` (ĉ the calibrated direction): to first order the
distance of the reading from the ellipsoid. On ``e_i`` itself an unknown σ
lets the posterior shrink the noise by compressing ``A`` along the covered
direction, and under partial coverage it runs off exactly like least squares;
with ``d_i`` the metric does not depend on θ. Where ``A`` is a multiple of a
rotation the two are the same up to that multiple. σ is reported in field
units. Priors: :mod:`bayescal.posterior.priors`.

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
import os
import sys
import warnings
from dataclasses import dataclass, field as dc_field
from functools import partial

import numpy as np

from bayescal import model as _model
from bayescal.errors import InputError

CI_PROB = 0.94
RHAT_MAX = 1.01
ESS_MIN = 400
TAU_FACTOR = 50  # emcee: trust the autocorrelation time only for chains longer than 50 τ
BLOCKS = 10  # batch means
LJUNG_BOX_LAGS = 10
ALPHA = 0.01  # level of both model checks
LR_CRIT = 6.635  # χ²₁ 99 %
LOO_DRAWS = 240  # draws used for PSIS-LOO (memory and time: draws × n)
LOO_MAX_ROWS = 20000  # ... and at most this many (evenly spaced) readings
PRIOR_DOMINATED = 0.5  # posterior sd above this fraction of the prior sd: "from the prior"
PRIOR_SHARE = 0.5  # ... or the prior carries more than this fraction of the posterior precision


# ---------------------------------------------------------------------------
# public entry point
# ---------------------------------------------------------------------------

def sample(cal, readings, samples: int = 2000, walkers: int | None = None, robust: bool = False, prior=None,
           seed: int = 0, progress=None, chain=None, dependence: str = "auto", compare: bool = True):
    """Sample the posterior of ``cal``'s parameters from ``readings`` and fill ``cal`` in place (returned too).

    ``samples`` is the number of ensemble steps (each walker takes that many);
    ``walkers`` defaults to twice the number of dimensions plus 4 (24 for 9 parameters and σ).
    ``prior``: None (defaults), a dict of settings, a :class:`~bayescal.posterior.priors.Prior`
    or the path of a TOML/JSON file (:mod:`bayescal.posterior.priors`). ``progress``:
    None shows a bar only when stdout is a terminal. ``chain``: a path to save
    the samples as netCDF (``.nc``) through ArviZ. ``dependence``: ``"auto"``
    (the two model checks of the module docstring) or ``"iid"``. ``compare``:
    also sample the ``diagonal`` model and compare by PSIS-LOO.
    """
    from bayescal.posterior import priors as _priors

    samples = _check_int(samples, "samples", 20)
    if dependence not in ("auto", "iid"):
        raise ValueError(f"dependence must be 'auto' or 'iid', not {dependence!r}")
    r = np.asarray(readings, dtype=float)
    pr = _priors.resolve(_priors.prior_for(cal.sensor, prior), r, cal.field)
    kind = "student-t" if robust else "gaussian"
    if progress is None:
        progress = bool(getattr(sys.stdout, "isatty", lambda: False)())

    prob = Problem.build(r, cal.field, cal.model, pr, kind)
    phi_iid = prob.find_mode(prob.starts(cal.theta))
    checks = prob.check_dependence(phi_iid) if dependence == "auto" else {"applied": False}
    phi = prob.find_mode([phi_iid]) if checks["applied"] else phi_iid
    run = prob.run_emcee(phi, samples, walkers, seed, progress)

    idata = to_datatree(prob, run)
    post = summarise(idata, prob, run, checks)
    sig = significance(idata, prob, post)
    if compare and prob.gauge != "diagonal":
        sig["loo"] = compare_diagonal(prob, run, samples, seed)
    sig["sentences"] = _significance_sentences(sig, prob.gauge)

    cal.extra["posterior"] = post
    cal.extra["significance"] = sig
    cal.extra["_idata"] = idata
    lines = report_lines(cal, post, sig)
    base = list(cal.extra.get("_report_lines", []))
    previous = cal.extra.get("_posterior_lines", [])
    if previous and base[-len(previous):] == previous:  # sampled again: replace, do not repeat
        base = base[:-len(previous)]
    cal.extra["_report_lines"] = base + lines
    cal.extra["_posterior_lines"] = lines
    if chain:
        save_chain(idata, chain)
    return cal


# ---------------------------------------------------------------------------
# the log posterior (jax)
# ---------------------------------------------------------------------------

def _log_post(phi, a, gauge: str, kind: str):
    """``log p(θ', log σ | r)`` in normalised coordinates; ``a`` holds the data and settings as arrays."""
    import jax.numpy as jnp

    from bayescal.posterior import priors as _priors

    p = phi.shape[0] - 1
    th_n, log_s = phi[:p], phi[p]
    theta = a["shift"] + a["diag"] * th_n
    lp = _priors.log_density(theta, gauge, a["prior"])
    ll = _log_lik(th_n, log_s, a, gauge, kind)
    out = lp + a["w"] * ll
    return jnp.where(jnp.isfinite(out), out, -jnp.inf)


def _log_lik(th_n, log_s, a, gauge, kind):
    import jax.numpy as jnp
    from jax.scipy.special import gammaln

    m = a["mask"]  # 1 for readings, 0 for the rows that pad n up to a compiled size
    d = distances(th_n, a["r"], gauge) * m
    n = a["n"]
    s2 = jnp.exp(2 * log_s)
    if kind == "gaussian":
        # Σ = σ² I + s² B Bᵀ with B = Φ V (orthogonal columns, squared norms g): Woodbury
        bt = a["phi_v"].T @ d
        quad = (d @ d - jnp.sum(bt ** 2 * a["s2d"] / (s2 + a["s2d"] * a["g_eig"]))) / s2
        logdet = n * jnp.log(s2) + jnp.sum(jnp.log1p(a["s2d"] * a["g_eig"] / s2))
        return -0.5 * (quad + logdet)
    nu = a["nu"]
    c = gammaln((nu + 1) / 2) - gammaln(nu / 2) - 0.5 * jnp.log(nu * jnp.pi)
    return n * c - n * log_s - 0.5 * (nu + 1) * jnp.sum(m * jnp.log1p(d * d / (nu * s2)))


def distances(th_n, r, gauge, xp=None):
    """Radial residuals in reading units: ``e_i / |Aᵀ ĉ_i|``, ``e_i = |A(r_i − b)| − F`` (normalised, F = 1).

    To first order this is the distance from the reading to the ellipsoid ``|A(r − b)| = F`` (Sampson's
    distance), so the noise is measured in a metric that does not depend on ``θ``. On the residual
    ``e`` itself an unknown σ would let the posterior shrink the noise by compressing ``A`` along the
    covered direction, and it runs off under partial coverage exactly like least squares. Where ``A``
    is close to a multiple of a rotation the two agree up to the constant factor.
    """
    if xp is None:
        import jax.numpy as xp
    a = _model.matrix(th_n, gauge, xp)
    # written out element by element: about twice as fast under vmap as small matrix products
    x, y, z = r[:, 0] - th_n[0], r[:, 1] - th_n[1], r[:, 2] - th_n[2]
    c0 = a[0, 0] * x + a[0, 1] * y + a[0, 2] * z
    c1 = a[1, 0] * x + a[1, 1] * y + a[1, 2] * z
    c2 = a[2, 0] * x + a[2, 1] * y + a[2, 2] * z
    norm = xp.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    g0 = c0 * a[0, 0] + c1 * a[1, 0] + c2 * a[2, 0]
    g1 = c0 * a[0, 1] + c1 * a[1, 1] + c2 * a[2, 1]
    g2 = c0 * a[0, 2] + c1 * a[1, 2] + c2 * a[2, 2]
    return (norm - 1.0) * norm / xp.sqrt(g0 * g0 + g1 * g1 + g2 * g2)  # |Aᵀĉ| = |Aᵀc| / |c|


def _pointwise(phi, a, gauge, kind):
    """Per-reading log-likelihood (times the weight ``w``) for PSIS-LOO.

    With the discrepancy term the readings are not independent; each reading is
    scored on its distance minus the discrepancy's conditional mean.
    """
    import jax.numpy as jnp
    from jax.scipy.special import gammaln

    p = phi.shape[0] - 1
    th_n, log_s = phi[:p], phi[p]
    d = distances(th_n, a["r"], gauge) * a["mask"]
    s2 = jnp.exp(2 * log_s)
    if kind == "gaussian":
        bt = a["phi_v"].T @ d
        coef = a["s2d"] / (s2 + a["s2d"] * a["g_eig"])
        d = d - a["phi_v"] @ (coef * bt)
        ll = -0.5 * (jnp.log(2 * jnp.pi * s2) + d * d / s2)
    else:
        nu = a["nu"]
        ll = (gammaln((nu + 1) / 2) - gammaln(nu / 2) - 0.5 * jnp.log(nu * jnp.pi * s2)
              - 0.5 * (nu + 1) * jnp.log1p(d * d / (nu * s2)))
    return a["w"] * ll * a["mask"]


def _jax():
    import jax

    from bayescal.fitting import nlls  # noqa: F401  (float64 on)

    return jax


def _compiled():
    """The jitted functions, built once per process."""
    jax = _jax()
    import jax.numpy as jnp

    @partial(jax.jit, static_argnames=("gauge", "kind"))
    def batch(z, mean, chol, a, gauge, kind):
        """The log posterior of walkers at whitened ``z``, in float64 like everything else (float32 would be
        about twice as fast on a CPU, but its rounding in a sum over 10⁵ readings reaches the size of the
        differences the sampler's accept/reject step compares)."""
        phis = mean[None, :] + z @ chol.T
        return jax.vmap(lambda ph: _log_post(ph, a, gauge, kind))(phis)

    @partial(jax.jit, static_argnames=("gauge", "kind"))
    def value_grad_hess(phi, a, gauge, kind):
        f = lambda ph: -_log_post(ph, a, gauge, kind)  # noqa: E731
        return f(phi), jax.grad(f)(phi), jax.hessian(f)(phi)

    @partial(jax.jit, static_argnames=("gauge", "kind"))
    def pointwise(phis, a, gauge, kind):
        return jax.vmap(lambda ph: _pointwise(ph, a, gauge, kind))(phis)

    @partial(jax.jit, static_argnames=("gauge", "kind"))
    def scores(th_n, log_s, a, gauge, kind):
        """Per-reading score ∂ℓ_i/∂θ' of the unweighted log-likelihood (n × p)."""
        def pw(t):
            return _pointwise(jnp.concatenate([t, log_s[None]]), {**a, "w": jnp.ones_like(a["w"])}, gauge, kind)

        return jax.jacfwd(pw)(th_n)

    @partial(jax.jit, static_argnames=("gauge",))
    def prior_hess(th_n, shift, diag, prior, gauge):
        from bayescal.posterior import priors as _priors

        return -jax.hessian(lambda t: _priors.log_density(shift + diag * t, gauge, prior))(th_n)

    return {"batch": batch, "vgh": value_grad_hess, "pointwise": pointwise, "scores": scores,
            "prior_hess": prior_hess}


_FUNCS = {}


def _fn(name):
    if not _FUNCS:
        _FUNCS.update(_compiled())
    return _FUNCS[name]


# ---------------------------------------------------------------------------
# one posterior problem
# ---------------------------------------------------------------------------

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


@dataclass
class Problem:
    """Data, gauge, prior and likelihood settings of one posterior, in normalised coordinates."""

    r: np.ndarray
    field: float
    gauge: str
    prior: object
    kind: str
    norm: object
    args: dict
    n: int
    p: int
    checks: dict = dc_field(default_factory=dict)

    @classmethod
    def build(cls, readings, field, gauge, prior, kind, w=1.0, basis=None, s2d=0.0):
        import jax.numpy as jnp

        from bayescal.fitting import nlls
        from bayescal.posterior import priors as _priors

        norm = nlls.Normaliser.of(readings, field)
        rn = norm.readings(readings)
        n = len(rn)
        p = _model.n_params(gauge)
        size = padded_size(n)
        a = {
            "r": jnp.asarray(np.concatenate([rn, np.repeat(rn[:1], size - n, axis=0)])),
            "mask": jnp.asarray(np.concatenate([np.ones(n), np.zeros(size - n)])),
            "n": jnp.asarray(float(n)),
            "shift": jnp.asarray(norm.shift(gauge)),
            "diag": jnp.asarray(norm.diag(gauge)),
            "prior": {k: jnp.asarray(v) for k, v in _priors.params(prior).items()},
            "w": jnp.asarray(float(w)),
            "nu": jnp.asarray(float(prior.nu)),
        }
        prob = cls(np.asarray(readings, dtype=float), float(field), gauge, prior, kind, norm, a, n, p)
        prob.set_discrepancy(basis, s2d)
        return prob

    def set_discrepancy(self, basis, s2d):
        import jax.numpy as jnp

        if basis is None or s2d <= 0:
            basis, s2d = np.zeros((self.n, 1)), 0.0
        g, v = np.linalg.eigh(basis.T @ basis)
        size = int(self.args["mask"].shape[0])
        self.args["phi_v"] = jnp.asarray(np.concatenate([basis @ v, np.zeros((size - self.n, basis.shape[1]))]))  # Φ V: columns orthogonal, squared norms g
        self.args["g_eig"] = jnp.asarray(np.clip(g, 0, None))
        self.args["s2d"] = jnp.asarray(float(s2d))

    # -- coordinates ---------------------------------------------------------
    def to_phi(self, theta, sigma):
        """``(θ', log σ')``: σ' is the noise in normalised reading units, σ (field units) divided by the gain."""
        th_n = self.norm.to_normalised(theta, self.gauge)
        return np.concatenate([th_n, [math.log(max(sigma, 1e-300) / self.field) - np.log(self._gain(th_n))]])

    def _gain(self, th_n):
        """``|det A'|^{1/3}``: calibrated units per normalised reading unit, on average over directions."""
        t = np.asarray(th_n, dtype=float)
        if self.gauge == "symmetric":
            a0, a1, a2, a3, a4, a5 = (t[..., 3 + i] for i in range(6))
            det = a0 * (a3 * a5 - a4 * a4) - a1 * (a1 * a5 - a4 * a2) + a2 * (a1 * a4 - a3 * a2)
        else:
            det = 1.0 / np.prod(t[..., 3:6], axis=-1)
        return np.cbrt(np.abs(det))

    def theta_of(self, phis):
        phis = np.asarray(phis)
        return np.asarray(self.norm.shift(self.gauge)) + np.asarray(self.norm.diag(self.gauge)) * phis[..., :self.p]

    def sigma_of(self, phis):
        """σ in field units: the noise per reading in calibrated units."""
        phis = np.asarray(phis)
        return self.field * np.exp(phis[..., self.p]) * self._gain(phis[..., :self.p])

    # -- mode and Laplace ----------------------------------------------------
    def starts(self, theta_ls):
        """Starting points for the mode: the least-squares optimum, and a sphere fit (in case that one ran off)."""
        from bayescal.fitting import ols

        out = []
        thetas = []
        if theta_ls is not None and np.all(np.isfinite(theta_ls)):
            thetas.append(np.asarray(theta_ls, dtype=float))
        try:
            c, radius = ols.sphere_fit(self.r)
            thetas.append(_model.theta_from(c, np.eye(3) * self.field / max(radius, 1e-300), self.gauge))
        except (ValueError, np.linalg.LinAlgError):
            pass
        for th in thetas:
            e = _model.residuals(th, self.r, self.field, self.gauge, np)
            sigma = float(np.sqrt(np.mean(e * e))) if np.all(np.isfinite(e)) else self.field
            out.append(self.to_phi(th, max(sigma, 1e-6 * self.field)))
        return out

    def log_post_whitened(self, z, mean, chol) -> np.ndarray:
        """The log posterior at ``phi = mean + chol z`` for each row of ``z`` (one compiled call per shape)."""
        import jax.numpy as jnp

        return np.asarray(_fn("batch")(jnp.asarray(z), jnp.asarray(mean), jnp.asarray(chol), self.args, self.gauge,
                                       self.kind))

    def neg_log_post(self, phi):
        f, g, h = _fn("vgh")(phi, self.args, self.gauge, self.kind)
        return float(f), np.asarray(g), np.asarray(h)

    def find_mode(self, starts, max_iter: int = 200):
        """Damped Newton on the log posterior from each start; the best mode."""
        best = None
        for phi0 in starts:
            phi, f = _newton(self.neg_log_post, np.asarray(phi0, dtype=float), max_iter)
            if np.isfinite(f) and (best is None or f < best[1]):
                best = (phi, f)
        if best is None:
            raise InputError("the posterior has no finite mode from any start",
                             hint="check the readings, or widen the prior (--prior)")
        return best[0]

    def laplace(self, phi):
        _, _, h = self.neg_log_post(phi)
        h = 0.5 * (h + h.T)
        w, v = np.linalg.eigh(h)
        floor = max(w.max(), 1.0) * 1e-12
        w = np.where(w > floor, w, floor)
        return (v / w) @ v.T

    # -- model checks (module docstring, "Honest on real data") --------------
    def check_dependence(self, phi):
        """Discrepancy and time-correlation checks at the i.i.d. mode; updates the likelihood settings."""
        th_n, log_s = phi[:self.p], phi[self.p]
        theta = self.theta_of(phi)
        e = np.asarray(distances(th_n, self.norm.readings(self.r), self.gauge, np))
        out = {"applied": False, "discrepancy_sd": 0.0, "weight": 1.0}
        basis, s2d = None, 0.0
        if self.kind == "gaussian":
            c = _model.apply(self.r, theta[:3], _model.matrix(theta, self.gauge, np))
            u = c / np.linalg.norm(c, axis=1, keepdims=True)
            basis = harmonics3(u)
            s2d, lr = discrepancy_ml(e, basis)
            out["discrepancy_lr"] = lr
            if lr > LR_CRIT:
                out["discrepancy_sd"] = math.sqrt(s2d)
                out["applied"] = True
                self.set_discrepancy(basis, s2d)
            else:
                s2d = 0.0
        # residuals with the discrepancy's conditional mean removed
        if s2d > 0:
            s2 = math.exp(2 * log_s)
            coef = np.linalg.solve(s2 / s2d * np.eye(basis.shape[1]) + basis.T @ basis, basis.T @ e)
            e_rest = e - basis @ coef
        else:
            e_rest = e
        q, pval = ljung_box(e_rest, LJUNG_BOX_LAGS)
        out["ljung_box_q"], out["ljung_box_p"] = q, pval
        if pval < ALPHA:
            import jax.numpy as jnp

            g = np.asarray(_fn("scores")(jnp.asarray(th_n), jnp.asarray(log_s), self.args, self.gauge, self.kind))
            a = self.args
            h_pri = np.asarray(_fn("prior_hess")(jnp.asarray(th_n), a["shift"], a["diag"], a["prior"], self.gauge))
            h_lik = self.neg_log_post(phi)[2][:self.p, :self.p] - h_pri  # the weight is still 1 here
            ratio = batch_means_ratio(g[:self.n], h_lik, h_pri, BLOCKS)
            out["variance_ratio"] = ratio.tolist()
            r_max = float(np.max(ratio))
            if r_max > 1:
                out["weight"] = 1.0 / r_max
                out["applied"] = True
                self.args["w"] = jnp.asarray(out["weight"])
        out["n_eff"] = out["weight"] * self.n
        self.checks = out
        return out

    # -- sampling ------------------------------------------------------------
    def run_emcee(self, phi, steps, walkers, seed, progress) -> Run:
        """emcee from the Laplace approximation at the mode ``phi`` (:func:`run_ensemble`)."""
        batch = _fn("batch")
        args, gauge, kind = self.args, self.gauge, self.kind

        def log_prob_half(z, mean_j, chol_j):
            return batch(z, mean_j, chol_j, args, gauge, kind)

        return run_ensemble(log_prob_half, phi, self.laplace(phi), steps, walkers, seed, progress)

    def pointwise(self, phis, chunk: int = 64):
        """Per-reading log-likelihood for draws ``phis`` (k, p + 1) -> (k, n), in chunks of one compiled size."""
        import jax.numpy as jnp

        phis = np.asarray(phis)
        out = []
        for start in range(0, len(phis), chunk):
            part = phis[start:start + chunk]
            padded = np.concatenate([part, np.repeat(part[:1], chunk - len(part), axis=0)])
            ll = np.asarray(_fn("pointwise")(jnp.asarray(padded), self.args, self.gauge, self.kind))
            out.append(ll[:len(part), :self.n])
        return np.concatenate(out)


def run_ensemble(log_prob_half, phi, cov, steps, walkers, seed, progress) -> Run:
    """emcee from the Laplace approximation ``N(phi, cov)`` at the mode ``phi``, in two stages.

    ``log_prob_half(z, mean, chol)`` is the (jitted, vmapped) log posterior of half the ensemble at
    whitened positions ``z`` (``phi = mean + chol z``). The first fifth of the steps (at least 50) is
    adaptation: it starts in coordinates whitened by ``cov``, then the coordinates are whitened again
    by the covariance of its second half (a curved posterior, as under partial coverage, is wider
    than its Laplace approximation). The rest is the chain that is kept, less a burn-in of two
    autocorrelation times, thinned by half the shortest one. Shared by :class:`Problem` and the joint
    accelerometer + magnetometer posterior (:mod:`bayescal.pair.posterior`).
    """
    import emcee
    import jax.numpy as jnp

    ndim = len(phi)
    walkers = _walkers(walkers, ndim)
    half = walkers // 2
    rng = np.random.default_rng(seed)
    state = np.random.RandomState(seed).get_state()
    adapt = min(max(50, steps // 5), steps // 2)
    main = steps - adapt

    mean, chol = np.asarray(phi, dtype=float), np.linalg.cholesky(0.5 * (cov + cov.T))
    positions = mean + rng.normal(size=(walkers, ndim)) @ chol.T
    accepted = 0.0
    for stage, length in (("adapt", adapt), ("main", main)):
        mean_j, chol_j = jnp.asarray(mean), jnp.asarray(chol)

        def log_prob(z, mean_j=mean_j, chol_j=chol_j):
            # always half the ensemble per call (what emcee's red-blue moves pass): one compiled shape
            out = [np.asarray(log_prob_half(jnp.asarray(z[i:i + half]), mean_j, chol_j))
                   for i in range(0, len(z), half)]
            return np.concatenate(out)

        sampler = emcee.EnsembleSampler(walkers, ndim, log_prob, vectorize=True, moves=make_moves(emcee, MOVES))
        sampler.random_state = state
        z0 = np.linalg.solve(chol, (positions - mean).T).T
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # -inf proposals outside the prior's domain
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
        tau = np.asarray(sampler.get_autocorr_time(tol=0, quiet=True), dtype=float)
    tau = np.where(np.isfinite(tau), tau, main)
    burn = min(int(math.ceil(2 * tau.max())), main // 2)
    thin = max(1, int(0.5 * tau.min()))
    z = sampler.get_chain(discard=burn, thin=thin)  # (draws, walkers, ndim)
    lp = sampler.get_log_prob(discard=burn, thin=thin)
    phis = mean + z @ chol.T
    return Run(np.swapaxes(phis, 0, 1), np.swapaxes(lp, 0, 1), tau, walkers, steps, adapt + burn, thin,
               accepted / (walkers * steps), describe_moves(MOVES), np.asarray(phi), main)


# Moves, in whitened coordinates where the posterior is close to N(0, I): an independence proposal from a
# Student-t centred on the Laplace approximation (near-independent draws when the approximation is good),
# mixed with differential-evolution moves, which follow the ensemble when it is not (partial coverage).
MOVES = (("independence", 0.7), ("de", 0.3))
INDEPENDENCE_DF = 5.0


def make_moves(emcee, spec):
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
    return " + ".join(f"{name} {weight:g}" for name, weight in spec) + " (whitened coordinates)"


def _t_independence_proposal(coords, random):
    """Independent multivariate-t draws (``INDEPENDENCE_DF``) and the MH log proposal ratio ``ln q(x) − ln q(x')``."""
    k, d = coords.shape
    nu = INDEPENDENCE_DF
    z = random.randn(k, d) / np.sqrt(random.chisquare(nu, size=(k, 1)) / nu)

    def logq(x):
        return -0.5 * (nu + d) * np.log1p(np.sum(x * x, axis=1) / nu)

    return z, logq(coords) - logq(z)


def _newton(fun, phi, max_iter):
    f, g, h = fun(phi)
    if not np.isfinite(f):
        return phi, np.inf
    lam = 1e-3
    for _ in range(max_iter):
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
    """``n`` rounded up to 2^k or 1.5·2^k (at least 64): one compiled program serves many session sizes."""
    size = 64
    while size < n:
        size = size * 3 // 2 if (size & (size - 1)) == 0 else size * 4 // 3
    return size


def steps_needed(run) -> int:
    """``--samples`` for a kept chain of 50 autocorrelation times (emcee's rule), adaptation included."""
    kept = TAU_FACTOR * float(np.max(run.tau))
    return int(math.ceil(max(kept + 50, 1.25 * kept)))


def _walkers(walkers, ndim):
    if walkers is None:
        walkers = max(16, 2 * ndim + 4)
    walkers = _check_int(walkers, "walkers", 2 * ndim + 2)
    return walkers + (walkers % 2)


def _check_int(value, name, minimum):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"--{name} must be a whole number, not {value!r}")
    if value < minimum:
        raise InputError(f"--{name} must be at least {minimum}, not {value}")
    return int(value)


# ---------------------------------------------------------------------------
# model checks
# ---------------------------------------------------------------------------

def harmonics3(u) -> np.ndarray:
    """The seven real degree-3 spherical harmonics at unit vectors ``u`` (n×3), with mean square 1 over the sphere."""
    x, y, z = np.asarray(u, dtype=float).T
    k = math.sqrt(4 * math.pi)
    return k * np.column_stack([
        0.25 * math.sqrt(35 / (2 * math.pi)) * y * (3 * x * x - y * y),
        0.5 * math.sqrt(105 / math.pi) * x * y * z,
        0.25 * math.sqrt(21 / (2 * math.pi)) * y * (5 * z * z - 1),
        0.25 * math.sqrt(7 / math.pi) * z * (5 * z * z - 3),
        0.25 * math.sqrt(21 / (2 * math.pi)) * x * (5 * z * z - 1),
        0.25 * math.sqrt(105 / math.pi) * z * (x * x - y * y),
        0.25 * math.sqrt(35 / (2 * math.pi)) * x * (x * x - 3 * y * y),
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

    def profile(s2d):
        sig2 = ee / n
        for _ in range(50):
            sig2_new = (ee - np.sum(bt ** 2 * s2d / (sig2 + s2d * g))) / n
            if abs(sig2_new - sig2) < 1e-13 * sig2:
                sig2 = sig2_new
                break
            sig2 = max(sig2_new, 1e-300)
        quad = (ee - np.sum(bt ** 2 * s2d / (sig2 + s2d * g))) / sig2
        return -0.5 * (n * math.log(sig2) + np.sum(np.log1p(s2d * g / sig2)) + quad)

    ll0 = profile(0.0)
    scale = ee / n
    grid = scale * np.exp(np.linspace(math.log(1e-8), math.log(10.0), 121))
    lls = np.array([profile(s) for s in grid])
    i = int(np.argmax(lls))
    return float(grid[i]), float(max(0.0, 2 * (lls[i] - ll0)))


def ljung_box(e, lags: int) -> tuple[float, float]:
    """Ljung–Box statistic of ``e`` (in row order) over ``lags`` lags and its p-value."""
    from scipy.special import chdtrc  # χ² survival function, without importing scipy.stats

    e = np.asarray(e, dtype=float) - np.mean(e)
    n = len(e)
    lags = max(1, min(lags, n // 4))
    denom = float(e @ e)
    if denom <= 0:
        return 0.0, 1.0
    rho = np.array([float(e[:-k] @ e[k:]) / denom for k in range(1, lags + 1)])
    q = float(n * (n + 2) * np.sum(rho ** 2 / (n - np.arange(1, lags + 1))))
    return q, float(chdtrc(lags, q))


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


# ---------------------------------------------------------------------------
# ArviZ
# ---------------------------------------------------------------------------

def _derived_draws(prob, phis):
    out = derived_batch(prob.theta_of(phis), prob.gauge)
    out["sigma"] = prob.sigma_of(phis)
    return out


def derived_batch(theta, gauge) -> dict:
    """:func:`bayescal.model.derived` for an array of parameter vectors (..., p), in numpy."""
    t = np.asarray(theta, dtype=float)
    shape = t.shape[:-1]
    a = np.zeros(shape + (3, 3))
    if gauge == "symmetric":
        for (i, j), col in zip(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)), range(3, 9)):
            a[..., i, j] = a[..., j, i] = t[..., col]
    else:
        inv_k = 1.0 / t[..., 3:6]
        m = np.broadcast_to(np.eye(3), shape + (3, 3)).copy()
        if gauge == "triangular":
            m[..., 1, 0], m[..., 2, 0], m[..., 2, 1] = t[..., 6], t[..., 7], t[..., 8]
        a = m * inv_k[..., None, :]
    scale = 1.0 / np.diagonal(a, axis1=-2, axis2=-1)
    misalignment = a * scale[..., None, :]
    for i in range(3):
        misalignment[..., i, i] = 1.0  # exactly, not 1 ± 1e-16
    return {"offset": t[..., :3].copy(), "scale": scale, "misalignment": misalignment, "matrix": a}


def to_datatree(prob, run):
    """The draws as an ArviZ ``xarray.DataTree`` with dims ``axis`` (and ``column``) = x, y, z."""
    import arviz as az

    post = _derived_draws(prob, run.phis)
    dims = {"offset": ["axis"], "scale": ["axis"], "misalignment": ["axis", "column"], "matrix": ["axis", "column"]}
    coords = {"axis": list(_model.AXES), "column": list(_model.AXES)}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Found chain dimension")  # walkers are the chains
        return az.from_dict({"posterior": post, "sample_stats": {"lp": run.lp}}, dims=dims, coords=coords)


def _az_summary(idata):
    import arviz as az

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # constant entries (fixed by the gauge) give NaN r_hat
        return az.summary(idata, ci_kind="hdi", ci_prob=CI_PROB, fmt="xarray", round_to="none",
                          kind="all")


STATS = {"mean": "mean", "sd": "sd", "hdi_low": None, "hdi_high": None, "ess_bulk": "ess_bulk", "r_hat": "r_hat"}


def sampler_summary(run) -> dict:
    """The sampler's settings and diagnostics for ``posterior`` in the calibration file."""
    return {
        "sampler": "emcee",
        "moves": run.moves,
        "walkers": run.walkers,
        "steps": run.steps,
        "burn_in": run.burn,
        "thin": run.thin,
        "draws": int(run.phis.shape[0] * run.phis.shape[1]),
        "acceptance": run.acceptance,
        "autocorr_time": float(np.max(run.tau)),
        "autocorr_time_per_dim": run.tau.tolist(),
        "adaptation_steps": run.steps - run.kept_steps,
        "converged": bool(run.kept_steps >= TAU_FACTOR * np.max(run.tau)),
        "steps_needed": steps_needed(run),
        "ci_prob": CI_PROB,
    }


def summary_stats(idata, names) -> dict:
    """``{name: {mean, sd, hdi_low, hdi_high (94 %), ess_bulk, r_hat}}`` (arrays of the variable's shape) from
    ArviZ; ``ess_bulk`` and ``r_hat`` are NaN for entries that do not vary (fixed by the gauge)."""
    s = _az_summary(idata)
    labels = [str(v) for v in s.coords["summary"].values]
    lo_label = next(v for v in labels if v.startswith("hdi") and v.endswith("_lb"))
    hi_label = next(v for v in labels if v.startswith("hdi") and v.endswith("_ub"))
    out = {}
    for name in names:
        da = s[name]
        entry = {}
        for key, label in STATS.items():
            label = label or (lo_label if key == "hdi_low" else hi_label)
            entry[key] = np.asarray(da.sel(summary=label).values, dtype=float)
        fixed = entry["sd"] == 0
        entry["ess_bulk"] = np.where(fixed, np.nan, entry["ess_bulk"])
        entry["r_hat"] = np.where(fixed, np.nan, entry["r_hat"])
        out[name] = {k: (float(v) if np.ndim(v) == 0 else v) for k, v in entry.items()}
    return out


def summarise(idata, prob, run, checks) -> dict:
    """``posterior`` for the calibration file (module docstring)."""
    from bayescal.posterior import priors as _priors

    out = sampler_summary(run)
    out.update({
        "likelihood": {
            "kind": prob.kind,
            "nu": float(prob.prior.nu) if prob.kind == "student-t" else None,
            "weight": float(checks.get("weight", 1.0)),
            "n_eff": float(checks.get("weight", 1.0) * prob.n),
            "discrepancy_sd": float(checks.get("discrepancy_sd", 0.0)),
            "checks": {k: v for k, v in checks.items() if k not in ("weight", "discrepancy_sd")},
        },
        "prior": prob.prior.to_json(),
    })
    out.update(summary_stats(idata, ("offset", "scale", "misalignment", "matrix", "sigma")))

    # which parameters the prior, not the data, determines
    draws = _priors.sample_prior(prob.prior, prob.gauge, 4000, seed=1)
    out["prior_sd"] = {k: np.std(v, axis=0) for k, v in _prior_derived(draws, prob.gauge).items()}
    out["prior_share"] = prior_share(prob, run.mode)
    out["from_prior"] = _from_prior(out, prob.gauge)
    return out


def _prior_derived(draws, gauge):
    d = derived_batch(draws, gauge)
    return {k: d[k] for k in ("offset", "scale", "misalignment")}


def parameter_names(gauge):
    """``(key, index, label)`` of every free parameter in the report's order."""
    out = [("offset", (i,), f"{ax}-offset") for i, ax in enumerate(_model.AXES)]
    out += [("scale", (i,), f"{ax}-scale") for i, ax in enumerate(_model.AXES)]
    for i, j in _model.FREE_MISALIGNMENT[gauge]:
        if gauge == "symmetric" and i < j:
            continue
        out.append(("misalignment", (i, j), f"misalignment {_model.AXES[i]}{_model.AXES[j]}"))
    return out


def prior_share(prob, phi) -> dict:
    """Per derived entry, the fraction of the posterior precision that comes from the prior (Laplace at ``phi``).

    ``1 − var_post / var_lik``, with ``var_lik`` from the likelihood's Hessian alone (infinite where the
    data carry no information): 0 when the data decide, 1 when only the prior does.
    """
    import jax
    import jax.numpy as jnp

    p = prob.p
    th_n = np.asarray(phi[:p])
    a = prob.args
    h_post = prob.neg_log_post(phi)[2]
    h_pri = np.asarray(_fn("prior_hess")(jnp.asarray(th_n), a["shift"], a["diag"], a["prior"], prob.gauge))
    h_post_t = h_post[:p, :p] - np.outer(h_post[:p, p], h_post[p, :p]) / h_post[p, p]  # σ profiled out
    h_lik_t = h_post_t - h_pri
    shift, diag = np.asarray(a["shift"]), np.asarray(a["diag"])
    g = np.asarray(jax.jacfwd(lambda t: _model.derived_flat(jnp.asarray(shift) + jnp.asarray(diag) * t,
                                                            prob.gauge, jnp))(jnp.asarray(th_n)))
    var_post = np.einsum("ja,ab,jb->j", g, _pinv_psd(h_post_t), g)
    w, v = np.linalg.eigh(0.5 * (h_lik_t + h_lik_t.T))
    tiny = max(float(np.max(np.abs(w))), 1e-300) * 1e-10
    proj = g @ v  # derived entries on the eigenvectors of the likelihood's information
    var_lik = np.where(np.any((np.abs(proj) > 1e-12 * np.abs(proj).max()) & (w <= tiny)[None, :], axis=1), np.inf,
                       np.sum(proj ** 2 / np.where(w > tiny, w, np.inf), axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(var_post > 0, 1.0 - var_post / var_lik, 0.0)
    return _model.unflatten_derived(np.clip(np.nan_to_num(share, nan=0.0), 0.0, 1.0))


def _pinv_psd(h):
    w, v = np.linalg.eigh(0.5 * (h + h.T))
    w = np.where(w > max(w.max(), 1e-300) * 1e-14, w, np.inf)
    return (v / w) @ v.T


def _from_prior(post, gauge):
    """Parameters whose uncertainty comes from the prior: the prior carries more than half the precision,
    or the posterior sd is above half the prior sd."""
    names = []
    for key, idx, label in parameter_names(gauge):
        sd, prior_sd = post[key]["sd"][idx], post["prior_sd"][key][idx]
        share = post["prior_share"][key][idx]
        if share > PRIOR_SHARE or (prior_sd > 0 and sd > PRIOR_DOMINATED * prior_sd):
            names.append(label)
    return names


# ---------------------------------------------------------------------------
# significance
# ---------------------------------------------------------------------------

def significance(idata, prob, post) -> dict:
    """Per offset and coupling term: does the 94 % HDI exclude 0, and the posterior probability of its sign."""
    draws = idata["posterior"]
    out = {"ci_prob": CI_PROB, "null": 0.0, "terms": {}}
    for key, idx, label in parameter_names(prob.gauge):
        if key == "scale":
            continue
        x = np.asarray(draws[key].values)[(..., *idx)].ravel()
        lo, hi = post[key]["hdi_low"][idx], post[key]["hdi_high"][idx]
        p_pos = float(np.mean(x > 0))
        out["terms"][label] = {
            "hdi_excludes_0": bool(lo > 0 or hi < 0),
            "p_sign": max(p_pos, 1 - p_pos),
            "sign": "+" if p_pos >= 0.5 else "-",
        }
    return out


def compare_diagonal(prob, run, samples, seed) -> dict:
    """PSIS-LOO of ``prob``'s model against ``diagonal`` on the same data, likelihood and checks."""
    import arviz as az

    diag = Problem.build(prob.r, prob.field, "diagonal", prob.prior, prob.kind, w=float(prob.args["w"]))
    diag.args["phi_v"], diag.args["g_eig"], diag.args["s2d"] = prob.args["phi_v"], prob.args["g_eig"], prob.args["s2d"]
    theta_full = prob.theta_of(run.phis.reshape(-1, prob.p + 1).mean(axis=0))
    d = _model.derived(theta_full, prob.gauge, np)
    start = _model.theta_from(d["offset"], d["matrix"], "diagonal")
    sigma = float(np.median(prob.sigma_of(run.phis)))
    phi = diag.find_mode([diag.to_phi(start, sigma)] + diag.starts(None))
    steps = min(samples, max(300, samples // 10))  # enough for LOO_DRAWS draws of a well-mixed chain
    drun = diag.run_emcee(phi, steps, None, seed + 1, False)

    rows = np.unique(np.linspace(0, prob.n - 1, min(prob.n, LOO_MAX_ROWS)).astype(int))  # memory: draws × rows
    factor = prob.n / len(rows)  # LOO on evenly spaced readings when there are many: sums scale up
    elpd = {}
    for name, pr, rn in ((prob.gauge, prob, run), ("diagonal", diag, drun)):
        phis = _subsample(rn.phis, LOO_DRAWS)
        ll = np.stack([pr.pointwise(c)[:, rows] for c in phis])  # (chain, draw, reading)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # walkers are the chains: more chains than draws is expected here
            tree = az.from_dict({"posterior": {"sigma": pr.sigma_of(phis)}, "log_likelihood": {"e": ll}},
                                dims={"e": ["reading"]})
            elpd[name] = az.loo(tree, pointwise=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        table = az.compare(elpd)
    w = float(prob.args["w"])
    other = [k for k in table.index if str(k) != str(table.index[0])][0]
    dse = float(table.loc[other, "dse"])
    diff = factor * float(elpd[prob.gauge].elpd - elpd["diagonal"].elpd)
    se = factor * dse / math.sqrt(w)  # correlated readings: the pointwise differences are not independent
    k_bad = int(sum(np.sum(np.asarray(e.pareto_k) > 0.7) for e in elpd.values()))
    return {
        "model": prob.gauge, "against": "diagonal", "elpd_diff": diff, "se": se,
        "supported": bool(diff > 2 * se and diff > 2.0),
        "elpd": {k: factor * float(v.elpd) for k, v in elpd.items()},
        "pareto_k_above_0.7": k_bad, "diagonal_steps": steps, "readings_used": int(len(rows)),
    }


def _subsample(phis, count):
    walkers, draws = phis.shape[:2]
    per = max(1, int(math.ceil(count / walkers)))
    idx = np.unique(np.linspace(0, draws - 1, min(per, draws)).astype(int))
    return phis[:, idx]


def _significance_sentences(sig, gauge) -> list[str]:
    out = []
    offs = [k for k, v in sig["terms"].items() if k.endswith("offset") and v["hdi_excludes_0"]]
    if offs:
        out.append(f"offset differs from 0 (94% HDI excludes 0) for {', '.join(o[0] for o in offs)}")
    else:
        out.append("no offset differs from 0 (every 94% HDI contains 0)")
    coup = {k: v for k, v in sig["terms"].items() if k.startswith("misalignment")}
    if coup:
        sig_terms = [k.split()[1] for k, v in coup.items() if v["hdi_excludes_0"]]
        probs = ", ".join(f"{k.split()[1]} {v['p_sign']:.2f}" for k, v in coup.items())
        what = "coupling" if gauge == "symmetric" else "misalignment"
        out.append(f"{what} terms whose 94% HDI excludes 0: {', '.join(sig_terms) or 'none'} "
                   f"(posterior probability of the sign: {probs})")
    loo = sig.get("loo")
    if loo:
        terms = "soft-iron coupling terms" if gauge == "symmetric" else "misalignment terms"
        verdict = "supported" if loo["supported"] else "not supported"
        line = (f"the {terms} are {verdict}: elpd difference {loo['elpd_diff']:.1f} ± {loo['se']:.1f} "
                f"(PSIS-LOO, {loo['model']} against diagonal)")
        if loo["pareto_k_above_0.7"]:
            line += f"; {loo['pareto_k_above_0.7']} readings have Pareto k > 0.7, so LOO is approximate"
        out.append(line)
    return out


# ---------------------------------------------------------------------------
# report and files
# ---------------------------------------------------------------------------

def report_lines(cal, post, sig) -> list[str]:
    lk = post["likelihood"]
    lines = ["", f"  posterior: emcee, {post['walkers']} walkers x {post['steps']} steps, burn-in {post['burn_in']}, "
                 f"thin {post['thin']} -> {post['draws']} draws; autocorrelation time {post['autocorr_time']:.1f} steps"]
    like = "Student-t (nu %g)" % lk["nu"] if lk["kind"] == "student-t" else "Gaussian"
    extra = []
    if lk["discrepancy_sd"] > 0:
        extra.append(f"model discrepancy (degree-3 harmonics) sd {lk['discrepancy_sd']:.3g} x field per term")
    if lk["weight"] < 1:
        extra.append(f"residuals correlated in time: likelihood weight {lk['weight']:.3g} "
                     f"(effective readings {lk['n_eff']:.0f} of {cal.n})")
    lines.append(f"  likelihood: {like} on the distance to the ellipsoid, (|A(r-b)|-F) / |A^T c_hat|"
                 + ("; " + "; ".join(extra) if extra else ""))
    lines.append("  " + _describe_prior(post["prior"]))
    if not post["converged"]:
        lines.append(f"  WARNING: the chain ({post['steps'] - post['adaptation_steps']} steps after {post['adaptation_steps']} "
                     f"of adaptation) is shorter than {TAU_FACTOR} autocorrelation times ({TAU_FACTOR} x "
                     f"{post['autocorr_time']:.1f}): the intervals are not reliable; run --samples {post['steps_needed']} or more")
    lines.append("")
    lines.append(f"  {'parameter':<18}{'mean':>13}{'sd':>11}   {'94% HDI':^25}{'ess_bulk':>9}{'r_hat':>7}")
    bad_rhat, bad_ess = [], []
    rows = [("offset", (i,), f"offset b_{ax}") for i, ax in enumerate(_model.AXES)]
    rows += [("scale", (i,), f"scale  k_{ax}") for i, ax in enumerate(_model.AXES)]
    rows += [(key, idx, f"misalign M_{label.split()[1]}") for key, idx, label in parameter_names(cal.model)
             if key == "misalignment"]
    for key, idx, label in rows + [("sigma", (), "noise sigma")]:
        st = post[key]
        get = (lambda k: st[k][idx]) if idx else (lambda k: st[k])
        ess, rh = get("ess_bulk"), get("r_hat")
        lines.append(f"  {label:<18}{get('mean'):>13.6g}{get('sd'):>11.3g}   "
                     f"[{get('hdi_low'):>11.6g}, {get('hdi_high'):>11.6g}]{ess:>9.0f}{rh:>7.3f}")
        if np.isfinite(rh) and rh > RHAT_MAX:
            bad_rhat.append(f"{label.split()[-1]} ({rh:.3f})")
        if np.isfinite(ess) and ess < ESS_MIN:
            bad_ess.append((label.split()[-1], ess))
    if bad_rhat:
        lines.append(f"  WARNING: r_hat above {RHAT_MAX} for {', '.join(bad_rhat)}: the walkers disagree; run longer")
    if bad_ess:
        more = int(math.ceil(post["steps"] * ESS_MIN / max(1.0, min(e for _, e in bad_ess))))
        lines.append(f"  WARNING: ess_bulk below {ESS_MIN} for {', '.join(f'{n} ({e:.0f})' for n, e in bad_ess)}: "
                     f"too few effective draws; run --samples {more} or more")
    if post["from_prior"]:
        lines.append(f"  NOTE: the uncertainty of {', '.join(post['from_prior'])} comes from the prior, not the data "
                     f"(posterior sd above {PRIOR_DOMINATED:g} x prior sd): record more orientations")
    lines.append("")
    for s in sig.get("sentences", []):
        lines.append(f"  significance: {s}")
    return lines


def _describe_prior(p) -> str:
    if p.get("nominal_scale") is not None:
        scale = f"log scale ~ N(log nominal, {p['scale_sd']:g})"
    else:
        centre = p["scale_centre"][0] if p.get("scale_centre") else float("nan")
        scale = (f"scale ratios sd {p['scale_sd']:g} (log), overall gain log-normal sd {p['gain_sd']:g} "
                 f"about {centre:.4g} ({p['gain_source']})")
    return (f"priors: offset ~ N(0, {p['offset_sd']:g} x field) in field units; {scale}; "
            f"coupling ~ N(0, {p['coupling_sd']:g}); flat in log sigma")


def _netcdf_engine(path) -> str:
    import importlib.util

    for module, engine in (("h5netcdf", "h5netcdf"), ("netCDF4", "netcdf4")):
        if importlib.util.find_spec(module) is not None:
            return engine
    raise InputError("saving the chain needs the h5netcdf package", path=path, hint="pip install h5netcdf")


def save_chain(idata, path) -> None:
    """Write the DataTree to netCDF (needs h5netcdf or netCDF4)."""
    from pathlib import Path

    path = Path(path)
    if not (path.parent if str(path.parent) else Path(".")).is_dir():
        raise InputError("the folder for --chain does not exist", path=path)
    engine = _netcdf_engine(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        idata.to_netcdf(tmp, engine=engine)
        os.replace(tmp, path)  # atomic: a reader never sees half a file
    finally:
        if tmp.exists():
            tmp.unlink()


# ---------------------------------------------------------------------------
# command line (bayescal fit --samples N ...); nothing heavy is imported here
# ---------------------------------------------------------------------------

def add_arguments(p) -> None:
    """The posterior options of ``bayescal fit``."""
    g = p.add_argument_group("posterior (emcee; see bayescal.posterior.core)",
                             "With --samples N the posterior of every parameter and the noise is sampled: the table "
                             "gains mean, sd, 94% HDI, ess_bulk and r_hat, and the significance of the offset and "
                             "coupling terms.")
    g.add_argument("--samples", type=int, default=None, metavar="N",
                   help="sample the posterior: N steps of every walker (a few thousand; the report says when more "
                        "are needed)")
    g.add_argument("--walkers", type=int, default=None, metavar="W", help="emcee walkers (default 2 x dimensions + 4: 24 for 10 parameters, 54 with --sensor both)")
    g.add_argument("--robust", action="store_true",
                   help="Student-t likelihood (nu 4) instead of Gaussian: for outliers such as motion")
    g.add_argument("--prior", default=None, metavar="FILE",
                   help="TOML or JSON prior settings (nominal_scale, scale_sd, coupling_sd, offset_sd, gain_sd, nu); "
                        "they shape the point fit (the posterior mode) too")
    g.add_argument("--chain", default=None, metavar="FILE", help="save the posterior draws as netCDF (ArviZ DataTree)")
    g.add_argument("--seed", type=int, default=0, help="random seed of the sampler (default 0)")
    g.add_argument("--quiet", action="store_true", help="no progress bar (none either when stdout is not a terminal)")


def options_from_args(args) -> dict:
    """Keyword arguments for ``bayescal.fit`` from the parsed options: ``{}`` without ``--samples``."""
    samples = getattr(args, "samples", None)
    if samples is None:
        for flag in ("walkers", "chain"):
            if getattr(args, flag, None) is not None:
                raise InputError(f"--{flag} needs --samples N", hint="add --samples 2000, for example")
        if getattr(args, "robust", False):
            raise InputError("--robust needs --samples N", hint="add --samples 2000, for example")
        if getattr(args, "prior", None) is None:
            return {}
    if args.chain:
        from bayescal.calibration import check_output

        check_output(args.chain, inputs=[args.file])
        if not str(args.chain).lower().endswith((".nc", ".netcdf", ".h5", ".hdf5")):
            raise InputError("--chain writes netCDF: give the file a .nc name", path=args.chain)
        _netcdf_engine(args.chain)
    if args.prior is not None:
        if getattr(args, "sensor", None) == "both":
            from bayescal.pair.posterior import pair_priors

            pair_priors(args.prior)  # both sensors' settings, or [accel] and [mag] tables
        else:
            from bayescal.posterior.priors import prior_for

            prior_for("accel", args.prior)  # read and check the file now, before the fit
    if samples is None:  # the priors of the point fit (the MAP estimate) only
        return {"prior": args.prior}
    return {
        "samples": _check_int(samples, "samples", 20), "walkers": args.walkers, "robust": bool(args.robust),
        "prior": args.prior, "seed": args.seed, "chain": args.chain,
        "progress": (not args.quiet) and bool(getattr(sys.stdout, "isatty", lambda: False)()),
    }
