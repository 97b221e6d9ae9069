"""Above 16 384 rows the starts race on a subsample and the PSIS check runs on one first: the same mode."""

import numpy as np

import bayescal
from bayescal.fitting import pointfit
from bayescal.sim.sensor import simulate


def test_subsampled_starts_and_psis_find_the_same_mode(monkeypatch):
    s = simulate("accel", n=20000, noise=0.01, seed=12, noise_in="raw")
    fast = bayescal.fit(s.readings, sensor="accel")
    assert fast.quality["laplace_check"]["rows"] == pointfit.PSIS_ROWS < fast.n
    monkeypatch.setattr(pointfit, "START_ROWS", 10 ** 9)  # every start solved on every row
    monkeypatch.setattr(pointfit, "PSIS_ROWS", 10 ** 9)
    full = bayescal.fit(s.readings, sensor="accel")
    assert full.quality["laplace_check"]["rows"] == full.n
    se = np.asarray(full.uncertainty["offset"])
    assert np.max(np.abs(np.asarray(fast.offset) - full.offset) / se) < 1e-4  # the same mode, to 1e-4 sd
    np.testing.assert_allclose(fast.uncertainty["scale"], full.uncertainty["scale"], rtol=1e-4)
    assert fast.quality["verdict"] == full.quality["verdict"] == "good"
