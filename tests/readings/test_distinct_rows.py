"""``distinct_rows`` counts what ``np.unique(r, axis=0)`` counts, on its hashed path and on the exact fallback
it takes when two different rows share a hash."""

import numpy as np
import pytest

from bayescal.readings import clean


def _cases():
    rng = np.random.default_rng(11)
    for trial in range(60):
        n = int(rng.integers(1, 3000))
        r = rng.integers(-3, 4, size=(n, 3)).astype(float) if trial % 3 == 0 else np.round(rng.normal(size=(n, 3)), 2)
        r[rng.random(n) < 0.2] *= -1.0  # -0.0 where a component is 0
        yield r


@pytest.mark.parametrize("collide", [False, True])
def test_distinct_rows_counts_as_numpy_unique_does(monkeypatch, collide):
    if collide:  # every row one hash: the tie check finds different rows and counts them exactly
        monkeypatch.setattr(clean, "row_hash", lambda bits: np.zeros(len(bits), dtype=np.uint64))
    for r in _cases():
        assert clean.distinct_rows(r) == len(np.unique(r, axis=0))
    assert clean.distinct_rows(np.zeros((0, 3))) == 0
