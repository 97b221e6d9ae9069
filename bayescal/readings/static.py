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

Memory stays bounded for long files (10 million rows at 1 kHz is under three
hours): the sliding variance is computed block by block (:data:`BLOCK_ROWS`
rows, with half a window either side) from cumulative sums that are centred per
block, so no temporary is larger than a block and the sums never grow with the
file; the noise and quantisation estimates use at most :data:`SAMPLE_ROWS`
evenly spaced rows. What grows with the file is the variance itself (one float
a row) and the static mask (one byte a row).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from bayescal.errors import InputError
from bayescal.medians import median
from bayescal.readings.clean import saturated
from bayescal.vocabulary import MIN_ROWS, STATIC_MODES

MIN_POSES = 9
BLOCK_ROWS = 1 << 16  # rows per block of the sliding variance
SAMPLE_ROWS = 1 << 20  # at most this many differences / rows for the noise and quantisation estimates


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


def sliding_variance(x, window: int, block: int = BLOCK_ROWS) -> tuple[np.ndarray, np.ndarray]:
    """Sum over axes of the variance in a centred window of ``window`` rows, and a mask of full windows.

    Near the ends the window is truncated (at least half of it is used). Computed
    ``block`` rows at a time from cumulative sums of the block (plus half a window
    either side) centred on its own mean: temporaries of a block's size, and no
    loss of precision from sums that grow over a long file.
    """
    x = np.asarray(x, dtype=float)
    n = len(x)
    h = window // 2
    block = max(int(block), 1)
    v = np.empty(n)
    for start in range(0, n, block):
        stop = min(start + block, n)
        lo0, hi0 = max(start - h, 0), min(stop + h, n)  # the rows any window of this block touches
        seg = x[lo0:hi0]
        seg = seg - seg.mean(axis=0)
        c1 = np.zeros((len(seg) + 1, 3))
        c2 = np.zeros((len(seg) + 1, 3))
        np.cumsum(seg, axis=0, out=c1[1:])
        np.cumsum(seg * seg, axis=0, out=c2[1:])
        i = np.arange(start, stop)
        lo, hi = np.maximum(i - h, 0) - lo0, np.minimum(i + h + 1, n) - lo0
        cnt = (hi - lo)[:, None].astype(float)
        s1, s2 = c1[hi] - c1[lo], c2[hi] - c2[lo]
        var = (s2 - s1 * s1 / cnt) / np.maximum(cnt - 1, 1)
        v[start:stop] = np.clip(var, 0, None).sum(axis=1)
    full = np.zeros(n, dtype=bool)
    full[h:n - h] = True  # rows whose window lies inside the file
    return v, full


def _sample_rows(n: int, limit: int = SAMPLE_ROWS):
    """All of ``range(n)`` (a slice) up to ``limit`` rows, else ``limit`` evenly spaced row indices."""
    return slice(0, n) if n <= limit else np.linspace(0, n - 1, limit).astype(np.int64)


def noise_variance_from_differences(x) -> float:
    """Robust white-noise variance (summed over axes) from first differences: ``(1.4826·MAD(Δ))² / 2``.

    A long file uses :data:`SAMPLE_ROWS` evenly spaced differences (the median of a
    million is as good as the median of all).
    """
    x = np.asarray(x, dtype=float)
    i = _sample_rows(len(x) - 1)
    total = 0.0
    for k in range(3):  # one axis at a time: temporaries of one column
        d = np.diff(x[:, k]) if isinstance(i, slice) else x[i + 1, k] - x[i, k]
        d -= median(d)
        np.abs(d, out=d)
        total += (1.4826 * float(median(d))) ** 2 / 2.0
    return total


