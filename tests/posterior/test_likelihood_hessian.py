"""The single-sensor density's value, gradient and chain-rule Hessian (``compiled("vgh")``), and the value and
gradient alone (``compiled("vg")``), against jax's own differentiation of :func:`log_posterior`: every gauge, both likelihoods, with the discrepancy term and a weight."""

import jax
import numpy as np
import pytest

from bayescal.posterior import priors
from bayescal.posterior.likelihood import compiled, log_posterior
from bayescal.posterior.problem import Problem
from bayescal.runtime import to_device
from bayescal.sim import sensor as simulate


def _problem(gauge, kind, partial):
    sim = simulate.simulate("mag", n=300, noise=0.02, seed=4)
    r = sim.readings
    if partial:  # a cap: the prior holds directions, the mode is off the data's own
        r = r[r[:, 2] > np.median(r[:, 2])]
    pr = priors.resolve(priors.prior_for("mag", None), r, sim.field)
    return Problem.build(r, sim.field, gauge, pr, kind)


CASES = [("triangular", "gaussian", True), ("triangular", "student-t", False), ("symmetric", "student-t", True),
         ("diagonal", "gaussian", False)]  # every gauge, both likelihoods, with and without the checks' terms


@pytest.mark.parametrize(("gauge", "kind", "checked"), CASES)
def test_chain_rule_hessian_is_jax_hessian(gauge, kind, checked):
    prob = _problem(gauge, kind, partial=checked)
    if checked:  # a discrepancy basis, its variance and a likelihood weight, as the real-data checks set them
        u = prob.rn - prob.rn.mean(axis=0)
        basis = np.column_stack([u, u[:, :1] * u[:, 1:2], u[:, 2:] ** 2 - 0.3, u[:, 0] ** 3, np.ones(prob.n)])
        prob.set_discrepancy(basis, 0.02)
        prob.args["w"] = to_device(0.3)
    settings = (gauge, kind)
    rng = np.random.default_rng(1)
    for phi0 in prob.starts(None):
        phi = np.asarray(phi0) + rng.normal(scale=0.02, size=len(phi0))  # off the mode: g ≠ 0 counts too
        f, g, h = (np.asarray(x) for x in compiled("vgh")(to_device(phi), prob.args, settings=settings))

        def neg(q):
            return -log_posterior(q, prob.args, gauge, kind)

        ref_f, ref_g, ref_h = jax.jit(lambda q: (*jax.value_and_grad(neg)(q), jax.hessian(neg)(q)))(to_device(phi))
        ref_h = np.asarray(ref_h)
        assert np.isfinite(f)
        np.testing.assert_allclose(f, float(ref_f), rtol=1e-13)
        np.testing.assert_allclose(g, np.asarray(ref_g), rtol=1e-9, atol=1e-9 * np.max(np.abs(ref_g)))
        np.testing.assert_allclose(h, ref_h, rtol=1e-9, atol=1e-10 * np.max(np.abs(ref_h)))
        np.testing.assert_array_equal(h, h.T)
        f_vg, g_vg = (np.asarray(x) for x in compiled("vg")(to_device(phi), prob.args, settings=settings))
        np.testing.assert_allclose(f_vg, float(ref_f), rtol=1e-13)  # the chord's value and gradient, the same
        np.testing.assert_allclose(g_vg, np.asarray(ref_g), rtol=1e-9, atol=1e-11 * np.max(np.abs(ref_g)))


@pytest.mark.parametrize(("gauge", "kind", "checked"), [("triangular", "gaussian", False),
                                                       ("symmetric", "student-t", True),
                                                       ("triangular", "gaussian", True)])
def test_blocks_of_readings_sum_to_the_whole(monkeypatch, gauge, kind, checked):
    """Above CHUNKED_ROWS the readings are taken HESSIAN_CHUNK at a time (the discrepancy term, which couples
    them, all at once): the same value, gradient and Hessian as the whole array to rounding, padded rows included."""
    from bayescal.posterior import likelihood

    prob = _problem(gauge, kind, partial=checked)
    assert prob.args["r"].shape[0] % 64 == 0 and prob.args["r"].shape[0] > prob.n  # padded rows in the last block
    if checked:
        u = prob.rn - prob.rn.mean(axis=0)
        prob.set_discrepancy(np.column_stack([u, np.ones(prob.n)]), 0.02)
        prob.args["w"] = to_device(0.3)
    phi = to_device(np.asarray(prob.starts(None)[0]) + 0.01)

    def vgh():
        traced = jax.jit(lambda ph, a: likelihood.value_grad_hess(ph, a, gauge, kind))  # a new trace each time
        return [np.asarray(x) for x in traced(phi, prob.args)]

    def vg():  # the chord's value and gradient, in blocks of VG_CHUNK
        traced = jax.jit(lambda ph, a: likelihood.likelihood_vg_blocks(ph, a, gauge, kind))
        return [np.asarray(x) for x in traced(phi, prob.args)]

    whole, whole_vg = vgh(), vg()
    monkeypatch.setattr(likelihood, "CHUNKED_ROWS", 64)
    monkeypatch.setattr(likelihood, "HESSIAN_CHUNK", 32)
    monkeypatch.setattr(likelihood, "VG_CHUNK", 64)
    blocks, blocks_vg = vgh(), vg()
    for a, b in zip(blocks + blocks_vg, whole + whole_vg):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-12 * np.max(np.abs(b)))
    if not checked:  # the blocks are what ran: their sums are rounded differently from the whole's
        assert not np.array_equal(blocks[2], whole[2])
        assert not np.array_equal(blocks_vg[1], whole_vg[1])


@pytest.mark.parametrize(("gauge", "kind"), [("triangular", "gaussian"), ("symmetric", "student-t")])
def test_a_problem_made_without_the_discrepancy_term_has_the_same_density(gauge, kind):
    """``Problem.build(discrepancy=False)`` (a fit's subsamples): a basis of no columns, so no Woodbury terms and the
    separable chain rule for the Hessian; the same value, gradient, Hessian and batched density as the problem with
    the harmonics' zero columns, to rounding; and no basis can be set on it."""
    with_term, without = _problem(gauge, kind, partial=True), None
    pr = with_term.prior
    without = Problem.build(with_term.r, with_term.field, gauge, pr, kind, discrepancy=False)
    assert without.args["phi_v"].shape[1] == 0 and with_term.args["phi_v"].shape[1] > 0
    settings = (gauge, kind)
    phi = to_device(np.asarray(with_term.starts(None)[0]) + 0.01)
    for name in ("vgh", "vg"):
        for a, b in zip(compiled(name)(phi, without.args, settings=settings),
                        compiled(name)(phi, with_term.args, settings=settings)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-11, atol=1e-12 * np.max(np.abs(b)))
    z = np.random.default_rng(2).normal(scale=0.01, size=(4, len(phi)))
    np.testing.assert_allclose(without.log_post_whitened(z, np.asarray(phi), np.eye(len(phi))),
                               with_term.log_post_whitened(z, np.asarray(phi), np.eye(len(phi))), rtol=1e-12)
    with pytest.raises(ValueError):
        without.set_discrepancy(np.ones((without.n, 2)), 0.02)
    without.set_discrepancy(None, 0.0)  # none: allowed, nothing changes
    assert without.args["phi_v"].shape[1] == 0
