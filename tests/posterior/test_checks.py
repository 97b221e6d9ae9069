"""The closed-form χ² survival function of the Ljung–Box check against scipy's."""

import math

import numpy as np
import pytest
from scipy.special import chdtrc

from bayescal.posterior.checks import chi2_sf


@pytest.mark.parametrize("k", list(range(1, 13)) + [25, 40])
def test_chi2_sf_matches_scipy(k):
    q = np.concatenate([np.geomspace(1e-12, 2000.0, 300), [0.5, 1.0, 2.0, k, 10.0 * k]])
    ours = np.array([chi2_sf(float(x), k) for x in q])
    ref = chdtrc(k, q)
    keep = ref > 1e-300
    np.testing.assert_allclose(ours[keep], ref[keep], rtol=1e-12, atol=0)
    assert np.all(ours[~keep] < 1e-290)


def test_chi2_sf_edges():
    assert chi2_sf(0.0, 10) == 1.0 and chi2_sf(-1.0, 3) == 1.0
    assert chi2_sf(math.inf, 10) == 0.0
    assert math.isnan(chi2_sf(math.nan, 10))
