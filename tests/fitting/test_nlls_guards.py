"""The Gauss–Newton polish hands LAPACK finite matrices only: a solve that ran off (NaN or infinite JᵀJ)
gives NaN, which the polish's checks refuse, and on finite input the step is the plain solve's, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from bayescal.fitting import nlls
from bayescal.runtime import jax, jnp


def test_the_step_is_the_plain_solve_on_finite_input():
    rng = np.random.default_rng(0)
    j = rng.normal(size=(40, 9))
    e = rng.normal(size=40)
    t = rng.normal(size=9)
    got = nlls.gauss_newton_step(jnp.asarray(t), jnp.asarray(j.T @ j), jnp.asarray(j.T @ e))
    np.testing.assert_array_equal(np.asarray(got), np.asarray(jnp.asarray(t) - jnp.linalg.solve(j.T @ j, j.T @ e)))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("where", ["matrix", "vector"])
def test_a_non_finite_system_gives_nan_not_a_solve(bad, where):
    a, b = np.eye(9) * 2.0, np.ones(9)
    (a if where == "matrix" else b)[3] = bad
    got = jax.jit(nlls.gauss_newton_step)(jnp.zeros(9), jnp.asarray(a), jnp.asarray(b))
    assert np.all(np.isnan(np.asarray(got)))
    batched = jax.vmap(nlls.gauss_newton_step)(jnp.zeros((2, 9)), jnp.stack([a, 2 * np.eye(9)]), jnp.stack([b, np.ones(9)]))
    assert np.all(np.isnan(np.asarray(batched[0]))) and np.allclose(np.asarray(batched[1]), -0.5)


def test_a_solve_that_ran_off_to_nan_is_returned_unpolished():
    rng = np.random.default_rng(1)
    r = jnp.asarray(rng.normal(size=(50, 3)))
    theta = jnp.full(9, jnp.nan)
    out = nlls._polish(nlls._residual_fn("triangular"), theta, (r, jnp.ones(50)), jnp.asarray(True))
    assert np.all(np.isnan(np.asarray(out)))  # the NaN start, as it came: nothing polished it into a number
