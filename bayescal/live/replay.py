"""``bayescal view FILE``: a recorded session fed to a :class:`~bayescal.live.session.LiveSession` at
the pace it was recorded.

The pace comes from the file's time column (``t_host`` of a ``bayescal record`` file, or ``t``,
``TimeUS``...: :mod:`bayescal.readings.columns`), else from ``rate`` rows a second. ``speed``
multiplies it (``speed=0``: every row at once). Rows go in blocks of :data:`TICK` seconds of
recording, so the page sees the session grow as it did.
"""

from __future__ import annotations

import threading
import time

import numpy as np

TICK = 0.1  # s of recording per block
DEFAULT_RATE = 100.0  # rows a second when the file has no time column


def _schedule(readings, rate: float) -> np.ndarray:
    """Seconds from the start at which each row arrived."""
    n = readings.n
    t = readings.time
    if t is not None and len(t) == n and np.all(np.isfinite(t)) and np.all(np.diff(t) >= 0) and t[-1] > t[0]:
        return np.asarray(t, dtype=float) - float(t[0])
    return np.arange(n) / float(rate)


def replay(readings, session, speed: float = 1.0, rate: float = DEFAULT_RATE,
           stop: threading.Event | None = None) -> int:
    """Feed ``readings`` (:class:`~bayescal.readings.formats.Readings`) to ``session``; returns the rows fed."""
    arrays = {k: np.asarray(v, dtype=float) for k, v in readings.arrays.items() if k in ("accel", "mag", "xyz")}
    n = readings.n
    if not arrays or not n:
        return 0
    at = _schedule(readings, rate)
    start = time.monotonic()
    i = 0
    while i < n and not (stop is not None and stop.is_set()):
        if speed > 0:
            j = int(np.searchsorted(at, at[i] + TICK, side="left"))
            j = max(j, i + 1)
        else:
            j = n
        block = {k: v[i:j][np.all(np.isfinite(v[i:j]), axis=1)] for k, v in arrays.items()}
        session.add(block, j - i)
        i = j
        if speed > 0 and i < n:
            wait = start + at[i] / speed - time.monotonic()
            if wait > 0:
                (stop.wait(wait) if stop is not None else time.sleep(wait))
    return i
