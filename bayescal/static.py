"""Static-interval detection for accelerometer sessions (as imu_tk does), and one pose per interval.

A moving accelerometer measures gravity plus linear acceleration, so only the
samples taken at rest belong in its calibration. Following imu_tk (Tedaldi,
Pretto, Menegatti, ICRA 2014), the detector slides a centred window over the
readings and computes the windowed variance of each axis; their sum ``v_i`` is
compared with ``threshold × v_ref``, where ``v_ref`` is the variance of the
quietest full window of the session (imu_tk uses an initial still period; the
quietest stretch needs no such period). Runs of consecutive samples below the
threshold that last at least ``min_duration_s`` (or ``min_rows``) are the
static intervals. Because a sample is static only when its whole window is,
each detected interval is the true pause shrunk by about half a window at each
end, which keeps the edges of the motion out.

A session without any pause has a quietest stretch too, so the threshold alone
would call its slowest moments static. The detector therefore anchors
``v_ref`` to the sensor noise seen in first differences (``Δr`` of white noise
has twice its variance; smooth motion barely changes from one sample to the
next, so a robust estimate from differences is the noise even during motion):
if the quietest window is more than ``max_quiet_ratio`` times that noise, the
session has no static stretch and no interval is returned. The generous
default (50) leaves room for sensors whose output is low-pass filtered, where
differences understate the noise.

Each interval becomes one pose: the mean reading, and the per-sample noise sd
within the interval (pooled over the axes); the pose mean has sd ``sd/√len``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .errors import InputError

MIN_POSES = 9


class StaticPoses(NamedTuple):
    """``poses`` (m×3) mean reading per interval, ``sd`` (m) per-sample noise sd, ``intervals`` [(start, stop)]."""

    poses: np.ndarray
    sd: np.ndarray
    intervals: list

    @property
    def counts(self) -> np.ndarray:
        return np.array([b - a for a, b in self.intervals], dtype=int)


def _as_readings(accel) -> np.ndarray:
    x = np.asarray(accel, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"accelerometer readings must be (n, 3), got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise InputError("accelerometer readings contain non-finite values", hint="drop those rows first")
    return x


def sliding_variance(x, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Sum over axes of the variance in a centred window of ``window`` rows, and a mask of full windows.

    Near the ends the window is truncated (at least half of it is used).
    """
    n = len(x)
    h = window // 2
    xc = x - x.mean(axis=0)
    c1 = np.vstack([np.zeros((1, 3)), np.cumsum(xc, axis=0)])
    c2 = np.vstack([np.zeros((1, 3)), np.cumsum(xc * xc, axis=0)])
    i = np.arange(n)
    lo, hi = np.clip(i - h, 0, n), np.clip(i + h + 1, 0, n)
    cnt = (hi - lo)[:, None].astype(float)
    s1, s2 = c1[hi] - c1[lo], c2[hi] - c2[lo]
    var = (s2 - s1 * s1 / cnt) / np.maximum(cnt - 1, 1)
    return np.clip(var, 0, None).sum(axis=1), (hi - lo) == 2 * h + 1


def noise_variance_from_differences(x) -> float:
    """Robust white-noise variance (summed over axes) from first differences: ``(1.4826·MAD(Δ))² / 2``."""
    d = np.diff(x, axis=0)
    mad = np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    return float(np.sum((1.4826 * mad) ** 2 / 2.0))


def _quantisation_variance(x) -> float:
    """``q²/12`` summed over axes, ``q`` the smallest nonzero step of each axis (0 if none)."""
    out = 0.0
    for k in range(3):
        d = np.abs(np.diff(np.unique(x[:, k])))
        d = d[d > 0]
        if d.size:
            out += float(d.min()) ** 2 / 12.0
    return out


def detect_static_rows(accel, window: int = 101, threshold: float = 6.0, min_rows: int | None = None,
                       max_quiet_ratio: float = 50.0) -> list[tuple[int, int]]:
    """Static intervals by row index, for readings without a time column.

    ``window``: rows in the sliding window (made odd); ``min_rows``: the
    shortest interval kept (default half a window). Returns ``[(start, stop)]``,
    ``stop`` exclusive.
    """
    x = _as_readings(accel)
    window = int(window)
    if window < 5:
        raise InputError(f"static window of {window} rows is too short", hint="use at least 5 rows (imu_tk uses about 1 s)")
    window += 1 - window % 2
    if threshold <= 1.0:
        raise InputError(f"static threshold {threshold} must be above 1 (it multiplies the quietest variance)")
    min_rows = window // 2 if min_rows is None else int(min_rows)
    n = len(x)
    if n < window:
        raise InputError(
            f"only {n} rows, fewer than one static window ({window} rows)",
            hint="record longer, or pass --static rows to use every row as a pose",
        )
    v, full = sliding_variance(x, window)
    floor = _quantisation_variance(x)
    v_ref = max(float(v[full].min()), floor)
    noise = max(noise_variance_from_differences(x), floor)
    if v_ref <= 0 or noise <= 0 or v_ref > max_quiet_ratio * noise:
        return []
    static = v <= threshold * v_ref
    edges = np.flatnonzero(np.diff(np.concatenate([[0], static.astype(np.int8), [0]])))
    runs = [(int(a), int(b)) for a, b in zip(edges[0::2], edges[1::2])]
    return [(a, b) for a, b in runs if b - a >= max(min_rows, 2)]


