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

import numpy as np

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
    # the distances apart from the sums over them (optimization_barrier): fused, XLA's CPU backend ran them slower
    # (under vmap, 250 walkers at 4 096 readings: 1.9 against 2.2–2.3 ms; the same values)
    return log_likelihood_of_distances(jax.lax.optimization_barrier(distances(th_n, a["r"], gauge) * a["mask"]),
                                       log_s, a, kind)


def log_likelihood_of_distances(d, log_s, a, kind):
    """:func:`log_likelihood` as a function of the masked distances ``d`` (0 on padded rows) and ``log σ'``."""
    m = a["mask"]  # 1 for readings, 0 for the rows that pad n up to a compiled size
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
    xp = jnp if xp is None else xp
    _, s, q = _radial_forms(th_n, r, gauge, xp)
    norm = xp.sqrt(s)
    return (norm - 1.0) * norm / xp.sqrt(q)  # |Aᵀĉ| = |Aᵀc| / |c|


def distances_and_directions(th_n, r, gauge) -> tuple:
    """``(d, (u₀, u₁, u₂))`` in numpy: :func:`distances` (the same numbers) and each reading's calibrated direction
    ``ĉ = A u / |A u|`` by axis (the direction of ``A (r − b)`` in sensor units: the normalisation scales it), from
    one pass over the readings (the real-data checks: :meth:`~bayescal.posterior.problem.Problem.check_dependence`)."""
    _, (c0, c1, c2), s, q = _radial_parts(th_n, r, gauge, np)
    norm = np.sqrt(s)
    inv = 1.0 / norm
    return (norm - 1.0) * norm / np.sqrt(q), (c0 * inv, c1 * inv, c2 * inv)


def _radial_forms(th_n, r, gauge, xp):
    """``((x, y, z), s, q)`` of each reading: ``u = r − b`` by axis, ``s = |A u|²`` and ``q = |Aᵀ A u|²``, written out
    element by element (about twice as fast under vmap as small matrix products)."""
    u, _, s, q = _radial_parts(th_n, r, gauge, xp)
    return u, s, q


def _radial_parts(th_n, r, gauge, xp):
    """``((x, y, z), (c₀, c₁, c₂), s, q)``: :func:`_radial_forms` with ``c = A u`` by axis."""
    a = _model.matrix(th_n, gauge, xp)
    x, y, z = r[:, 0] - th_n[0], r[:, 1] - th_n[1], r[:, 2] - th_n[2]
    c0 = a[0, 0] * x + a[0, 1] * y + a[0, 2] * z
    c1 = a[1, 0] * x + a[1, 1] * y + a[1, 2] * z
    c2 = a[2, 0] * x + a[2, 1] * y + a[2, 2] * z
    g0 = c0 * a[0, 0] + c1 * a[1, 0] + c2 * a[2, 0]
    g1 = c0 * a[0, 1] + c1 * a[1, 1] + c2 * a[2, 1]
    g2 = c0 * a[0, 2] + c1 * a[1, 2] + c2 * a[2, 2]
    return (x, y, z), (c0, c1, c2), c0 * c0 + c1 * c1 + c2 * c2, g0 * g0 + g1 * g1 + g2 * g2


def _forms(t, gauge: str):
    """``M`` and ``M²`` (``M = AᵀA``), flattened: ``s_i = uu_i · M``, ``q_i = uu_i · M²`` (2, 9)."""
    mat = _model.matrix(t, gauge, jnp)
    mm = mat.T @ mat
    return jnp.stack([mm.reshape(9), (mm @ mm).reshape(9)])


