"""``linalg.row_norms`` is ``np.linalg.norm(x, axis=-1)`` and ``linalg.row_squares`` is ``np.sum(x * x, axis=-1)``,
to the bit (the quality figures, the prior's centre, the normalisation and the sphere fits must not move when one
stands for the other)."""

import numpy as np

from bayescal.linalg import row_norms, row_squares


def test_row_norms_are_numpys_to_the_bit():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4000, 3)) * 10.0 ** rng.uniform(-160, 160, size=(4000, 1))  # under- and overflowing squares
    x[::97] = np.round(x[::97] * 1e-150)  # integer rows, zeros among them
    x[5, 1], x[6, 2], x[7, 0] = np.nan, np.inf, -np.inf
    with np.errstate(over="ignore", invalid="ignore"):
        assert np.array_equal(row_norms(x), np.linalg.norm(x, axis=-1), equal_nan=True)
        stacked = x.reshape(40, 100, 3)
        assert np.array_equal(row_norms(stacked), np.linalg.norm(stacked, axis=2), equal_nan=True)


def test_row_squares_are_numpys_sum_to_the_bit():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(4000, 3)) * 10.0 ** rng.uniform(-160, 160, size=(4000, 1))
    x[::89] = np.round(x[::89] * 1e-150)
    x[5, 1], x[6, 2] = np.nan, np.inf
    with np.errstate(over="ignore", invalid="ignore"):
        assert np.array_equal(row_squares(x), np.sum(x * x, axis=-1), equal_nan=True)
        assert np.array_equal(row_squares(x), np.sum(x ** 2, axis=1), equal_nan=True)
        stacked = x.reshape(40, 100, 3)
        assert np.array_equal(row_squares(stacked), np.sum(stacked * stacked, axis=2), equal_nan=True)