def _quantisation_variance(x) -> float:
    """``q²/12`` summed over axes, ``q`` the smallest nonzero step of each axis (0 if none).

    A long file looks at :data:`SAMPLE_ROWS` evenly spaced rows: for quantised
    readings that is the same step; for unquantised ones both are negligible.
    """
    out = 0.0
    rows = _sample_rows(len(x))
    for k in range(3):
        d = np.abs(np.diff(np.unique(x[rows, k])))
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
    v, _ = sliding_variance(x, window)
    floor = _quantisation_variance(x)
    h = window // 2
    v_ref = max(float(v[h:n - h].min()), floor)  # the full windows (n >= window), without a masked copy
    noise = max(noise_variance_from_differences(x), floor)
    if v_ref <= 0 or noise <= 0 or v_ref > max_quiet_ratio * noise:
        return []
    static = v <= threshold * v_ref
    edges = np.flatnonzero(np.diff(np.concatenate([[0], static.astype(np.int8), [0]])))
    runs = [(int(a), int(b)) for a, b in zip(edges[0::2], edges[1::2])]
    return [(a, b) for a, b in runs if b - a >= max(min_rows, 2)]


def sample_interval(t, path=None) -> float:
    """The median sampling interval of a time column (seconds), checking it never goes back.

    Equal timestamps (two readings that arrived in one read of the port) are one instant: they
    are allowed, and left out of the median. Host timestamps taken per read come in bursts (lines
    microseconds apart, then a gap): when the median is under half the mean interval, the mean is
    the sampling interval."""
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or len(t) < 2 or not np.all(np.isfinite(t)):
        raise InputError("the time column must be finite numbers, one per row", path=path)
    for start in range(0, len(t) - 1, SAMPLE_ROWS):  # block by block: no n-long temporaries
        d = np.diff(t[start:start + SAMPLE_ROWS + 1])
        if np.any(d < 0):
            i = start + int(np.flatnonzero(d < 0)[0])
            raise InputError(f"time goes back at row {i + 2} ({t[i]} then {t[i + 1]})", path=path,
                             hint="sort the rows by time")
    i = _sample_rows(len(t) - 1)
    d = np.diff(t) if isinstance(i, slice) else t[i + 1] - t[i]
    d = d[d > 0]
    if not d.size:
        raise InputError("every row has the same time", path=path, hint="is the time column right?")
    median, mean = float(np.median(d)), float(t[-1] - t[0]) / (len(t) - 1)
    return mean if bursty(median, mean) else median


def bursty(median_step: float, mean_step: float) -> bool:
    """Host time stamps taken per read of a port: a median step under half the mean one (lines microseconds
    apart, then a gap); the sampling interval is then the mean."""
    return median_step < 0.5 * mean_step


def detect_static(t, accel, window_s: float = 1.0, threshold: float = 6.0, min_duration_s: float = 0.5,
                  max_quiet_ratio: float = 50.0, path=None) -> list[tuple[int, int]]:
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
        raise InputError(f"{len(t)} times for {len(x)} readings", path=path)
    dt = sample_interval(t, path)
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


# -- poses for a fit ----------------------------------------------------------------------------


def select_static(accel, t, static: str = "auto", minimum: int = 9, source=None, **options):
    """``(mode, intervals or None)``: ``None`` means every row is a pose (for ``"low-motion"``: row indices).

    With ``static="auto"`` and a time column, pauses are detected; a recording with too few of them
    (hand-turned without stopping) gives ``mode = "low-motion"`` and, in place of intervals, the row
    indices of its calmer half (:func:`low_motion_rows`) instead of an error. An explicit ``"time"`` or
    ``"rows"`` still needs ``minimum`` distinct poses.

    Drop saturated rows first (:func:`drop_saturated`): a reading at an ADC rail
    must not be averaged into a pose. Memory and time stay proportional to the
    rows with small constants (:mod:`bayescal.readings.static` works block by block).
    """
    if static not in STATIC_MODES:
        raise InputError(f"unknown --static {static!r}", hint=f"choose one of {', '.join(STATIC_MODES)}")
    mode = static
    if mode == "auto":
        mode = "time" if t is not None else "all"
    if mode == "all":
        return mode, None
    if mode == "time":
        if t is None:
            raise InputError("--static time needs a time column (t, time or timestamp)", path=source,
                             hint="use --static rows to detect pauses by row index, or --static all")
        intervals = detect_static(t, accel, path=source, **options)
    else:
        intervals = detect_static_rows(accel, **options)
    sp = poses_from_intervals(accel, intervals)
    if static == "auto" and distinct_poses(sp.poses) < max(minimum, MIN_ROWS):  # too few to fit on
        # a hand-turned recording without pauses: its calmest rows, the rest of the motion in the noise
        return LOW_MOTION, low_motion_rows(accel, t)
    require_poses(sp, minimum, path=source)
    return mode, intervals


