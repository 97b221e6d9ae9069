"""Levenberg–Marquardt for a batch of sensors at once: optimistix's algorithm, written out for a 9×9 system.

:func:`bayescal.nlls.solve_normalised` runs ``optimistix.LevenbergMarquardt``.
Under ``jax.vmap`` over sensors its damped linear solve (a ``lineax``
``FunctionLinearOperator`` materialised column by column, then ``Normal``
Cholesky) costs 60–80 µs per sensor and step whatever the batch size, which
makes a tray of 1000 sensors cost seconds where the arithmetic is milliseconds.
This module computes the same iteration directly on arrays with a leading
batch axis: the closed-form residuals and Jacobian
(:func:`bayescal.nlls.residuals_and_jacobian`), ``JᵀJ`` and ``Jᵀe`` per sensor
(p × p, p ≤ 9), an unrolled batched Cholesky of ``JᵀJ + λI``, and per-sensor
bookkeeping, so one step of the whole batch is a few passes over its readings.

The iteration is optimistix's, step for step (``optimistix/_solver/gauss_newton.py``,
``levenberg_marquardt.py``, ``trust_region.py``, version 0.0.11):

- the step ``δ = −(JᵀJ + I/Δ)⁻¹ Jᵀe`` from the last accepted point, ``Δ`` the
  trust-region "step size", 1 at the start;
- the trial point is accepted when its loss falls by at least 0.01 of the
  reduction the linear model predicts (always on the first step); ``Δ`` grows
  3.5× when it falls by at least 0.99 of it, shrinks 4× when rejected;
- after an accepted step the solve stops when every parameter moved by less than
  ``atol + rtol·|θ|`` and every residual by less than ``atol + rtol·|e|``
  (optimistix's Cauchy test in the max norm); ``steps`` counts trial points.

Rounding differs (sums are ordered differently), so the last accepted steps
can differ from optimistix's and a solve can stop a step earlier or later;
both stop inside the same tolerance, and the Gauss–Newton polish
(:func:`bayescal.nlls._polish`) that ends every converged solve takes both to
the same point to about 1e-13. A solve that does not converge within its
budget is not reported from here: the caller (:mod:`bayescal.fleet`) solves it
again with optimistix, exactly as :func:`bayescal.fit` does, because where a
run-off solve ends after 256 steps depends on every rounding on the way.

The state of every sensor is returned, so a batch can be run a few steps at a
time and the sensors still running continued in a smaller batch
(:func:`continue_batch`): a finished sensor is not recomputed with the others.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import nlls  # noqa: F401  (float64 on)
from .nlls import ATOL, POLISH_MAX_STEP, POLISH_STEPS, RTOL

HIGH_CUTOFF, LOW_CUTOFF = 0.99, 0.01  # ClassicalTrustRegion's defaults
HIGH_CONSTANT, LOW_CONSTANT = 3.5, 0.25
CHUNK = 8  # sensors per chunk of evaluate (measured: 4–40 within 15 %, the whole batch at once 2× slower)


class State(NamedTuple):
    """Per-sensor LM state; every field has the batch axis first."""

    y: jax.Array  # last accepted point (p)
    e: jax.Array  # its residuals (n), 0 before the first step
    jtj: jax.Array  # JᵀJ there (p, p)
    jte: jax.Array  # Jᵀe there (p)
    y_eval: jax.Array  # the next trial point (p)
    step_size: jax.Array  # Δ
    steps: jax.Array  # trial points evaluated (int)
    done: jax.Array  # converged (bool)
    first: jax.Array  # no step taken yet (bool)


def init(theta0, n: int) -> State:
    b, p = theta0.shape
    return State(theta0, jnp.zeros((b, n)), jnp.zeros((b, p, p)), jnp.zeros((b, p)), theta0,
                 jnp.ones(b), jnp.zeros(b, jnp.int32), jnp.zeros(b, bool), jnp.ones(b, bool))


def columns(theta, xyz, gauge: str):
    """Residuals ``e`` (B, n) and the columns of ``J = ∂e/∂θ`` (p arrays (B, n)) in closed form, per gauge.

    ``xyz`` holds the readings' x, y and z as three (B, n) arrays: every quantity
    is then an elementwise expression XLA fuses into one loop (the (n, 3) layout
    with 3×3 products per sensor was 10× slower under vmap). With ``d = r − b``,
    ``c = A d``, ``u = c/|c|`` and ``g = uᵀA``: ``∂e/∂b = −g``; ``∂e/∂A_jk = u_j d_k``,
    chained through ``A(θ)`` of each gauge (see :mod:`bayescal.model`).
    """
    from . import model

    a = jax.vmap(lambda t: model.matrix(t, gauge, jnp))(theta)  # (B, 3, 3)
    aj = [[a[:, j, k][:, None] for k in range(3)] for j in range(3)]
    d = [xyz[k] - theta[:, k][:, None] for k in range(3)]
    c = [aj[j][0] * d[0] + aj[j][1] * d[1] + aj[j][2] * d[2] for j in range(3)]
    rho = jnp.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
    inv = 1.0 / jnp.where(rho > 0, rho, 1.0)
    u = [cj * inv for cj in c]
    g = [u[0] * aj[0][k] + u[1] * aj[1][k] + u[2] * aj[2][k] for k in range(3)]
    cols = [-g[0], -g[1], -g[2]]
    if gauge == "symmetric":  # θ[3:] = A_xx, A_xy, A_xz, A_yy, A_yz, A_zz
        cols += [u[0] * d[0], u[0] * d[1] + u[1] * d[0], u[0] * d[2] + u[2] * d[0],
                 u[1] * d[1], u[1] * d[2] + u[2] * d[1], u[2] * d[2]]
    else:  # A = M diag(1/k): ∂A_jk/∂k_k = −A_jk/k_k, so ∂e/∂k_k = −g_k d_k / k_k
        inv_k = [1.0 / theta[:, 3 + k][:, None] for k in range(3)]
        cols += [-g[k] * d[k] * inv_k[k] for k in range(3)]
        if gauge == "triangular":  # m_yx = M_10, m_zx = M_20, m_zy = M_21; ∂A_jk/∂M_jk = 1/k_k
            cols += [u[1] * d[0] * inv_k[0], u[2] * d[0] * inv_k[0], u[2] * d[1] * inv_k[1]]
    return rho - 1.0, cols


def _evaluate(theta, xyz, mask, gauge: str):
    e, cols = columns(theta, xyz, gauge)
    e = e * mask
    k = jnp.stack([cj * mask for cj in cols] + [e], axis=1)  # (B, p + 1, n)
    ktk = jnp.einsum("bin,bjn->bij", k, k)
    return e, ktk[:, :-1, :-1], ktk[:, :-1, -1]


def evaluate(theta, xyz, mask, gauge: str):
    """Masked residuals ``e`` (B, n), ``JᵀJ`` (B, p, p), ``Jᵀe`` (B, p): one product ``KᵀK`` of ``K = [J, e]``.

    Computed :data:`CHUNK` sensors at a time (``lax.map``), so that each chunk's columns stay in
    cache between being computed and being multiplied: twice as fast as the whole batch at once.
    """
    b, n = mask.shape
    cs = CHUNK if b % CHUNK == 0 else 1 if b < CHUNK else None
    if cs is None or cs == b:
        return _evaluate(theta, xyz, mask, gauge)
    m = b // cs
    e, jtj, jte = jax.lax.map(lambda a: _evaluate(*a, gauge),
                              (theta.reshape(m, cs, -1), xyz.reshape(3, m, cs, n).swapaxes(0, 1), mask.reshape(m, cs, n)))
    p = theta.shape[1]
    return e.reshape(b, n), jtj.reshape(b, p, p), jte.reshape(b, p)


def _cholesky_solve(a, b):
    """``a⁻¹ b`` for a batch of small SPD matrices ``a`` (B, p, p), ``b`` (B, p): an unrolled Cholesky
    on (B,)-vectors, which XLA fuses into a few loops, instead of a LAPACK call per sensor."""
    p = a.shape[-1]
    low = [[None] * p for _ in range(p)]
    for j in range(p):
        s = a[:, j, j] - sum(low[j][k] * low[j][k] for k in range(j)) if j else a[:, j, j]
        d = jnp.sqrt(jnp.maximum(s, 0.0))
        low[j][j] = d
        for i in range(j + 1, p):
            s = a[:, i, j] - sum(low[i][k] * low[j][k] for k in range(j)) if j else a[:, i, j]
            low[i][j] = s / d
    z = [None] * p
    for i in range(p):
        s = b[:, i] - sum(low[i][k] * z[k] for k in range(i)) if i else b[:, i]
        z[i] = s / low[i][i]
    x = [None] * p
    for i in reversed(range(p)):
        s = z[i] - sum(low[k][i] * x[k] for k in range(i + 1, p)) if i < p - 1 else z[i]
        x[i] = s / low[i][i]
    return jnp.stack(x, axis=-1)


def _step(state: State, xyz, mask, gauge: str, rtol: float, atol: float) -> State:
    """One LM iteration for every sensor not yet finished (finished ones are kept as they are)."""
    e_new, jtj_new, jte_new = evaluate(state.y_eval, xyz, mask, gauge)
    d = state.y_eval - state.y
    # predicted change of the loss ½|e|² by the linear model at the accepted point:
    # ½(|J d + e|² − |e|²) = ½ dᵀJᵀJ d + dᵀJᵀe
    pred = 0.5 * jnp.einsum("bi,bij,bj->b", d, state.jtj, d) + jnp.einsum("bi,bi->b", d, state.jte)
    diff = 0.5 * jnp.sum(e_new * e_new, axis=1) - 0.5 * jnp.sum(state.e * state.e, axis=1)
    first = state.first
    accept = (diff <= LOW_CUTOFF * pred) | first
    good = (diff < HIGH_CUTOFF * pred) & (pred < 0) & ~first
    mul = jnp.where(accept, jnp.where(good, HIGH_CONSTANT, 1.0), LOW_CONSTANT)
    step_size = mul * state.step_size
    y_ok = jnp.max(jnp.abs(d) / (atol + rtol * jnp.abs(state.y_eval)), axis=1) < 1
    f_ok = jnp.max(jnp.abs(e_new - state.e) / (atol + rtol * jnp.abs(e_new)), axis=1) < 1
    terminate = accept & y_ok & f_ok
    keep = accept[:, None]
    y = jnp.where(keep, state.y_eval, state.y)
    e = jnp.where(keep, e_new, state.e)
    jtj = jnp.where(keep[:, :, None], jtj_new, state.jtj)
    jte = jnp.where(keep, jte_new, state.jte)
    # the next trial point: δ = −(JᵀJ + λI)⁻¹ Jᵀe, λ = 1/Δ (optimistix: λ = max float when Δ ≤ eps)
    eps = jnp.finfo(step_size.dtype).eps
    lam = jnp.where(step_size > eps, 1.0 / jnp.where(step_size > eps, step_size, 1.0), jnp.finfo(step_size.dtype).max)
    p = y.shape[1]
    y_eval = y - _cholesky_solve(jtj + lam[:, None, None] * jnp.eye(p)[None], jte)
    new = State(y, e, jtj, jte, y_eval, step_size, state.steps + 1, terminate, jnp.zeros_like(first))
    return _where(~state.done, new, state)


def _where(cond, a: State, b: State) -> State:
    return jax.tree.map(lambda x, y: jnp.where(cond.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), a, b)


@lru_cache(maxsize=None)
def _runner(gauge: str, rtol: float, atol: float):
    def run(state, xyz, mask, until):
        def cond(s):
            return jnp.any(~s.done & (s.steps < until))

        def body(s):
            return _where(s.steps < until, _step(s, xyz, mask, gauge, rtol, atol), s)  # at its budget: unchanged

        return jax.lax.while_loop(cond, body, state)

    return jax.jit(run)


@lru_cache(maxsize=None)
def _polisher(gauge: str):
    def polish(theta, xyz, mask):
        def step(t, _):
            _, jtj, jte = evaluate(t, xyz, mask, gauge)
            return t - jnp.linalg.solve(jtj, jte[..., None])[..., 0], None

        polished = jax.lax.scan(step, theta, None, length=POLISH_STEPS)[0]
        moved = jnp.max(jnp.abs(polished - theta), axis=1)
        small = moved <= POLISH_MAX_STEP * (1.0 + jnp.max(jnp.abs(theta), axis=1))
        take = jnp.all(jnp.isfinite(theta), axis=1) & small & jnp.all(jnp.isfinite(polished), axis=1)
        theta = jnp.where(take[:, None], polished, theta)
        e, _ = columns(theta, xyz, gauge)
        e = e * mask
        return theta, jnp.sum(e * e, axis=1)

    return jax.jit(polish)


def run(state: State, xyz, mask, gauge: str, until: int, rtol: float = RTOL, atol: float = ATOL) -> State:
    """Iterate every sensor of the batch until it converged or took ``until`` steps in all."""
    return _runner(gauge, float(rtol), float(atol))(state, xyz, mask, jnp.asarray(until, jnp.int32))


def polish(theta, xyz, mask, gauge: str):
    """``(theta, cost)``: :func:`bayescal.nlls._polish` of converged solves, batched, and ``Σ e²`` there,
    as :func:`bayescal.nlls.solve_normalised` ends a converged solve."""
    return _polisher(gauge)(theta, xyz, mask)


def soa(readings):
    """(B, n, 3) readings as the (3, B, n) array :func:`columns` takes."""
    return jnp.moveaxis(jnp.asarray(readings), -1, 0)
