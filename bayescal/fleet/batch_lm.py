"""Levenberg–Marquardt for a batch of sensors at once: optimistix's algorithm, written out for a 9×9 system.

:func:`bayescal.fitting.nlls.solve_normalised` runs ``optimistix.LevenbergMarquardt``.
Under ``jax.vmap`` over sensors its damped linear solve (a ``lineax``
``FunctionLinearOperator`` materialised column by column, then ``Normal``
Cholesky) costs 60–80 µs per sensor and step whatever the batch size, which
makes a tray of 1000 sensors cost seconds where the arithmetic is milliseconds.
This module writes the same iteration out for one sensor — the closed-form
residuals and Jacobian column by column, ``JᵀJ`` and ``Jᵀe`` (p × p, p ≤ 9), an
unrolled Cholesky of ``JᵀJ + λI`` and the trust-region bookkeeping — and maps it
over the sensors of a batch with ``jax.vmap``, so that one step of the whole
batch is a few passes over its readings: 15–20 µs a sensor for 500 readings on
the 2-core machine (``benchmarks/bench_fleet.py``).

The iteration is optimistix's, step for step (``optimistix/_solver/gauss_newton.py``,
``levenberg_marquardt.py``, ``trust_region.py`` of optimistix 0.1.0; ``tests/fleet/test_batch_lm.py``
checks it against the optimistix installed):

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
(:func:`bayescal.fitting.nlls._polish`) that ends every converged solve takes both to
the same point to about 1e-12 (``tests/fleet/test_batch_lm.py``). A solve that does not converge within its
budget is not reported from here: the caller (:mod:`bayescal.fleet.tray`) solves it
again with optimistix, exactly as :func:`bayescal.fit` does, because where a
run-off solve ends after 256 steps depends on every rounding on the way.

:func:`run` returns every sensor's state, so a batch can be run a few steps at a
time and the sensors still running continued, by :func:`run` again, in a smaller
batch: a finished sensor is not computed again with the others.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np

from bayescal import model
from bayescal.fitting.nlls import ATOL, POLISH_MAX_STEP, POLISH_STEPS, RTOL, gauss_newton_step
from bayescal.fitting.unrolled import cholesky_solve
from bayescal.runtime import jax, jnp

HIGH_CUTOFF, LOW_CUTOFF = 0.99, 0.01  # ClassicalTrustRegion's defaults
HIGH_CONSTANT, LOW_CONSTANT = 3.5, 0.25
CHUNK = 8  # sensors per chunk of evaluate (measured: 4–40 within 15 %, the whole batch at once 2× slower)


class State(NamedTuple):
    """LM state of one sensor (of a batch: every field with the batch axis first)."""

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
    """The state of a batch of sensors starting at ``theta0`` (B, p), ``n`` readings each."""
    b, p = theta0.shape
    return State(jnp.asarray(theta0), jnp.zeros((b, n)), jnp.zeros((b, p, p)), jnp.zeros((b, p)),
                 jnp.asarray(theta0), jnp.ones(b), jnp.zeros(b, jnp.int32), jnp.zeros(b, bool), jnp.ones(b, bool))


def columns(theta, xyz, gauge: str):
    """Residuals ``e`` (n) and the p columns (n each) of ``J = ∂e/∂θ`` of one sensor, in closed form.

    ``xyz`` (3, n) holds the readings' x, y and z as rows, so that every quantity is an
    elementwise expression over the readings that XLA fuses into one loop (with the (n, 3)
    layout and 3×3 products, as in :func:`bayescal.fitting.nlls.residuals_and_jacobian`, a batch was
    10× slower). With ``d = r − b``, ``c = A d``, ``u = c/|c|`` and ``g = Aᵀu``:
    ``∂e/∂b = −g`` and ``∂e/∂A_jk = u_j d_k``, chained through ``A(θ)`` of each gauge
    (:mod:`bayescal.model`).
    """

    a = model.matrix(theta, gauge, jnp)
    d = [xyz[k] - theta[k] for k in range(3)]
    c = [a[j, 0] * d[0] + a[j, 1] * d[1] + a[j, 2] * d[2] for j in range(3)]
    rho = jnp.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
    inv = 1.0 / jnp.where(rho > 0, rho, 1.0)
    u = [cj * inv for cj in c]
    g = [u[0] * a[0, k] + u[1] * a[1, k] + u[2] * a[2, k] for k in range(3)]
    cols = [-g[0], -g[1], -g[2]]
    if gauge == "symmetric":  # θ[3:] = A_xx, A_xy, A_xz, A_yy, A_yz, A_zz
        cols += [u[0] * d[0], u[0] * d[1] + u[1] * d[0], u[0] * d[2] + u[2] * d[0],
                 u[1] * d[1], u[1] * d[2] + u[2] * d[1], u[2] * d[2]]
    else:  # A = M diag(1/k): ∂A_jk/∂k_k = −A_jk/k_k, so ∂e/∂k_k = −g_k d_k / k_k
        inv_k = 1.0 / theta[3:6]
        cols += [-g[k] * d[k] * inv_k[k] for k in range(3)]
        if gauge == "triangular":  # m_yx = M_10, m_zx = M_20, m_zy = M_21; ∂A_jk/∂M_jk = 1/k_k
            cols += [u[1] * d[0] * inv_k[0], u[2] * d[0] * inv_k[0], u[2] * d[1] * inv_k[1]]
    return rho - 1.0, cols


def _evaluate(theta, xyz, mask, gauge: str):
    e, cols = columns(theta, xyz, gauge)
    e = e * mask
    k = jnp.stack([cj * mask for cj in cols] + [e])  # K = [J, e]ᵀ, (p + 1, n): KKᵀ holds JᵀJ and Jᵀe
    kkt = k @ k.T
    return e, kkt[:-1, :-1], kkt[:-1, -1]


def evaluate(theta, xyz, mask, gauge: str):
    """Masked residuals ``e`` (B, n), ``JᵀJ`` (B, p, p) and ``Jᵀe`` (B, p) of a batch.

    ``jax.vmap`` over :data:`CHUNK` sensors at a time (``lax.map`` over the chunks), so that a
    chunk's columns stay in cache between being computed and being multiplied: twice as fast
    as the whole batch at once.
    """
    one = jax.vmap(lambda t, x, m: _evaluate(t, x, m, gauge))
    b, n = mask.shape
    if b <= CHUNK or b % CHUNK:
        return one(theta, xyz, mask)
    m = b // CHUNK
    e, jtj, jte = jax.lax.map(lambda a: one(*a), (theta.reshape(m, CHUNK, -1), xyz.reshape(m, CHUNK, 3, n),
                                                  mask.reshape(m, CHUNK, n)))
    p = theta.shape[1]
    return e.reshape(b, n), jtj.reshape(b, p, p), jte.reshape(b, p)


def _update(s: State, e_new, jtj_new, jte_new, rtol: float, atol: float) -> State:
    """One sensor's LM bookkeeping after its trial point ``s.y_eval`` was evaluated (see the module docstring)."""
    d = s.y_eval - s.y
    pred = 0.5 * d @ s.jtj @ d + d @ s.jte  # ½(|J d + e|² − |e|²) by the linear model at the accepted point
    diff = 0.5 * e_new @ e_new - 0.5 * s.e @ s.e
    accept = (diff <= LOW_CUTOFF * pred) | s.first
    good = (diff < HIGH_CUTOFF * pred) & (pred < 0) & ~s.first
    step_size = jnp.where(accept, jnp.where(good, HIGH_CONSTANT, 1.0), LOW_CONSTANT) * s.step_size
    y_ok = jnp.max(jnp.abs(d) / (atol + rtol * jnp.abs(s.y_eval))) < 1
    f_ok = jnp.max(jnp.abs(e_new - s.e) / (atol + rtol * jnp.abs(e_new))) < 1
    y, e, jtj, jte = (jnp.where(accept, new, old) for new, old in
                      ((s.y_eval, s.y), (e_new, s.e), (jtj_new, s.jtj), (jte_new, s.jte)))
    # the next trial point: y − (JᵀJ + λI)⁻¹ Jᵀe with λ = 1/Δ (optimistix: the largest float when Δ ≤ eps)
    eps = jnp.finfo(step_size.dtype).eps
    lam = jnp.where(step_size > eps, 1.0 / jnp.where(step_size > eps, step_size, 1.0), jnp.finfo(step_size.dtype).max)
    y_eval = y - cholesky_solve(jtj + lam * jnp.eye(len(y)), jte)
    new = State(y, e, jtj, jte, y_eval, step_size, s.steps + 1, accept & y_ok & f_ok, jnp.zeros_like(s.first))
    return jax.tree.map(lambda a, b: jnp.where(s.done, b, a), new, s)  # a finished sensor stays as it is