def likelihood_rows(phi, a, gauge: str, kind: str, separable: bool = False):
    """``(wℓ, ∇(wℓ), ∇²(wℓ) but its moments' part, the moments)``: the weighted log-likelihood of
    :func:`log_posterior` at ``phi`` with its gradient
    and Hessian (:func:`value_grad_hess` adds the prior), the Hessian exact by the chain rule
    through the distances: at 10⁵ readings 0.06 s against 0.12–0.26 s by automatic differentiation (forward over
    reverse, which XLA's CPU backend runs at about 1 µs a reading), 3 ms against 25–31 ms at 10⁴.

    ``d_i = φ(s_i, q_i)`` with ``φ(s, q) = (s − √s)/√q``, ``s_i = u_iᵀ M u_i``, ``q_i = u_iᵀ M² u_i``,
    ``u_i = r_i − b`` and ``M = AᵀA`` (:func:`distances`). With ``L(d, log σ')`` the log-likelihood of the
    distances (:func:`log_likelihood_of_distances`), ``g = ∂L/∂d`` and ``J = ∂d/∂θ'``::

        ∇²L = Jᵀ L_dd J + Σ_i g_i ∇²d_i
        ∇²d_i = φ_ss ∇s_i ∇s_iᵀ + φ_sq (∇s_i ∇q_iᵀ + ∇q_i ∇s_iᵀ) + φ_qq ∇q_i ∇q_iᵀ + φ_s ∇²s_i + φ_q ∇²q_i

    ``L_dd J`` are the tangents of ``∂L/∂d`` along J's columns (the discrepancy term's low rank stays
    implicit). With ``separable`` (no discrepancy term: each reading's likelihood depends on its own distance
    alone, as in :func:`likelihood_vgh`'s blocks) ``L_dd`` is diagonal: two tangents give it and ``L_d,logσ``, and
    ``Jᵀ L_dd J`` joins the first three terms in two products over ``∇s`` and ``∇q`` (10⁵ readings, in one process
    in turns: 14.7 → 11.8 ms a Hessian at the median, accelerometer; 15.1 → 12.0 ms, magnetometer). The last two
    terms are summed over the readings before they are differentiated:
    ``Σ_i α_i s_i(θ')`` depends on the readings only through the α-weighted moments of ``u``, a function of
    the nine parameters that jax differentiates twice (:func:`moments_hessian`, given the moments this returns,
    compiled apart: it does not depend on the number of readings). With it and the prior added
    (:func:`value_grad_hess`), equal to jax.hessian of :func:`log_posterior` to rounding (tests/posterior/test_likelihood_hessian.py).
    """
    p = phi.shape[0] - 1
    th, log_s = phi[:p], phi[p]
    m, w = a["mask"], a["w"]
    u = a["r"] - th[None, :3]
    uu = (u[:, :, None] * u[:, None, :]).reshape(-1, 9)

    f0, df = _forms(th, gauge), jax.jacfwd(lambda t: _forms(t, gauge))(th)  # (2, 9), (2, 9, p); M not of b
    s, q = uu @ f0[0], uu @ f0[1]
    grad_s = (uu @ df[0]).at[:, :3].add(-2 * u @ f0[0].reshape(3, 3))
    grad_q = (uu @ df[1]).at[:, :3].add(-2 * u @ f0[1].reshape(3, 3))
    rs, rq = jnp.sqrt(s), jnp.sqrt(q)
    phi_s, phi_q = (1 - 0.5 / rs) / rq, -0.5 * (s - rs) / (rq * q)
    phi_ss, phi_sq, phi_qq = 0.25 / (s * rs * rq), -0.5 * (1 - 0.5 / rs) / (rq * q), 0.75 * (s - rs) / (rq * q * q)

    d = distances(th, a["r"], gauge) * m  # the value exactly as log_posterior has it
    jac = (phi_s[:, None] * grad_s + phi_q[:, None] * grad_q) * m[:, None]
    dlike = jax.value_and_grad(log_likelihood_of_distances, argnums=(0, 1))
    ll, (g_d, g_s) = dlike(d, log_s, a, kind)

    gm = g_d * m
    alpha, beta = gm * phi_s, gm * phi_q
    mom = tuple((uu.T @ c, u.T @ c, jnp.sum(c)) for c in (alpha, beta))
    if separable:  # L_dd diagonal: its diagonal and L_d,logσ in two tangents, and with h_geo in two products
        n = d.shape[0]
        (l_dd, _), (l_ds, l_ss) = (jax.jvp(lambda x, y: dlike(x, y, a, kind)[1], (d, log_s), t)[1]
                                   for t in ((jnp.ones(n), jnp.zeros(())), (jnp.zeros(n), jnp.ones(()))))
        l_dd = l_dd * m  # jacᵀ diag(L_dd) jac, jac = (φ_s ∇s + φ_q ∇q) m, by ∇s and ∇q as h_geo's terms
        c_ss, c_sq, c_qq = (gm * phi_ss + l_dd * phi_s * phi_s, gm * phi_sq + l_dd * phi_s * phi_q,
                            gm * phi_qq + l_dd * phi_q * phi_q)
        h_pp = (grad_s.T @ (c_ss[:, None] * grad_s + c_sq[:, None] * grad_q)
                + grad_q.T @ (c_sq[:, None] * grad_s + c_qq[:, None] * grad_q))
        h_ps, h_ss = jac.T @ l_ds, l_ss
    else:
        tangents = (jnp.concatenate([jac.T, jnp.zeros((1, d.shape[0]))]), jnp.zeros(p + 1).at[p].set(1.0))
        h_d, h_s = jax.vmap(lambda td, ts: jax.jvp(lambda x, y: dlike(x, y, a, kind)[1], (d, log_s), (td, ts))[1])(
            *tangents)  # (p+1, n): L_dd J_k (and L_d,logσ); (p+1,): L_logσ,d J_k (and L_logσ,logσ)

        def outer(x, c, y):
            return x.T @ (c[:, None] * y)

        h_geo = (outer(grad_s, gm * phi_ss, grad_s) + outer(grad_q, gm * phi_qq, grad_q)
                 + outer(grad_s, gm * phi_sq, grad_q) + outer(grad_q, gm * phi_sq, grad_s))
        h_pp, h_ps, h_ss = h_d[:p] @ jac + h_geo, h_s[:p], h_s[p]
    h = jnp.zeros((p + 1, p + 1)).at[:p, :p].set(w * h_pp)
    h = h.at[:p, p].set(w * h_ps).at[p, :p].set(w * h_ps).at[p, p].set(w * h_ss)
    return w * ll, jnp.concatenate([w * (jac.T @ g_d), (w * g_s)[None]]), h, mom


