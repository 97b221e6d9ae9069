"""Helpers that give numpy's own numbers faster: bayescal.medians.median (np.median) and
bayescal.linalg.column_means (np.mean over rows), the same to the bit."""

import numpy as np
import pytest

from bayescal.medians import median


@pytest.mark.parametrize("shape,axis", [((1,), None), ((2,), None), ((7,), 0), ((10,), -1), ((3, 1001), 1),
                                        ((3, 1000), 1), ((1000, 3), 0), ((5, 6, 7), 1), ((4, 9), None)])
def test_the_median_is_numpys_to_the_bit(shape, axis):
    rng = np.random.default_rng(sum(shape))
    for x in (rng.normal(size=shape), np.round(rng.normal(size=shape), 1), rng.integers(0, 3, size=shape) * 1.0,
              rng.standard_cauchy(size=shape) * 1e300):
        ours, theirs = median(x, axis=axis), np.median(x, axis=axis)
        assert np.shape(ours) == np.shape(theirs)
        np.testing.assert_array_equal(np.asarray(ours).view(np.int64), np.asarray(theirs).view(np.int64))


def test_a_nan_makes_its_median_nan_and_leaves_the_others():
    x = np.arange(12.0).reshape(3, 4)
    x[1, 2] = np.nan
    got = median(x, axis=1)
    np.testing.assert_array_equal(got, np.median(x, axis=1))
    assert np.isnan(got[1]) and got[0] == 1.5 and got[2] == 9.5
    assert np.isnan(median([1.0, np.inf, np.nan]))
    assert median([1.0, np.inf, 2.0]) == 2.0
    with pytest.warns(RuntimeWarning):  # as np.median warns: the mean of −∞ and ∞
        assert np.isnan(median([-np.inf, np.inf]))


def test_an_empty_array_is_numpys_too():
    with pytest.warns(RuntimeWarning):
        assert np.isnan(median(np.array([])))
    assert isinstance(median([3.0, 1.0, 2.0]), np.floating)


@pytest.mark.parametrize("n", [1, 2, 3, 8, 17, 64, 1000, 16384, 100_001])
def test_column_means_are_numpys_mean_over_rows_to_the_bit(n):
    from bayescal.linalg import column_means

    rng = np.random.default_rng(n)
    for shape in ((n, 3), (4, n, 3), (2, 3, n, 3)):
        x = rng.normal(size=shape) * 10.0 ** rng.uniform(-3, 3, size=shape)
        for view in (x, x[..., ::2, :], np.asfortranarray(x), x[..., :2]):  # rows side by side, strided, columns, pairs
            np.testing.assert_array_equal(column_means(view).view(np.int64), view.mean(axis=-2).view(np.int64))