LOW_MOTION = "low-motion"
LOW_MOTION_KEEP = 0.5  # the calmer half of the rows
LOW_MOTION_WARNING = ("no pauses found: the accelerometer is fitted to the calmer half of the rows, and the motion "
                      "left in them counts as noise; for a better calibration hold the board still for 2-3 s in "
                      "each of 12 or more orientations")


def low_motion_rows(accel, t=None, window_s: float = 0.5, window_rows: int = 51) -> np.ndarray:
    """The row indices (in order) of the calmer half of a continuous accelerometer recording: those
    whose sliding-window variance (half a second, or ``window_rows``) is at most its median."""
    x = _as_readings(accel)
    window = window_rows
    if t is not None and len(t) == len(x):
        try:
            window = int(round(window_s / sample_interval(t)))
        except InputError:
            pass
    window = max(5, min(window, len(x) - (len(x) + 1) % 2))
    window += 1 - window % 2
    if len(x) < window:
        return np.arange(len(x))
    v, full = sliding_variance(x, window)
    v = np.where(full, v, np.inf)
    keep = v <= np.quantile(v[full], LOW_MOTION_KEEP)
    return np.flatnonzero(keep)


def pose_means(x, intervals):
    """The mean reading of each static pose ``intervals = [(start, stop), ...]``, as an (poses, 3) array."""
    return np.array([x[a:b].mean(axis=0) for a, b in intervals]).reshape(-1, 3)


def drop_saturated(arrays: dict, rails: dict, t=None, lines=None):
    """Drop the rows where any sensor reads an ADC rail, before static poses are averaged.

    ``arrays``: ``{"accel": (n, 3), "mag": (n, 3)}`` (paired rows; one sensor
    is fine); ``rails``: the rail values of each sensor in its units
    (:meth:`bayescal.readings.formats.Readings.rails`; ``None`` or ``()`` keeps them).
    The mask is :func:`bayescal.readings.clean.saturated`, the rows ``clean`` itself
    drops. Returns ``(arrays, t, lines, info, rows)`` with ``info[sensor] =
    {"saturated_rows": k[, "saturated_first_line": line]}`` for each sensor
    that had any, in the form of ``Calibration.quality``, and ``rows`` the
    original index of each kept row (None when none was dropped).
    """
    n = len(next(iter(arrays.values())))
    lines = None if lines is None or len(lines) != n else np.asarray(lines)
    drop = np.zeros(n, dtype=bool)
    info = {}
    for name, x in arrays.items():
        at = saturated(x, rails.get(name))
        if at.any():
            info[name] = {"saturated_rows": int(at.sum())}
            if lines is not None:
                info[name]["saturated_first_line"] = int(lines[np.argmax(at)])
            drop |= at
    if not drop.any():
        return arrays, t, lines, info, None
    keep = ~drop
    return ({k: x[keep] for k, x in arrays.items()}, None if t is None else np.asarray(t)[keep],
            None if lines is None else lines[keep], info, np.flatnonzero(keep))


def original_intervals(intervals, rows):
    """Intervals in kept rows ``[(a, b)]`` as rows of the file (``rows``: from :func:`drop_saturated`)."""
    if rows is None:
        return [(int(a), int(b)) for a, b in intervals]
    return [(int(rows[a]), int(rows[b - 1]) + 1) for a, b in intervals]