def moments_hessian(th, mom, gauge: str):
    """``∇²`` at ``th`` of ``Σ_i α_i s_i(t) + Σ_i β_i q_i(t)`` from the α- and β-weighted moments ``mom`` of
    :func:`likelihood_rows`: the last two terms of its Hessian's chain rule. It depends on the readings
    only through ``mom`` (shapes 9, 3 and 1 each), so it is compiled once per gauge, not once per size."""
    return jax.hessian(lambda t: _moments_value(th, t, mom, gauge))(th)


def _moments_value(th, t, mom, gauge: str):
    """``Σ α_i s_i(t) + Σ β_i q_i(t)`` from the weighted moments ``mom`` of ``u_i = r_i − b`` at ``th``:
    ``u_i − δ`` for ``u_i`` at ``t``, δ the change of ``b``."""
    delta, out = t[:3] - th[:3], 0.0
    for f, (t2, t1, t0) in zip(_forms(t, gauge), mom):
        mat = f.reshape(3, 3)
        out = out + t2 @ f - 2 * delta @ mat @ t1 + t0 * delta @ mat @ delta
    return out


def _weighted_moments(x, y, z, c):
    """``(Σ c u uᵀ flattened, Σ c u, Σ c)`` of the rows ``u = (x, y, z)``: each a sum of its own (on XLA's CPU backend
    1.2 ms for both weights at 10⁵ readings, against 2.1 ms as a 9 × n array of products times the n × 2 weights)."""
    xx, xy, xz, yy, yz, zz = (jnp.sum(v * c) for v in (x * x, x * y, x * z, y * y, y * z, z * z))
    return (jnp.stack([xx, xy, xz, xy, yy, yz, xz, yz, zz]), jnp.stack([jnp.sum(x * c), jnp.sum(y * c), jnp.sum(z * c)]),
            jnp.sum(c))


def likelihood_vg(phi, a, gauge: str, kind: str):
    """``(wℓ, ∇(wℓ))``: the weighted log-likelihood of :func:`log_posterior` and its gradient by the chain rule of
    :func:`likelihood_rows`: ``∇ℓ = Σ_i g_i (φ_s ∇s_i + φ_q ∇q_i)``, the gradient of :func:`_moments_value` at the
    moments weighted by ``g φ_s`` and ``g φ_q``. The per-reading values are kept apart from the sums over them
    (``optimization_barrier``): a sum fused with the arithmetic before it ran about 40 times slower on XLA's CPU
    backend. At 10⁵ readings 2.2–2.8 ms a call against 3.2–4.2 ms by reverse-mode differentiation; equal to it
    to rounding (tests/posterior/test_likelihood_hessian.py)."""
    p = phi.shape[0] - 1
    th, log_s = phi[:p], phi[p]
    m = a["mask"]
    (x, y, z), s, q = _radial_forms(th, a["r"], gauge, jnp)
    norm, rq = jnp.sqrt(s), jnp.sqrt(q)
    d = (norm - 1.0) * norm / rq * m  # distances' own expression: the value exactly as log_posterior has it
    phi_s, phi_q = (1 - 0.5 / norm) / rq, -0.5 * (s - norm) / (rq * q)
    d, phi_s, phi_q, x, y, z = jax.lax.optimization_barrier((d, phi_s, phi_q, x, y, z))
    ll, (g_d, g_s) = jax.value_and_grad(log_likelihood_of_distances, argnums=(0, 1))(d, log_s, a, kind)
    gm = jax.lax.optimization_barrier(g_d * m)
    mom = (_weighted_moments(x, y, z, gm * phi_s), _weighted_moments(x, y, z, gm * phi_q))
    grad = jax.grad(lambda t: _moments_value(th, t, mom, gauge))(th)
    w = a["w"]
    return w * ll, jnp.concatenate([w * grad, (w * g_s)[None]])