def _step(state: State, xyz, mask, gauge: str, rtol: float, atol: float) -> State:
    """One LM iteration for every sensor of the batch."""
    e, jtj, jte = evaluate(state.y_eval, xyz, mask, gauge)
    return jax.vmap(lambda s, *a: _update(s, *a, rtol, atol))(state, e, jtj, jte)


@lru_cache(maxsize=None)
def _runner(gauge: str, rtol: float, atol: float):
    def run(state, xyz, mask, until):
        def cond(s):
            return jnp.any(~s.done & (s.steps < until))

        def body(s):
            nxt = _step(s, xyz, mask, gauge, rtol, atol)
            at_budget = s.steps >= until  # waits, unchanged, for the others
            return jax.tree.map(lambda a, b: jnp.where(at_budget.reshape((-1,) + (1,) * (a.ndim - 1)), b, a), nxt, s)

        return jax.lax.while_loop(cond, body, state)

    return jax.jit(run)


@lru_cache(maxsize=None)
def _polisher(gauge: str):
    def polish(theta, xyz, mask):
        def step(t, _):
            _, jtj, jte = evaluate(t, xyz, mask, gauge)
            return jax.vmap(gauss_newton_step)(t, jtj, jte), None

        polished = jax.lax.scan(step, theta, None, length=POLISH_STEPS)[0]

        def keep(t, q, x, m):  # nlls._polish's rule, and the cost Σe² at the result
            small = jnp.max(jnp.abs(q - t)) <= POLISH_MAX_STEP * (1.0 + jnp.max(jnp.abs(t)))
            t = jnp.where(jnp.all(jnp.isfinite(t)) & small & jnp.all(jnp.isfinite(q)), q, t)
            e = columns(t, x, gauge)[0] * m
            return t, e @ e

        return jax.vmap(keep)(theta, polished, xyz, mask)

    return jax.jit(polish)


def run(state: State, xyz, mask, gauge: str, until: int, rtol: float = RTOL, atol: float = ATOL) -> State:
    """Iterate every sensor of the batch until it converged or took ``until`` steps in all."""
    return _runner(gauge, float(rtol), float(atol))(state, xyz, mask, jnp.asarray(until, jnp.int32))


def polish(theta, xyz, mask, gauge: str):
    """``(theta, cost)``: :func:`bayescal.fitting.nlls._polish` of converged solves, batched, and ``Σ e²`` there,
    as :func:`bayescal.fitting.nlls.solve_normalised` ends a converged solve."""
    return _polisher(gauge)(theta, xyz, mask)


def soa(readings) -> np.ndarray:
    """(B, n, 3) readings as the (B, 3, n) array the functions here take, on the host (numpy: the tray moves it to
    the device with the batch's other arrays, in one transfer)."""
    return np.ascontiguousarray(np.swapaxes(np.asarray(readings), 1, 2))
