"""The written-out Cholesky (no LAPACK) that the point fit's Levenberg–Marquardt and the fleet's batch_lm use."""

import lineax as lx
import numpy as np
import pytest

from bayescal.fitting import unrolled
from bayescal.runtime import jax, jnp


@pytest.mark.parametrize("p", [1, 3, 6, 9, 10])
def test_solves_as_lapack_does(p):
    rng = np.random.default_rng(p)
    j = rng.normal(size=(4 * p, p)) * rng.uniform(0.01, 100, p)  # columns of very different sizes
    a = j.T @ j + 1e-3 * np.eye(p)
    b = rng.normal(size=p)
    x = np.asarray(jax.jit(unrolled.cholesky_solve)(jnp.asarray(a), jnp.asarray(b)))
    np.testing.assert_allclose(a @ x, b, rtol=0, atol=1e-9 * np.linalg.norm(b) * np.linalg.cond(a) ** 0.5)
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-8 * np.linalg.cond(a))


def test_as_a_lineax_solver_in_the_normal_equations():
    rng = np.random.default_rng(0)
    j = rng.normal(size=(50, 9))
    b = rng.normal(size=50)
    op = lx.MatrixLinearOperator(jnp.asarray(j))
    ours = lx.linear_solve(op, jnp.asarray(b), lx.Normal(unrolled.Cholesky())).value
    theirs = lx.linear_solve(op, jnp.asarray(b), lx.Normal(lx.Cholesky())).value
    np.testing.assert_allclose(np.asarray(ours), np.asarray(theirs), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(ours), np.linalg.lstsq(j, b, rcond=None)[0], rtol=1e-10)
    lowered = jax.jit(lambda m, v: lx.linear_solve(lx.MatrixLinearOperator(m), v, lx.Normal(unrolled.Cholesky())).value)
    assert "lapack" not in lowered.lower(jnp.asarray(j), jnp.asarray(b)).as_text()  # no LAPACK call in the program