def prior_terms(th, shift, diag, prior, gauge: str):
    """``(log p(θ), ∇, ∇²)`` of the prior in normalised coordinates ``th``: compiled once per gauge, apart from
    the programs of each data size (inside ``vgh`` at 8 000 readings its derivatives took 1.2 s of the 2.8 s to
    lower and compile, small as they are)."""
    def log_prior(t):
        return _priors.log_density(shift + diag * t, gauge, prior)

    lp, lp_g = jax.value_and_grad(log_prior)(th)
    return lp, lp_g, jax.hessian(log_prior)(th)


def assemble(like, prior_t, moments_h=None, xp=None):
    """``(−log p, gradient[, Hessian])`` from the weighted log-likelihood's ``like = (ℓ, ∇ℓ[, ∇²ℓ])`` of
    :func:`likelihood_vgh`, the prior's ``prior_t = (log p, ∇, ∇²)`` of :func:`prior_terms` and, with ``∇²ℓ``,
    ``moments_h`` (the moments' part of ``∇²ℓ``, :func:`moments_hessian` times the weight); without ``∇²ℓ``
    (``like`` of two), the value and gradient alone. ``xp``: jax.numpy (default) or numpy, the same operations."""
    xp = xp or jnp
    value = -(prior_t[0] + like[0])
    value = xp.where(xp.isfinite(value), value, xp.inf)
    grad = -(like[1] + xp.pad(prior_t[1], (0, 1)))
    if len(like) < 3:
        return value, grad
    h = like[2] + xp.pad(prior_t[2] + moments_h, ((0, 1), (0, 1)))
    return value, grad, -0.5 * (h + h.T)


HESSIAN_CHUNK = 8192  # readings per block of value_grad_hess from CHUNKED_ROWS padded readings on (10⁵ readings:
# 10–11 ms a Hessian in blocks of 8 192, 12–14 ms in blocks of 16 384, 17 ms in four blocks)
CHUNKED_ROWS = 65536
VG_CHUNK = 16384  # readings per block of the chord's value and gradient (likelihood_vg_blocks), from CHUNKED_ROWS on


def likelihood_vgh(phi, a, gauge: str, kind: str):
    """:func:`likelihood_rows` (``(wℓ, ∇, ∇² less the moments' part, moments)``) of every reading.

    At :data:`CHUNKED_ROWS` padded readings or more, a multiple of :data:`HESSIAN_CHUNK`, and where no
    discrepancy term couples the readings (Student-t, or ``s2d = 0``: chosen at run time), the likelihood is
    summed a block of readings at a time, without the basis (zero columns): at 10⁵ readings 10–11 ms against 38 ms
    in two blocks, whose per-reading arrays leave the cache. Below, all at once and no run-time choice: the
    program with both branches is 1.6 times the size, and loading it from the cache took 75 ms against 36."""
    return _summed_in_blocks(lambda ph, a_b, separable=False: likelihood_rows(ph, a_b, gauge, kind, separable), phi,
                             a, kind, HESSIAN_CHUNK)


def likelihood_vg_blocks(phi, a, gauge: str, kind: str):
    """:func:`likelihood_vg` of every reading, in blocks of :data:`VG_CHUNK` as :func:`likelihood_vgh` takes its
    own: at 10⁵ readings 1.8–1.9 ms against 2.7–4.2 ms all at once."""
    return _summed_in_blocks(lambda ph, a_b, separable=False: likelihood_vg(ph, a_b, gauge, kind), phi, a, kind,
                             VG_CHUNK)  # (the gradient has no second derivative to simplify)


def _summed_in_blocks(rows_fn, phi, a, kind: str, chunk: int):
    """``rows_fn(phi, a)``, or its sum over blocks of ``chunk`` readings (see :func:`likelihood_vgh`)."""
    rows = a["r"].shape[0]
    if rows < CHUNKED_ROWS or rows % chunk:  # a problem made without a discrepancy term has a basis of no columns
        return rows_fn(phi, a, separable=a["phi_v"].shape[1] == 0)
    blocks = rows // chunk

    def separable(_):
        def one(xs):
            r, m = xs
            a_b = {**a, "r": r, "mask": m, "n": jnp.sum(m), "phi_v": jnp.zeros((r.shape[0], 0)), "g_eig": jnp.zeros(0)}
            return rows_fn(phi, a_b, separable=True)  # no basis: each reading's likelihood its own

        parts = jax.lax.map(one, (a["r"].reshape(blocks, -1, 3), a["mask"].reshape(blocks, -1)))
        return jax.tree_util.tree_map(lambda x: jnp.sum(x, axis=0), parts)

    def coupled(_):
        return rows_fn(phi, a)

    return separable(None) if kind != "gaussian" else jax.lax.cond(a["s2d"] > 0, coupled, separable, None)


