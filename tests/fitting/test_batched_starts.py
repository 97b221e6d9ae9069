"""The closed-form starts computed for many sessions at once: each session's are its own, to the bit."""

import numpy as np
import pytest

from bayescal import model
from bayescal.fitting import ols
from bayescal.linalg import lstsq_many
from bayescal.readings.sphere_coverage import sphere_fit, sphere_fit_many
from bayescal.sim.sensor import simulate


def _sessions():
    """Mixed lengths and coverages, a flat ring (no unique sphere or ellipsoid) and a cap."""
    out = [simulate("mag", n=n, coverage=cov, seed=seed).readings for n, cov, seed in
           [(300, "full", 0), (300, "full", 1), (500, "cap", 2), (300, "full", 3), (800, "full", 4), (500, "full", 5)]]
    t = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    out.append(np.column_stack([30 + 40 * np.cos(t), -10 + 40 * np.sin(t), np.full(300, 5.0)]))  # readings on a plane
    return out


@pytest.mark.parametrize("gauge", ["diagonal", "symmetric", "triangular"])
def test_a_batch_gives_each_session_its_own_starts_to_the_bit(gauge):
    rs = _sessions()
    together = ols.closed_form_starts_many(rs, 50.0, gauge)
    for r, batch in zip(rs, together):
        alone = ols.closed_form_starts(r, 50.0, gauge)
        assert [name for name, _ in batch] == [name for name, _ in alone]
        for (_, a), (_, b) in zip(batch, alone):
            assert np.array_equal(a, b)
    # and each start is what the single-session fits return
    r = rs[0]
    starts = dict(ols.closed_form_starts(r, 50.0, gauge))
    b, a = ols.paper_ols(r, 50.0)
    assert np.array_equal(starts["paper"], model.theta_from(b, a, gauge))
    b, a = ols.algebraic_fit(r, 50.0)
    assert np.array_equal(starts["algebraic"], model.theta_from(b, a, gauge))
    c, radius = sphere_fit(r)
    assert np.array_equal(starts["sphere"], model.theta_from(c, 50.0 * np.eye(3) / radius, gauge))


def test_the_flat_ring_still_gets_starts_and_a_nan_session_none():
    rs = _sessions()
    ring = rs[-1]
    names = [name for name, _ in ols.closed_form_starts(ring, 50.0, "symmetric")]
    assert "sphere" in names  # the least-norm sphere of the ring: centre in its plane, radius 40
    (c, radius), = sphere_fit_many([ring])
    np.testing.assert_allclose(c[:2], [30, -10], atol=1e-9)
    np.testing.assert_allclose(radius, 40, rtol=1e-9)
    bad = rs[0].copy()
    bad[3] = np.nan
    fits = sphere_fit_many([rs[0], bad])
    assert fits[0][0] is not None and fits[1][0] is None and np.isnan(fits[1][1])
    with pytest.raises(np.linalg.LinAlgError):
        sphere_fit(bad)
    assert ols.closed_form_starts_many([rs[0], bad], 50.0, "triangular")[1] == []


def test_lstsq_many_matches_the_svd_solution():
    rng = np.random.default_rng(7)
    design = rng.normal(size=(5, 200, 9)) * np.array([1, 10, 1e-3, 1, 1, 1, 100, 1, 1])  # columns of unequal size
    y = rng.normal(size=(5, 200))
    design[3, :, 4] = design[3, :, 2]  # rank deficient: the least-norm answer, as np.linalg.lstsq gives
    x = lstsq_many(design, y)
    for k in range(5):
        ref = np.linalg.lstsq(design[k], y[k], rcond=None)[0]
        np.testing.assert_allclose(x[k], ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
    # one slice's answer is the same alone as in the batch
    assert np.array_equal(lstsq_many(design[1:2], y[1:2])[0], x[1])


def test_a_start_without_a_cholesky_factor_is_left_out_and_an_empty_session_has_no_sphere():
    r = _sessions()[0]
    # a sphere of infinite radius: its matrix is 0, which the triangular gauge cannot factor
    starts = ols.closed_form_starts(r, 1.0, "triangular", sphere=(np.zeros(3), np.inf))
    assert [name for name, _ in starts] == ["paper", "algebraic"]
    assert all(theta is not None and np.all(np.isfinite(theta)) for _, theta in starts)
    with pytest.raises(np.linalg.LinAlgError):
        sphere_fit(np.zeros((0, 3)))
