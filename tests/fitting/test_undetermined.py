"""quality.undetermined's rule, entry by entry: an offset sd above 5 % of the mean scale, a scale sd above 5 % of
its scale, a coupling sd above 0.05, a NaN or infinite sd, or a drift above the sd names the parameter."""

from __future__ import annotations

import numpy as np
import pytest

from bayescal.fitting import quality


def _unc(offset=0.01, scale=0.01, coupling=0.01):
    return {"offset": np.full(3, offset), "scale": np.full(3, scale), "misalignment": np.full((3, 3), coupling)}


VALUES = {"scale": np.array([2.0, -4.0, 6.0])}  # mean |k| 4: the offset limit is 0.2, the scale limits 0.1, 0.2, 0.3


def test_nothing_is_named_when_every_sd_is_below_its_limit():
    assert quality.undetermined(VALUES, _unc(), "triangular") == []


def test_each_limit_is_its_own():
    unc = _unc()
    unc["offset"][1] = 0.21  # above 5 % of the mean scale (0.2)
    unc["scale"][0], unc["scale"][2] = 0.11, 0.29  # above 0.1; below 0.3
    unc["misalignment"][2, 0] = 0.051
    assert quality.undetermined(VALUES, unc, "triangular") == ["y-offset", "x-scale", "misalignment zx"]


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_sd_that_is_not_a_number_names_its_parameter(bad):
    unc = _unc()
    unc["scale"][1] = bad
    assert quality.undetermined(VALUES, unc, "diagonal") == ["y-scale"]


def test_a_drift_above_the_sd_names_it_even_below_the_limit():
    drift = {k: np.zeros_like(v) for k, v in _unc().items()}
    drift["offset"][2] = 0.011
    drift["misalignment"][1, 0] = 0.009  # below the sd: not named
    assert quality.undetermined(VALUES, _unc(), "triangular", drift) == ["z-offset"]


def test_the_symmetric_gauge_judges_each_coupling_once_by_its_lower_entry():
    unc = _unc()
    unc["misalignment"][0, 1] = 1.0  # the upper entry: not looked at
    assert quality.undetermined(VALUES, unc, "symmetric") == []
    unc["misalignment"][1, 0] = 1.0
    assert quality.undetermined(VALUES, unc, "symmetric") == ["misalignment yx"]
