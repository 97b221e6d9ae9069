"""The log posterior of one sensor, its likelihood and pointwise terms, and the cache of their compiled functions.

Model
-----
``e_i = |A(θ)(r_i − b)| − F``. The likelihood is Gaussian with unknown σ, or
Student-t with ``nu`` = 4 (``robust=True``) for outliers such as motion during
an accelerometer capture, on the radial residual expressed in reading units,
``d_i = e_i / |Aᵀ ĉ_i|`` (ĉ the calibrated direction): to first order the
distance of the reading from the ellipsoid (:func:`distances`). On ``e_i`` itself an unknown σ
lets the posterior shrink the noise by compressing ``A`` along the covered
direction, and under partial coverage it runs off exactly like least squares;
with ``d_i`` the metric does not depend on θ. Where ``A`` is a multiple of a
rotation the two are the same up to that multiple. σ is reported in field
units. Priors: :mod:`bayescal.posterior.priors`. With the discrepancy term of
:mod:`bayescal.posterior.checks` the Gaussian likelihood is ``N(0, σ² I + s² Φ Φᵀ)``
(Woodbury), and the whole log-likelihood is raised to the weight ``w``.

Everything takes its data and settings as a dict of arrays ``a`` (built by
:meth:`bayescal.posterior.problem.Problem.build`): normalised readings padded to
a compiled size with a ``mask``, the normalisation, the prior's parameters,
the weight, ``nu`` and the discrepancy basis. :data:`compiled` holds the jitted
functions, built once per process; :func:`density_functions` and
:class:`FunctionCache` build the same for another density (the joint
accelerometer + magnetometer one, :mod:`bayescal.pair.posterior`).
"""

from __future__ import annotations

from functools import partial

from jax.scipy.special import gammaln

from bayescal import model as _model
from bayescal.posterior import priors as _priors
from bayescal.runtime import jax, jnp, traced_once


def log_posterior(phi, a, gauge: str, kind: str):
    """``log p(θ', log σ | r)`` in normalised coordinates; ``a`` holds the data and settings as arrays."""
    p = phi.shape[0] - 1
    th_n, log_s = phi[:p], phi[p]
    theta = a["shift"] + a["diag"] * th_n
    lp = _priors.log_density(theta, gauge, a["prior"])
    ll = log_likelihood(th_n, log_s, a, gauge, kind)
    out = lp + a["w"] * ll
    return jnp.where(jnp.isfinite(out), out, -jnp.inf)


def log_likelihood(th_n, log_s, a, gauge, kind):
    """The (unweighted) log-likelihood of the readings in ``a`` at normalised ``th_n`` and ``log σ'``.

    ``kind`` ``"gaussian"`` (with the discrepancy term of ``a``, if any, marginalised) or
    ``"student-t"`` (``a["nu"]`` degrees of freedom), on :func:`distances`; padded rows are masked out.
    """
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
        xp = jnp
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


def pointwise_log_likelihood(phi, a, gauge, kind):
    """Per-reading log-likelihood (times the weight ``w``) for PSIS-LOO.

    With the discrepancy term the readings are not independent; each reading is
    scored on its distance minus the discrepancy's conditional mean.
    """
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


SEQUENTIAL_HESSIAN_SIZE = 300_000  # array elements in the data (about 6·10⁴ readings) above which value_grad_hess
# takes the Hessian column by column (lax.map): 0.14 against 0.30 s at 10⁵ readings, the same at 10⁴, slower at
# 2·10³ (7.5 against 3.1 ms)


def density_functions(log_post):
    """``(batch, value_grad_hess)``: jitted, for a log density ``log_post(phi, a, *settings)``.

    ``batch(z, mean, chol, a, settings)`` is the log density of walkers at whitened ``z``
    (``phi = mean + chol z``, one row per walker, vmapped); ``value_grad_hess(phi, a, settings)`` is
    the negative log density with its gradient and Hessian. ``settings`` is a tuple of strings (the
    gauge(s) and likelihood kind(s)), static: one compilation per settings and array shapes.
    """

    @partial(jax.jit, static_argnames=("settings",))
    def batch(z, mean, chol, a, settings):
        """The log posterior of walkers at whitened ``z``, in float64 like everything else (float32 would be
        about twice as fast on a CPU, but its rounding in a sum over 10⁵ readings reaches the size of the
        differences the sampler's accept/reject step compares)."""
        phis = mean[None, :] + z @ chol.T
        return jax.vmap(lambda ph: log_post(ph, a, *settings))(phis)

    @partial(jax.jit, static_argnames=("settings",))
    def value_grad_hess(phi, a, settings):
        def neg(q):
            return -log_post(q, a, *settings)

        if sum(x.size for x in jax.tree_util.tree_leaves(a)) > SEQUENTIAL_HESSIAN_SIZE:
            # large data: one Hessian-vector product per coordinate in turn, not all at once (the tangents of
            # every reading at once leave the cache: 0.30 s against 0.14 s at 10⁵ readings)
            v, g = jax.value_and_grad(neg)(phi)
            h = jax.lax.map(lambda e: jax.jvp(jax.grad(neg), (phi,), (e,))[1], jnp.eye(phi.shape[0], dtype=phi.dtype))
            return v, g, h

        def grad_with_value(ph):
            v, g = jax.value_and_grad(neg)(ph)
            return g, (v, g)

        h, (v, g) = jax.jacfwd(grad_with_value, has_aux=True)(phi)  # one trace of the density, not three
        return v, g, h

    return batch, value_grad_hess


class FunctionCache:
    """Functions built on first use, once per process: ``cache(name)``. ``build()`` returns ``{name: function}``
    (jitting happens there, so importing a module that holds a cache compiles nothing)."""

    def __init__(self, build):
        self._build = build
        self._funcs = {}

    def __call__(self, name):
        if not self._funcs:
            self._funcs.update(self._build())
        return self._funcs[name]


def _build():
    """The single-sensor functions: ``batch`` and ``vgh`` (:func:`density_functions` of :func:`log_posterior`,
    settings ``(gauge, kind)``), ``pointwise``, ``scores`` and ``prior_hess``, each traced once per machine
    (:func:`~bayescal.runtime.traced_once`: static arguments by keyword)."""
    batch, value_grad_hess = density_functions(log_posterior)

    @partial(jax.jit, static_argnames=("gauge", "kind"))
    def pointwise(phis, a, gauge, kind):
        return jax.vmap(lambda ph: pointwise_log_likelihood(ph, a, gauge, kind))(phis)

    @partial(jax.jit, static_argnames=("gauge", "kind"))
    def scores(th_n, log_s, a, gauge, kind):
        """Per-reading score ∂ℓ_i/∂θ' of the unweighted log-likelihood (n × p)."""
        def pw(t):
            return pointwise_log_likelihood(jnp.concatenate([t, log_s[None]]), {**a, "w": jnp.ones_like(a["w"])},
                                            gauge, kind)

        return jax.jacfwd(pw)(th_n)

    @partial(jax.jit, static_argnames=("gauge",))
    def prior_hess(th_n, shift, diag, prior, gauge):
        return -jax.hessian(lambda t: _priors.log_density(shift + diag * t, gauge, prior))(th_n)

    return {"batch": traced_once(batch, "batch"), "vgh": traced_once(value_grad_hess, "vgh"),
            "pointwise": traced_once(pointwise, "pointwise"), "scores": traced_once(scores, "scores"),
            "prior_hess": traced_once(prior_hess, "prior_hess")}


compiled = FunctionCache(_build)  # compiled(name): the single-sensor functions of _build
