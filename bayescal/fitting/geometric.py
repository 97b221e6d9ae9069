"""The geometric (Sampson) residual and its MAP least-squares solve, with optimistix.

``d_i = (|A(r_i − b)| − 1) / |Aᵀ ĉ_i|`` (normalised coordinates, ĉ_i the unit calibrated
vector) is, to first order, the distance of the raw reading ``r_i`` from the ellipsoid
``|A(r − b)| = 1``: noise in the raw readings, as the posterior's likelihood
(:func:`bayescal.posterior.likelihood.distances`) scores it. The radial residual ``|A(r − b)| − 1``
weighs each reading by ``|Aᵀĉ|``, which differs along the ellipsoid; under partial coverage
that pulls the fit towards a smaller, flatter ellipsoid (on a 72° cap it moves b_z from 2.2 to
2.06 field units when started at the truth).

:func:`solve_map` minimises ``Σ d_i² + σ² Σ u_j²`` by Levenberg–Marquardt, ``u`` the prior's
standardised coordinates (:mod:`bayescal.posterior.priors`) at a fixed noise σ: the posterior mode for
that σ, up to the prior's log-Jacobian. :mod:`bayescal.fitting.pointfit` then polishes it into the exact
posterior mode (σ free) by Newton steps. The Jacobian of ``d`` is written out in closed form
(:func:`distances_and_jacobian`): one pass over the readings per step.

Importing this module imports jax (with float64 on); import it lazily.
"""

from __future__ import annotations

from functools import partial

import lineax as lx
import optimistix as optx

from bayescal import model
from bayescal.fitting import unrolled
from bayescal.fitting.nlls import ATOL, MAX_STEPS, RTOL
from bayescal.posterior import priors as _priors
from bayescal.runtime import jax, jnp, to_device


def distances_and_jacobian(theta, readings, gauge: str):
    """``(d, ∂d/∂theta)`` of the geometric residual in closed form (normalised coordinates).

    With ``x = r − b``, ``c = A x``, ``ρ = |c|``, ``h = Aᵀc``, ``q = (ρ − 1) ρ`` and ``d = q / |h|``:
    ``∂d/∂b = −α Aᵀu + β AᵀA ĥ`` and ``∂d/∂A = α u xᵀ − β (c ĥᵀ + (Aĥ) xᵀ)``, where ``u = c/ρ``,
    ``ĥ = h/|h|``, ``α = (2ρ − 1)/|h|`` and ``β = q/|h|²``; chained through ``∂A/∂theta`` (3×3×p,
    independent of n). The tests check it against ``jax.jacfwd``.
    """
    a = model.matrix(theta, gauge, jnp)
    da = jax.jacfwd(lambda t: model.matrix(t, gauge, jnp))(theta)  # (3, 3, p)
    x = readings - theta[None, :3]
    c = x @ a.T
    rho = jnp.sqrt(jnp.sum(c * c, axis=-1))
    h = c @ a  # Aᵀc, row by row
    hn = jnp.sqrt(jnp.sum(h * h, axis=-1))
    safe_rho = jnp.where(rho > 0, rho, 1.0)
    safe_hn = jnp.where(hn > 0, hn, 1.0)
    q = (rho - 1.0) * rho
    d = q / safe_hn
    u = c / safe_rho[:, None]
    hh = h / safe_hn[:, None]
    alpha = (2.0 * rho - 1.0) / safe_hn
    beta = q / safe_hn ** 2
    d_b = -alpha[:, None] * (u @ a) + beta[:, None] * (hh @ (a.T @ a))
    ah = hh @ a.T  # A ĥ
    d_a = (alpha[:, None, None] * u[:, :, None] * x[:, None, :]
           - beta[:, None, None] * (c[:, :, None] * hh[:, None, :] + ah[:, :, None] * x[:, None, :]))
    jac = (d_a.reshape(-1, 9) @ da.reshape(9, -1)).at[:, :3].add(d_b)
    return d, jac


@partial(jax.custom_jvp, nondiff_argnums=(0,))
def _masked_distances(gauge: str, theta, readings, mask):
    return distances_and_jacobian(theta, readings, gauge)[0] * mask


def _masked_distances_jvp(gauge, primals, tangents):
    from jax.custom_derivatives import SymbolicZero

    theta, readings, mask = primals
    t_theta = tangents[0]
    d, jac = distances_and_jacobian(theta, readings, gauge)
    out = d * mask
    if type(t_theta) is SymbolicZero:
        return out, jnp.zeros_like(out)
    return out, (jac * mask[:, None]) @ t_theta


_masked_distances.defjvp(_masked_distances_jvp, symbolic_zeros=True)


def _prior_residuals(th_n, shift, diag, prior, gauge: str):
    """The prior's standardised coordinates ``u`` (``-½|u|²`` is its log density, less the log-Jacobian)."""
    return _priors.standardised(shift + diag * th_n, gauge, prior)


@partial(jax.jit, static_argnames=("gauge", "max_steps", "tol"))
def solve_map(theta0, readings, mask, shift, diag, prior, sigma, gauge: str, max_steps: int = MAX_STEPS,
              tol: float | None = None):
    """Levenberg–Marquardt on ``[d ; σ u]`` from ``theta0`` (normalised coordinates), to ``tol`` (relative and
    absolute; None: the point fit's :data:`~bayescal.fitting.nlls.RTOL` and :data:`~bayescal.fitting.nlls.ATOL`).

    Returns ``(theta, converged, steps, cost)``, ``cost = Σ mask·d² + σ² |u|²``; never the optimistix
    ``Solution`` (it cannot leave ``jit``).
    """

    def fn(th, args):
        r, m = args
        data = _masked_distances(gauge, th, r, m)
        return jnp.concatenate([data, sigma * _prior_residuals(th, shift, diag, prior, gauge)])

    rtol, atol = (RTOL, ATOL) if tol is None else (tol, tol)
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=lx.Normal(unrolled.Cholesky()))
    sol = optx.least_squares(fn, solver, theta0, args=(readings, mask), max_steps=max_steps, throw=False)
    ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
    e = fn(sol.value, (readings, mask))
    return sol.value, ok, sol.stats["num_steps"], jnp.sum(e * e)


def prior_arrays(prior_params: dict) -> dict:
    """:func:`bayescal.posterior.priors.params` on the device."""
    return {k: to_device(v) for k, v in prior_params.items()}
