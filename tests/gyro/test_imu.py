"""The gyroscope calibrated as imu_tk does it (bayescal.gyro), on simulated sessions with known truth."""

from __future__ import annotations

import numpy as np
import pytest

from bayescal.errors import InputError
from bayescal.gyro.imu import fit_imu
from bayescal.sim.imu import simulate_imu


def _errors(cal, truth):
    g, t = cal.gyro, truth["gyro"]
    u = g.uncertainty
    out = {"offset": (g.offset - t["offset"]) / u["offset"], "scale": (g.scale - t["scale"]) / u["scale"]}
    off = ~np.eye(3, dtype=bool)
    out["misalignment"] = (g.misalignment - t["misalignment"])[off] / u["misalignment"][off]
    return out


@pytest.fixture(scope="module")
def imu_tk_session():
    """imu_tk's protocol: 50 s still, 36 hand-like motions of 1-2 s, pauses of 2.5-4 s, 100 Hz."""
    s = simulate_imu(seed=11)
    return s, fit_imu(s.accel, s.gyro, s.t)


def test_every_gyro_parameter_within_4_sd_and_the_stated_accuracy(imu_tk_session):
    s, cal = imu_tk_session
    g, t = cal.gyro, s.truth["gyro"]
    assert cal.converged and g.unit == "deg/s" and not g.undetermined and not g.quality["held_by_prior"]
    for key, z in _errors(cal, s.truth).items():
        assert np.all(np.abs(z) < 4), (key, z)
    assert np.max(np.abs(g.offset - t["offset"])) < 0.05  # °/s
    assert np.max(np.abs(g.scale / t["scale"] - 1)) < 0.003
    assert np.allclose(g.matrix, g.misalignment / g.scale[None, :])
    q = g.quality
    assert (q["poses"], q["motions"]) == (37, 36) and q["initial_still_s"] > 45
    miss = q["gravity_miss_deg"]
    assert miss["calibrated"] < 0.2 < miss["bias_only"] < miss["raw"] or miss["calibrated"] < 0.1 * miss["raw"], miss
    assert not q["bias"]["drift"]["significant"]


def test_uneven_sampling_is_integrated_at_the_true_intervals():
    s = simulate_imu(seed=12, drop=0.25)  # a quarter of the rows lost at random: steps of 10, 20, 30 ms
    cal = fit_imu(s.accel, s.gyro, s.t)
    z = _errors(cal, s.truth)
    assert all(np.all(np.abs(v) < 4) for v in z.values()), z
    evened = fit_imu(s.accel, s.gyro, np.arange(len(s.t)) * 0.01)  # ignoring the true times costs accuracy
    assert evened.gyro.quality["gravity_miss_deg"]["calibrated"] > 1.5 * cal.gyro.quality["gravity_miss_deg"]["calibrated"]


def test_motions_about_two_axes_name_the_third_scale_undetermined():
    s = simulate_imu(seed=13, axes=("x", "y"))
    cal = fit_imu(s.accel, s.gyro, s.t)
    g = cal.gyro
    assert any(u.startswith("no rotation about z between poses: the z scale is undetermined") for u in g.undetermined), \
        g.undetermined
    assert not any("about x" in u or "about y" in u for u in g.undetermined)
    assert "z-scale" in g.quality["held_by_prior"]
    assert g.uncertainty["scale"][2] > 0.1  # the prior's 0.2, barely narrowed
    assert np.max(np.abs(g.scale[:2] / s.truth["gyro"]["scale"][:2] - 1)) < 0.003


def test_a_bias_that_drifts_between_pauses_is_reported():
    s = simulate_imu(seed=14, bias_drift_dps=0.3)
    cal = fit_imu(s.accel, s.gyro, s.t)
    d = cal.gyro.quality["bias"]["drift"]
    assert d["significant"] and d["p_value"] < 1e-6 and min(d["spread"]) > 0.05
    steady = fit_imu(*(lambda x: (x.accel, x.gyro, x.t))(simulate_imu(seed=14)))
    assert np.all(cal.gyro.uncertainty["offset"] > 5 * steady.gyro.uncertainty["offset"])  # the spread's, not sd/√N


def test_a_knock_during_one_motion_is_left_out_and_named():
    s = simulate_imu(seed=18)
    a, b = s.truth["intervals"][5][1], s.truth["intervals"][6][0]  # the sixth motion
    gyro = s.gyro.copy()
    gyro[a + 20:a + 40] += np.array([40.0, -25.0, 10.0])  # 0.2 s of a knock the accelerometer's poses do not see
    cal = fit_imu(s.accel, gyro, s.t)
    q = cal.gyro.quality
    assert [o["motion"] for o in q["left_out"]] == [5] and q["left_out"][0]["miss_deg"] > 3
    first, last = q["left_out"][0]["rows"]
    assert q["motions"] == 35 and a - 60 < first < a + 20 and a + 40 < last < b + 60  # the rows of that motion
    assert all(np.all(np.abs(v) < 4) for v in _errors(cal, s.truth).values())


def test_a_gap_inside_a_motion_is_an_error_naming_the_rows():
    s = simulate_imu(seed=15)
    keep = np.ones(len(s.t), bool)
    first_motion = s.truth["intervals"][0][1]
    keep[first_motion + 40:first_motion + 70] = False  # 0.3 s lost in the middle of the first motion
    with pytest.raises(InputError, match=r"a gap of 0.31 s .* inside a motion, between rows \d+ and \d+"):
        fit_imu(s.accel[keep], s.gyro[keep], s.t[keep])


def test_too_few_motions_and_no_time_column_are_errors():
    s = simulate_imu(seed=16, motions=10)  # 11 poses: enough for the accelerometer, not for the gyroscope
    with pytest.raises(InputError, match="10 motions between 11 static poses; the gyroscope needs at least 12"):
        fit_imu(s.accel, s.gyro, s.t)
    with pytest.raises(InputError, match="needs a time column"):
        fit_imu(s.accel, s.gyro, None)


def test_host_time_stamps_in_bursts_are_evened_out():
    """bayescal record stamps the lines of one read with one host time (+1 µs each): bursts."""
    s = simulate_imu(seed=17)
    t = s.t.copy()
    burst = (np.arange(len(t)) // 5) * 5  # five lines a read
    t_host = 1.7e9 + t[burst] + (np.arange(len(t)) - burst) * 1e-6
    cal = fit_imu(s.accel, s.gyro, t_host)
    assert "bursts" in cal.gyro.quality["time"]
    assert np.all(np.abs(_errors(cal, s.truth)["scale"]) < 4)


@pytest.mark.slow
def test_intervals_cover_at_the_nominal_rate_over_seeds():
    z = {"offset": [], "scale": [], "misalignment": []}
    for seed in range(20):
        s = simulate_imu(seed=100 + seed)
        for k, v in _errors(fit_imu(s.accel, s.gyro, s.t), s.truth).items():
            z[k].extend(np.abs(v).tolist())
    for k, v in z.items():
        inside = np.mean(np.asarray(v) < 1.96)  # nominal 95 %
        assert 0.88 <= inside <= 0.99, (k, inside, len(v))