def value_grad_hess(phi, a, gauge: str, kind: str):
    """``(−log p, gradient, Hessian)`` of :func:`log_posterior` at ``phi``: :func:`likelihood_vgh`, the moments'
    Hessian and the prior (:func:`assemble`), in one trace. The compiled ``vgh`` of :data:`compiled` runs the same
    as two programs: the readings' part for each data size, the rest once per gauge."""
    p = phi.shape[0] - 1
    ll, g, h, mom = likelihood_vgh(phi, a, gauge, kind)
    return assemble((ll, g, h), prior_terms(phi[:p], a["shift"], a["diag"], a["prior"], gauge),
                    a["w"] * moments_hessian(phi[:p], mom, gauge))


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


SEQUENTIAL_HESSIAN_SIZE = 300_000  # array elements in the data (about 6·10⁴ readings) above which density_functions'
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
    """The single-sensor functions: ``batch`` (:func:`density_functions` of :func:`log_posterior`, settings
    ``(gauge, kind)``), ``vgh`` (:func:`value_grad_hess`), ``vg`` (its value and gradient alone), ``pointwise``, ``scores`` and ``prior_hess``.
    Each compiled program is traced once per machine (:func:`~bayescal.runtime.traced_once`: static arguments
    by keyword); ``vgh``, ``vg`` and ``prior_hess`` put theirs together in numpy."""
    batch, _ = density_functions(log_posterior)

    # vgh and vg: the readings' part, compiled for each data size, and the rest (the prior's terms, the moments'
    # Hessian) once per gauge, put together in numpy: at 8 000 readings value_grad_hess took 2.8 s to lower and
    # compile whole, its readings' part alone 0.9 s
    @partial(jax.jit, static_argnames=("settings",))
    def vgh_rows(phi, a, settings):
        return likelihood_vgh(phi, a, *settings)

    @partial(jax.jit, static_argnames=("settings",))
    def vg_rows(phi, a, settings):
        return likelihood_vg_blocks(phi, a, *settings)

    vgh_rows, vg_rows = traced_once(vgh_rows, "vgh_rows"), traced_once(vg_rows, "vg_rows")

    @partial(jax.jit, static_argnames=("gauge",))
    def prior_t(phi, shift, diag, prior, gauge):
        return prior_terms(phi[:-1], shift, diag, prior, gauge)

    @partial(jax.jit, static_argnames=("gauge",))
    def mom_h(phi, mom, w, gauge):
        return w * moments_hessian(phi[:-1], mom, gauge)

    prior_t, mom_h = traced_once(prior_t, "prior_terms"), traced_once(mom_h, "moments_hessian")

    def host(xs):
        return tuple(np.asarray(x) for x in xs)

    def vgh(phi, a, settings):
        """:func:`value_grad_hess` by its programs: ``(−log p, gradient, Hessian)``, numpy."""
        ll, g, h, mom = vgh_rows(phi, a, settings=settings)
        pt = host(prior_t(phi, a["shift"], a["diag"], a["prior"], gauge=settings[0]))
        return assemble(host((ll, g, h)), pt, np.asarray(mom_h(phi, mom, a["w"], gauge=settings[0])), xp=np)

    def vg(phi, a, settings):
        """``(−log p, gradient)`` of :func:`log_posterior` by its programs, as :func:`vgh`."""
        pt = host(prior_t(phi, a["shift"], a["diag"], a["prior"], gauge=settings[0]))
        return assemble(host(vg_rows(phi, a, settings=settings)), pt, xp=np)

    def prior_hess(th_n, shift, diag, prior, gauge):
        """Minus the prior's Hessian at normalised ``th_n`` (numpy)."""
        phi = np.append(np.asarray(th_n, dtype=float), 0.0)
        return -np.asarray(prior_t(phi, shift, diag, prior, gauge=gauge)[2])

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

    return {"batch": traced_once(batch, "batch"), "vgh": vgh, "vg": vg,
            "pointwise": traced_once(pointwise, "pointwise"), "scores": traced_once(scores, "scores"),
            "prior_hess": prior_hess}


compiled = FunctionCache(_build)  # compiled(name): the single-sensor functions of _build
