"""From a timed accelerometer + gyroscope session to what the gyroscope fit needs: the static poses,
the motions between them, and the gyro bias with its drift.

- **Poses.** The accelerometer's static intervals (:func:`bayescal.readings.static.detect_static`,
  imu_tk's detector), the first of which is the initial still period.
- **Motions.** The rows from the last row of one interval to the first row of the next, both
  included. Each is integrated at its own time stamps. A step longer than :data:`GAP_FACTOR` times
  the median interval inside a motion is an error naming the rows: the rotation during a gap is
  unknown.
- **Bias.** The mean gyro reading over every static row (the initial still period and every pause).
  Its standard error is the larger of the white-noise one (``sd/√N``) and the scatter of the
  interval means (``spread/√K``), so a bias that wanders is not claimed to ``sd/√N``.
- **Drift.** The interval means are compared with a chi-square test against one constant bias
  (``Σ n_k |m_k − b|² / σ²`` on ``3 (K − 1)`` degrees of freedom, σ the pooled within-interval sd
  per axis). ``significant`` is ``p < 0.01``: the bias moved between pauses by more than the noise
  explains. Temperature is the usual cause.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bayescal.errors import InputError
from bayescal.posterior.checks import chi2_sf

GAP_FACTOR = 10.0
MIN_MOTIONS = 12  # 9 parameters, two degrees of freedom a motion, and every axis turned more than once
DRIFT_P = 0.01


@dataclass
class Motions:
    """Padded motions: ``rates`` (K, L, 3) raw gyro rows, ``dt`` (K, L) the step after each row (0 as padding),
    ``rows`` [(first, last)] per motion, and the poses ``before`` / ``after`` (K, 3) raw accelerometer means."""

    rates: np.ndarray
    dt: np.ndarray
    rows: list
    before: np.ndarray
    after: np.ndarray


def motions_between(t, accel, gyro, intervals, lines=None, source=None) -> Motions:
    """The motions between consecutive static ``intervals`` [(start, stop)] (see the module docstring)."""
    t = np.asarray(t, dtype=float)
    if len(intervals) - 1 < MIN_MOTIONS:
        raise InputError(f"{len(intervals) - 1} motions between {len(intervals)} static poses; the gyroscope needs "
                         f"at least {MIN_MOTIONS}", path=source,
                         hint="turn the board to a new orientation and hold it still 2-4 s, many times (imu_tk: ~36)")
    steps = np.diff(t)
    median = float(np.median(steps[steps > 0])) if np.any(steps > 0) else 0.0
    spans = [(b - 1, a2) for (_, b), (a2, _) in zip(intervals[:-1], intervals[1:])]
    length = max(last - first + 1 for first, last in spans)
    k = len(spans)
    rates = np.zeros((k, length, 3))
    dt = np.zeros((k, length))
    for i, (first, last) in enumerate(spans):
        seg = np.asarray(gyro[first:last + 1], dtype=float)
        d = steps[first:last]
        big = np.flatnonzero(d > GAP_FACTOR * median)
        if big.size:
            j = first + int(big[0])
            where = (f"lines {int(lines[j])} and {int(lines[j + 1])}" if lines is not None
                     else f"rows {j + 1} and {j + 2}")
            raise InputError(f"a gap of {d[big[0]]:.3g} s ({d[big[0]] / median:.0f}x the median interval) inside a "
                             f"motion, between {where}", path=source,
                             hint="the rotation during a gap is unknown: record without dropped samples, or cut the "
                                  "session there")
        rates[i, :len(seg)] = seg
        dt[i, :len(d)] = d
    before = np.array([np.mean(accel[a:b], axis=0) for a, b in intervals[:-1]])
    after = np.array([np.mean(accel[a:b], axis=0) for a, b in intervals[1:]])
    return Motions(rates, dt, spans, before, after)


def bias_and_drift(gyro, intervals) -> dict:
    """The gyro bias from every static row, its standard error, and the drift test (module docstring)."""
    segs = [np.asarray(gyro[a:b], dtype=float) for a, b in intervals if b - a >= 2]
    n = np.array([len(s) for s in segs], dtype=float)
    means = np.array([s.mean(axis=0) for s in segs])
    b = (means * n[:, None]).sum(axis=0) / n.sum()
    within = np.array([s.var(axis=0, ddof=1) for s in segs])
    sigma2 = (within * (n[:, None] - 1)).sum(axis=0) / (n - 1).sum()  # pooled, per axis
    white = np.sqrt(sigma2 / n.sum())
    spread = means.std(axis=0, ddof=1) if len(segs) > 1 else np.zeros(3)
    chi2 = float(np.sum(n[:, None] * (means - b) ** 2 / sigma2))
    dof = 3 * (len(segs) - 1)
    p = chi2_sf(chi2, dof) if dof > 0 else 1.0
    sd = np.maximum(white, spread / np.sqrt(len(segs))) if p < DRIFT_P else white
    return {"offset": b, "offset_sd": sd, "noise_sd": np.sqrt(sigma2), "intervals": len(segs),
            "drift": {"spread": spread.tolist(), "chi2": chi2, "dof": dof, "p_value": p,
                      "significant": bool(p < DRIFT_P), "test": "chi-square of the interval means against one bias"}}