def sample_interval(t) -> float:
    """The median sampling interval of a time column (seconds), checking it increases."""
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or len(t) < 2 or not np.all(np.isfinite(t)):
        raise InputError("the time column must be finite numbers, one per row")
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.flatnonzero(d <= 0)[0])
        raise InputError(f"time does not increase at row {i + 2} ({t[i]} then {t[i + 1]})", hint="sort the rows by time or drop repeats")
    return float(np.median(d))


def detect_static(t, accel, window_s: float = 1.0, threshold: float = 6.0, min_duration_s: float = 0.5,
                  max_quiet_ratio: float = 50.0) -> list[tuple[int, int]]:
    """Static intervals ``[(start, stop)]`` (row indices, ``stop`` exclusive) of a timed accelerometer session.

    ``t``: time in seconds (``None``: by row index, :func:`detect_static_rows`
    with its default window of 101 rows). ``window_s``: sliding-window length;
    ``threshold``: multiple of the quietest window's variance; ``min_duration_s``:
    the shortest interval kept. See the module docstring.
    """
    x = _as_readings(accel)
    if t is None:
        return detect_static_rows(x, threshold=threshold, max_quiet_ratio=max_quiet_ratio)
    if len(t) != len(x):
        raise InputError(f"{len(t)} times for {len(x)} readings")
    dt = sample_interval(t)
    window = max(5, int(round(window_s / dt)))
    min_rows = max(2, int(round(min_duration_s / dt)))
    return detect_static_rows(x, window, threshold, min_rows, max_quiet_ratio)


def poses_from_intervals(accel, intervals) -> StaticPoses:
    """One pose per interval: mean reading and per-sample noise sd (pooled over the axes)."""
    x = _as_readings(accel)
    poses, sds = [], []
    for a, b in intervals:
        seg = x[a:b]
        poses.append(seg.mean(axis=0))
        sds.append(float(np.sqrt(np.mean(seg.var(axis=0, ddof=1)))) if len(seg) > 1 else float("nan"))
    return StaticPoses(np.array(poses).reshape(-1, 3), np.array(sds), list(intervals))


def distinct_poses(poses, min_angle_deg: float = 10.0) -> int:
    """How many poses differ in direction by more than ``min_angle_deg`` from every earlier distinct one.

    Directions are taken about the centre of the poses (the mean of the most
    extreme ones), so raw counts with a large offset are fine.
    """
    p = np.asarray(poses, dtype=float)
    if len(p) == 0:
        return 0
    centre = 0.5 * (p.max(axis=0) + p.min(axis=0)) if len(p) > 1 else np.zeros(3)
    u = p - centre
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
    cos_min = np.cos(np.radians(min_angle_deg))
    reps = []
    for v in u:
        if all(float(v @ r) < cos_min for r in reps):
            reps.append(v)
    return len(reps)


def require_poses(sp: StaticPoses, minimum: int = MIN_POSES, path=None) -> StaticPoses:
    """Raise an :class:`InputError` that says what to do when fewer than ``minimum`` distinct poses were found."""
    k = distinct_poses(sp.poses)
    if k < minimum:
        found = f"{len(sp.intervals)} static interval{'s' if len(sp.intervals) != 1 else ''}"
        raise InputError(
            f"only {k} distinct static poses ({found}) for the accelerometer fit, which needs at least {minimum}",
            path=path,
            hint=(
                "hold the board still for 2-3 s in each of 12 or more different orientations "
                "(faces up and down, on each edge, tilted between), moving it between pauses; "
                "or pass --static all if every row is already a static pose"
            ),
        )
    return sp


def static_poses(t, accel, minimum: int = MIN_POSES, path=None, **options) -> StaticPoses:
    """Detect static intervals (:func:`detect_static`) and average each into one pose.

    Returns :class:`StaticPoses` ``(poses, sd, intervals)``; raises an
    :class:`InputError` when fewer than ``minimum`` distinct poses are found.
    """
    x = _as_readings(accel)
    intervals = detect_static(t, x, **options)
    return require_poses(poses_from_intervals(x, intervals), minimum, path)
