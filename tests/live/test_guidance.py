"""Following the live view's suggestion reaches --until-sd in fewer readings than turning at random
(benchmarks/bench_guidance.py; its full table is in benchmarks/RESULTS.md)."""

from __future__ import annotations

import pytest

from benchmarks.bench_guidance import compare


@pytest.mark.slow
def test_following_the_suggestion_needs_fewer_readings_than_random_turning():
    res = compare(range(6), until_sd=0.01)
    assert res["followed_worse"] == 0, res["rows"]
    assert res["ratio_of_totals"] < 0.85, res  # measured 0.63 over 8 seeds
