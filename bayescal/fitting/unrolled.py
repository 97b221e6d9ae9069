"""Small symmetric positive definite solves written out in scalar operations: no LAPACK call.

The damped normal equations of Levenberg–Marquardt are p × p (p ≤ 10 here). Written out, a Cholesky
is some p³/6 scalar operations that XLA fuses; under ``jax.vmap`` they become a few loops over the
batch instead of one LAPACK call per sensor (:mod:`bayescal.fleet.batch_lm`), and a program that
contains no LAPACK call needs none set up when a saved executable is loaded (the point fit's LM:
:func:`bayescal.fitting.geometric.solve_map`; setting LAPACK up costs 0.12 s a process).

Importing this module imports jax (with float64 on); import it lazily.
"""

from __future__ import annotations

import jax.flatten_util as jfu
import lineax as lx

from bayescal.runtime import jnp


def cholesky(a) -> list:
    """The lower Cholesky factor of a small SPD matrix ``a`` (p, p), as a list of rows of scalars."""
    p = a.shape[-1]
    low = [[None] * p for _ in range(p)]
    for j in range(p):
        low[j][j] = jnp.sqrt(jnp.maximum(a[j, j] - sum(low[j][k] * low[j][k] for k in range(j)), 0.0))
        for i in range(j + 1, p):
            low[i][j] = (a[i, j] - sum(low[i][k] * low[j][k] for k in range(j))) / low[j][j]
    return low


def cholesky_apply(low, b):
    """``a⁻¹ b`` from ``low`` = :func:`cholesky` of ``a``: forward then back substitution."""
    p = len(low)
    z = [None] * p
    for i in range(p):
        z[i] = (b[i] - sum(low[i][k] * z[k] for k in range(i))) / low[i][i]
    x = [None] * p
    for i in reversed(range(p)):
        x[i] = (z[i] - sum(low[k][i] * x[k] for k in range(i + 1, p))) / low[i][i]
    return jnp.stack(x)


def cholesky_solve(a, b):
    """``a⁻¹ b`` for a small SPD matrix ``a`` (p, p)."""
    return cholesky_apply(cholesky(a), b)


class Cholesky(lx.AbstractLinearSolver):
    """lineax's :class:`lineax.Cholesky` for a small positive definite operator, written out (see the module
    docstring): ``lx.Normal(Cholesky())`` solves LM's damped normal equations without LAPACK."""

    def init(self, operator, options):
        del options
        matrix = operator.as_matrix()
        if matrix.shape[0] != matrix.shape[1]:
            raise ValueError("Cholesky needs a square operator")
        return jnp.stack([jnp.stack([x if x is not None else jnp.zeros_like(matrix[0, 0]) for x in row])
                          for row in cholesky(matrix)])

    def compute(self, state, vector, options):
        del options
        flat, unflatten = jfu.ravel_pytree(vector)
        p = state.shape[0]
        low = [[state[i, j] for j in range(p)] for i in range(p)]
        return unflatten(cholesky_apply(low, flat)), lx.RESULTS.successful, {}

    def transpose(self, state, options):
        return state, options  # self-adjoint

    def conj(self, state, options):
        return state, options  # real

    def assume_full_rank(self):
        return True
