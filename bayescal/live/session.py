"""A live fit of a session that is still arriving: readings in, the latest state out.

:class:`LiveSession` takes the readings of each sensor as they arrive (``add``), keeps the session
coverage (:class:`~bayescal.readings.sphere_coverage.SessionCoverage`, the figure ``record`` reports)
and, in its own thread (``start``), refits every sensor at most every :data:`INTERVAL` seconds
while new rows come in. The capture never waits for it: ``add`` only appends to a list under a
lock, and a fit works on a copy of the rows.

Each fit is :func:`bayescal.fit` with the sensor's default model, on at most :data:`BUCKETS`\\[-1]
rows: the session cleaned of rows at the ADC rails, then an evenly spaced subsample of the largest
bucket size it has (128, 512, 2 048 or 8 192 rows), so that the compiled programs are reused
(one per bucket) however long the session runs. With ``m`` of ``n`` rows fitted, the standard
errors (and the heading bound) are multiplied by ``√(m/n)``, the large-sample rate, and the state
says so (``fit_rows``, ``sd_scale``). The final ``bayescal fit FILE`` of the recording uses every
row.

:meth:`LiveSession.state` is the JSON the page and ``/state`` serve: ``samples``, ``rate_hz``,
``coverage`` (0–1: the least covered sensor's), ``sensors.<accel|mag>`` (``offset``,
``offset_sd``, ``scale``, ``scale_sd``, their sd as fractions of the field, the misalignment or soft
iron with its sd, ``verdict``, ``reasons``, ``heading_error_deg``, MotionCal's four figures,
``regions``), ``suggestion`` (:mod:`bayescal.live.suggest`: ``text``, ``direction``, ``sensor``)
and ``sd_reached`` for ``--until-sd``.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from bayescal.errors import BayescalError
from bayescal.fitting.sensor import fit
from bayescal.live.suggest import describe, next_orientation
from bayescal.readings.clean import saturated
from bayescal.readings.sphere_coverage import SessionCoverage
from bayescal.vocabulary import INT16_RAILS

BUCKETS = (128, 512, 2048, 8192)
INTERVAL = 0.25  # s: at most four fits a second
POINTS = 1500  # calibrated directions sent to the page per sensor
RATE_WINDOW = 2.0  # s of arrivals the rate is measured over
LIVE_SENSORS = ("accel", "mag")


def fit_rows(n: int) -> int:
    """The rows a live fit of ``n`` uses: the largest bucket not above ``n`` (0 below the first)."""
    fitting = [b for b in BUCKETS if b <= n]
    return fitting[-1] if fitting else 0


def subsample(x: np.ndarray, m: int) -> np.ndarray:
    """Exactly ``m`` evenly spaced rows of ``x`` (``len(x) >= m``), first and last included."""
    n = len(x)
    return x[np.floor(np.arange(m) * (n - 1) / max(m - 1, 1) + 0.5).astype(int)] if n > m else x


def _rough_sensor(x: np.ndarray) -> str:
    """An unnamed ``x,y,z`` triple: an accelerometer when its radius is about 1 g or 9.8 m/s², else a magnetometer."""
    c = x - x.mean(axis=0)
    r = float(np.median(np.linalg.norm(c, axis=1)))
    return "accel" if 0.5 < r < 2 or 5 < r < 20 else "mag"


class LiveSession:
    """See the module docstring. ``until_sd``: the fraction of the field every offset and scale sd must
    be below for :attr:`sd_reached`; ``dip_deg``: the dip of the heading bound (default 60°)."""

    def __init__(self, until_sd: float | None = None, dip_deg: float | None = None, interval: float = INTERVAL):
        self.until_sd, self.dip_deg, self.interval = until_sd, dip_deg, float(interval)
        self._lock = threading.Lock()
        self._rows: dict[str, list] = {}
        self._n: dict[str, int] = {}
        self._coverage: dict[str, SessionCoverage] = {}
        self._range: dict[str, tuple] = {}
        self._arrivals: list[tuple[float, int]] = []
        self.samples = 0
        self._t0 = time.monotonic()
        self._fits: dict[str, dict] = {}
        self._suggestion = None
        self._fitted_at = 0  # samples when the last fit started
        self._done_at = -1  # samples when the last finished fit started
        self.fits = 0
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self._names: dict[str, str] = {}

    # -- in ----------------------------------------------------------------------
    def add(self, arrays: dict, count: int | None = None):
        """New rows: ``{"accel": (k, 3), "mag": (k, 3), "xyz": ...}`` (finite rows of each); ``count``
        the rows of the stream they came from (default: the longest array)."""
        now = time.monotonic()
        with self._lock:
            for key, x in arrays.items():
                x = np.asarray(x, dtype=float).reshape(-1, 3)
                if not len(x):
                    continue
                name = self._name(key, x)
                self._rows.setdefault(name, []).append(x)
                self._n[name] = self._n.get(name, 0) + len(x)
                self._coverage.setdefault(name, SessionCoverage()).add(x)
                lo, hi = x.min(axis=0), x.max(axis=0)
                old = self._range.get(name)
                self._range[name] = (lo, hi) if old is None else (np.minimum(old[0], lo), np.maximum(old[1], hi))
            k = count if count is not None else max((len(x) for x in arrays.values()), default=0)
            self.samples += int(k)
            self._arrivals.append((now, self.samples))
            self._arrivals = [a for a in self._arrivals if a[0] >= now - RATE_WINDOW] or self._arrivals[-1:]
        self._wake.set()

    def _name(self, key, x):
        if key != "xyz":
            return key
        if "xyz" not in self._names:
            self._names["xyz"] = _rough_sensor(x) if len(x) >= 16 else "xyz"
        return self._names["xyz"]

    # -- the fit -----------------------------------------------------------------
    def start(self) -> "LiveSession":
        """Fit in a background thread until :meth:`stop`."""
        self._thread = threading.Thread(target=self._loop, name="bayescal-live-fit", daemon=True)
        self._thread.start()
        return self

    def stop(self, wait: float | None = None):
        """Stop fitting, after the fit in flight (at most ``wait`` s when given). Waiting matters: a jax
        program still running in a daemon thread when the interpreter exits can crash the process."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=wait)

    def _loop(self):
        while not self._stop.is_set():
            self._wake.wait(self.interval)
            self._wake.clear()
            if self._stop.is_set():
                break
            if self.sd_reached():  # the capture stops now: a fit started here would only delay its end
                continue
            started = time.monotonic()
            try:
                self.update()
            except Exception as e:  # shown on the page; the capture goes on
                self.error = e
            rest = self.interval - (time.monotonic() - started)
            if rest > 0:
                self._stop.wait(rest)

    def caught_up(self) -> bool:
        """True once a fit of every row added so far has finished."""
        with self._lock:
            return self.fits > 0 and self._done_at == self.samples

    def present(self) -> list[str]:
        """The sensors in the stream (one that prints a constant, a sketch's zeros for a missing chip, is not)."""
        with self._lock:
            return [k for k in LIVE_SENSORS if k in self._range and not np.all(self._range[k][1] == self._range[k][0])]

    def update(self) -> bool:
        """Refit every sensor on the rows so far (when there are new ones); True when something was fitted."""
        with self._lock:
            if self.samples == self._fitted_at:
                return False
            self._fitted_at = self.samples
            snap = {k: np.concatenate(v) for k, v in self._rows.items() if k in LIVE_SENSORS}
            self._rows = {k: [x] for k, x in snap.items()} | {k: v for k, v in self._rows.items() if k not in snap}
        fits = {}
        for sensor in self.present():
            fits[sensor] = self._fit_one(sensor, snap[sensor])
        suggestion = self._suggest(fits)
        with self._lock:
            self._fits, self._suggestion = fits, suggestion
            self._done_at = self._fitted_at
            self.fits += 1
        return True

    def _fit_one(self, sensor: str, x: np.ndarray) -> dict:
        x = x[~saturated(x, INT16_RAILS)]
        n = len(x)
        m = fit_rows(n)
        out = {"samples": n, "fit_rows": m, "fitted": False}
        if not m:
            out["status"] = f"collecting: the first fit at {BUCKETS[0]} readings"
            return out
        try:
            cal = fit(subsample(x, m), sensor=sensor, rails=None, max_rows=None, dip_deg=self.dip_deg)
        except BayescalError as e:
            out["status"] = str(e)
            return out
        scale_sd = float(np.sqrt(m / n))
        u = cal.uncertainty
        k = np.abs(np.asarray(cal.scale, dtype=float))
        radius = float(k.mean() * cal.field)
        off_sd = np.asarray(u["offset"], dtype=float) * scale_sd
        k_sd = np.asarray(u["scale"], dtype=float) * scale_sd
        q = cal.quality
        heading = q.get("heading_error_deg")
        worst = float(max(np.max(off_sd / radius), np.max(k_sd / k)))
        c = cal.apply(subsample(x, min(n, POINTS)))
        norms = np.linalg.norm(c, axis=1, keepdims=True)
        out.update({
            "fitted": True, "converged": bool(cal.converged), "model": cal.model, "field": cal.field,
            "sd_scale": scale_sd, "offset": _list(cal.offset), "offset_sd": _list(off_sd),
            "offset_sd_fraction": _list(off_sd / radius), "scale": _list(k), "scale_sd": _list(k_sd),
            "scale_sd_fraction": _list(k_sd / k),
            "misalignment": _list(cal.misalignment), "misalignment_sd": _list(np.asarray(u["misalignment"]) * scale_sd),
            "verdict": q.get("verdict"), "reasons": list(q.get("reasons", [])),
            "heading_error_deg": None if heading is None or not np.isfinite(heading) else float(heading) * scale_sd,
            "motioncal": {key: _num(v) for key, v in q.get("motioncal", {}).items()},
            "undetermined": list(cal.undetermined),
            "status": "fitted",
            "worst_sd_fraction": _num(worst),
            "_cal": cal, "_n": n, "_worst": worst,
            "_points": np.round(c / np.where(norms > 0, norms, 1), 3),
        })
        return out

    def _suggest(self, fits: dict):
        best = None
        for sensor, f in fits.items():
            if not f.get("fitted"):
                continue
            cal = f["_cal"]
            s = next_orientation(cal.theta, cal.cov, cal.model, cal.field, cal.sigma, f["_n"])
            s["worst_now"] *= f["sd_scale"]
            s["worst_after"] *= f["sd_scale"]
            if best is None or s["worst_now"] > best["worst_now"]:
                best = {**s, "sensor": sensor, "text": describe(sensor, s["direction"])}
        return best

    # -- out ---------------------------------------------------------------------
    def worst_sd_fraction(self) -> float:
        """The largest offset or scale sd, as a fraction of the field, over the sensors in the stream
        (inf until every one is fitted)."""
        with self._lock:
            fits = dict(self._fits)
        present = self.present()
        if not present or any(not fits.get(s, {}).get("fitted") for s in present):
            return float("inf")
        return max(fits[s]["_worst"] for s in present)

    def sd_reached(self) -> bool:
        return self.until_sd is not None and self.worst_sd_fraction() < self.until_sd

    def rate(self) -> float:
        with self._lock:
            a = self._arrivals
            if len(a) < 2 or a[-1][0] == a[0][0]:
                return 0.0
            return (a[-1][1] - a[0][1]) / (a[-1][0] - a[0][0])

    def state(self, points: bool = False) -> dict:
        """The JSON state (see the module docstring); ``points``: the calibrated directions for the page."""
        with self._lock:
            fits = dict(self._fits)
            cover = {k: (sc.coverage(), sc.hit.astype(int).tolist()) for k, sc in self._coverage.items()}
            suggestion = self._suggestion
            samples, fit_count = self.samples, self.fits
        present = self.present()
        sensors = {}
        for s in present:
            f = {k: v for k, v in fits.get(s, {"fitted": False, "status": "waiting for the first fit"}).items()
                 if not k.startswith("_")}
            f["coverage"], f["regions"] = cover[s]
            if points and "_points" in fits.get(s, {}):
                f["points"] = fits[s]["_points"].tolist()
            sensors[s] = f
        worst = self.worst_sd_fraction()
        out = {
            "samples": samples, "elapsed_s": round(time.monotonic() - self._t0, 3), "rate_hz": round(self.rate(), 2),
            "coverage": min((sensors[s]["coverage"] for s in sensors), default=0.0),
            "sensors": sensors, "suggestion": suggestion,
            "worst_sd_fraction": None if not np.isfinite(worst) else worst,
            "until_sd": self.until_sd, "sd_reached": self.sd_reached(), "fits": fit_count,
            "error": None if self.error is None else str(self.error),
        }
        return out

    def line(self) -> str:
        """The live numbers and the suggestion as one line of text, for the terminal."""
        st = self.state()
        parts = []
        for s, f in st["sensors"].items():
            if f.get("fitted"):
                w = f["worst_sd_fraction"]
                parts.append(f"{s} {f['verdict']}, worst sd " + ("undetermined" if w is None else f"{100 * w:.2g}%"))
        if st["suggestion"]:
            parts.append("next: " + st["suggestion"]["text"])
        return "  ".join(parts)


def _list(a):
    """A nested list for JSON: non-finite entries (an undetermined parameter's sd) become None."""
    a = np.asarray(a, dtype=float)
    return [_list(v) for v in a] if a.ndim > 1 else [_num(v) for v in a.round(9)]


def _num(v):
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if np.isfinite(v) else None
