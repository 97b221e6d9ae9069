"""Static-interval detection (imu_tk style) on simulated sessions with pauses, and in pure motion."""

import numpy as np
import pytest

from bayescal.errors import InputError
from bayescal.readings.static import detect_static, detect_static_rows, distinct_poses, sliding_variance, static_poses
from bayescal.sim.pair import simulate_pauses

WINDOW_S = 1.0


def _check_every_pause_found(session, intervals, rate_hz=100.0):
    """Each true pause holds exactly one detected interval, each detected interval lies in a pause."""
    margin = int(0.05 * rate_hz)  # the smooth start of motion is slower than the noise for a few samples
    for a, b in session.intervals:
        inside = [(c, d) for c, d in intervals if c >= a - margin and d <= b + margin]
        assert len(inside) == 1, f"pause {a}:{b} -> {inside}"
        c, d = inside[0]
        # shrunk by about half a window at each end, not more than a window in all
        assert (b - a) - (d - c) <= WINDOW_S * rate_hz + 2 * margin
    for c, d in intervals:
        assert session.static[c:d].mean() > 0.97, (c, d)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_pause_is_found(seed):
    s = simulate_pauses(n_poses=20, seed=seed)
    intervals = detect_static(s.t, s.accel, window_s=WINDOW_S)
    assert len(intervals) == len(s.intervals) == 20
    _check_every_pause_found(s, intervals)


def test_short_pauses_and_faster_rate():
    s = simulate_pauses(n_poses=15, rate_hz=200.0, pause_s=(1.0, 1.5), move_s=(0.5, 1.0), seed=7)
    intervals = detect_static(s.t, s.accel, window_s=0.5, min_duration_s=0.2)
    assert len(intervals) == 15
    margin = 10
    for a, b in s.intervals:
        assert sum(1 for c, d in intervals if c >= a - margin and d <= b + margin) == 1


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_pure_motion_finds_none(seed):
    s = simulate_pauses(seed=seed, motion_only=True, duration_s=60.0)
    assert not s.static.any()
    assert detect_static(s.t, s.accel, window_s=WINDOW_S) == []
    with pytest.raises(InputError, match="distinct static poses"):
        static_poses(s.t, s.accel)


def test_rows_variant_without_time():
    s = simulate_pauses(n_poses=12, seed=4)
    by_rows = detect_static_rows(s.accel, window=101)
    by_time = detect_static(s.t, s.accel, window_s=1.01)
    assert by_rows == by_time
    assert detect_static(None, s.accel) == by_rows
    assert len(by_rows) == 12


def test_static_poses_average_and_noise():
    s = simulate_pauses(n_poses=16, seed=5, noise=0.003)
    sp = static_poses(s.t, s.accel)
    assert len(sp.poses) == 16 and sp.poses.shape == (16, 3)
    # Each pose is the mean of its interval; the per-sample sd is the simulated noise in counts
    # (0.003 g at about 16384 counts per g, within the spread of the scales and the estimate).
    a, b = sp.intervals[3]
    np.testing.assert_allclose(sp.poses[3], s.accel[a:b].mean(axis=0))
    counts_sd = 0.003 * np.mean(s.truth["scale"])
    assert np.all(np.abs(sp.sd / counts_sd - 1) < 0.25)
    assert np.all(sp.counts == [d - c for c, d in sp.intervals])
    # The pose directions are those of the true orientations: compare with the true pause means.
    true_means = np.array([s.accel[c:d][s.static[c:d]].mean(axis=0) for c, d in s.intervals])
    assert np.max(np.linalg.norm(sp.poses - true_means, axis=1)) < 5 * counts_sd / np.sqrt(50)


def test_too_few_poses_is_an_error_that_says_what_to_do():
    s = simulate_pauses(n_poses=6, seed=6)
    assert len(detect_static(s.t, s.accel)) == 6
    with pytest.raises(InputError, match=r"only 6 distinct static poses.*at least 9.*hold the board still"):
        static_poses(s.t, s.accel)


def test_repeated_orientation_counts_once():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(5, 3))
    poses = np.vstack([base, base + 1e-3, base * 1.001])
    assert distinct_poses(poses) == 5


def test_sliding_variance_matches_direct():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(300, 3)) * [1.0, 2.0, 3.0] + 1e4
    v, full = sliding_variance(x, 21)
    i = 150
    assert full[i] and not full[3]
    assert v[i] == pytest.approx(x[i - 10:i + 11].var(axis=0, ddof=1).sum(), rel=1e-9)


def test_bad_time_column():
    s = simulate_pauses(n_poses=10, seed=0)
    t = s.t.copy()
    t[100] = t[99]  # equal timestamps (lines read together) are one instant: fine
    assert detect_static(t, s.accel) == detect_static(s.t, s.accel)
    t[100] = t[98]
    with pytest.raises(InputError, match="time goes back at row 101"):
        detect_static(t, s.accel)
    with pytest.raises(InputError, match="fewer than one static window"):
        detect_static(s.t[:50], s.accel[:50])
