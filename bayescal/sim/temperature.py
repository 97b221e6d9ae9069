"""Warming sessions: a simulated sensor whose offsets follow a temperature that rises during the capture.

``warm(session, from_c, to_c, slope)`` takes a :class:`bayescal.sim.sensor.Session` and returns a
:class:`WarmSession`: the temperature rises from ``from_c`` to ``to_c`` as a board warms after switch-on
(``T = to − (to − from) e^{−t/τ}``, τ a third of the session) plus 0.05 °C of sensor noise, and the
readings move by ``s (T − T₀)``, ``T₀`` the median temperature. ``slope`` is a fraction of the field per
°C; each axis gets it with a random sign and a factor of 0.5 to 1. The truth's ``offset`` is the
offset at ``T₀``, and ``offset_slope`` is in raw units per °C.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class WarmSession:
    readings: np.ndarray
    temperature: np.ndarray
    truth: dict
    session: object

    def to_csv(self, path) -> Path:
        path = Path(path)
        cols = self.session.columns()
        np.savetxt(path, np.column_stack([self.temperature, self.readings]), delimiter=",", fmt="%.6f",
                   header="temp_c," + ",".join(cols), comments="")
        truth = self.session.truth_json() | {"offset_slope": np.asarray(self.truth["offset_slope"]).tolist(),
                                              "reference_c": self.truth["reference_c"]}
        path.with_suffix(".truth.json").write_text(json.dumps(truth, indent=2) + "\n")
        return path


def warm(session, from_c: float = 20.0, to_c: float = 45.0, slope: float = 0.002, seed: int = 0) -> WarmSession:
    rng = np.random.default_rng(seed + 7919)
    n = len(session.readings)
    t = np.arange(n) / max(n - 1, 1)
    temp = to_c - (to_c - from_c) * np.exp(-t * 3.0) + rng.normal(0, 0.05, n)
    t0 = float(np.median(temp))
    radius = float(np.mean(np.abs(session.truth["scale"])) * session.field)
    s = slope * radius * rng.choice([-1.0, 1.0], 3) * rng.uniform(0.5, 1.0, 3)
    readings = session.readings + (temp - t0)[:, None] * s[None, :]
    truth = {**session.truth, "offset_slope": s, "reference_c": t0}
    return WarmSession(readings, temp, truth, session)


GYRO_SLOPE_DPS = 0.02  # °/s per °C: the MPU-9250's zero-rate output moves by up to ±0.24 °/s/°C (datasheet: ±30 °/s, −40 to 85 °C)


@dataclass
class WarmBoard:
    """A board of several sensors warming as it is recorded (:func:`warm_imu`, :func:`warm_pair`): the
    ``session`` with its rows moved by each sensor's ``s (T − T₀)``, ``temperature`` (°C, one a row), and
    ``truth``: ``{sensor: {"offset_slope": ...}}`` for each drifting sensor and ``reference_c``; the offsets
    of the session's own truth are those at ``T₀``."""

    session: object
    temperature: np.ndarray
    truth: dict

    def to_csv(self, path) -> Path:
        """The session's columns with ``temp_c`` after ``t`` (first without one); its truth beside it with the
        slopes added under each sensor and ``warm_up.reference_c``."""
        path = Path(path)
        s = self.session
        if hasattr(s, "columns"):  # a pair session
            cols, table = s.columns(), s.table()
        else:  # an imu session
            cols = ["t", "ax", "ay", "az", "gx", "gy", "gz"] + (["mx", "my", "mz"] if s.mag is not None else [])
            table = s.table()
        at = 1 if cols[0] == "t" else 0
        table = np.insert(table, at, self.temperature, axis=1)
        cols = cols[:at] + ["temp_c"] + cols[at:]
        np.savetxt(path, table, delimiter=",", fmt="%.9g", header=",".join(cols), comments="")
        truth = s.truth_json()
        for name, t in self.truth.items():
            if isinstance(t, dict):
                truth[name]["offset_slope"] = np.asarray(t["offset_slope"]).tolist()
        truth["warm_up"] = {"reference_c": self.truth["reference_c"]}
        path.with_suffix(".truth.json").write_text(json.dumps(truth, indent=2) + "\n")
        return path


def _trace(t, n, from_c, to_c, rng):
    """The warming trace over time stamps ``t`` (or rows), with 0.05 °C of noise, and its median."""
    u = np.arange(n) / max(n - 1, 1) if t is None else (t - t[0]) / max(t[-1] - t[0], 1e-9)
    temp = to_c - (to_c - from_c) * np.exp(-u * 3.0) + rng.normal(0, 0.05, n)
    return temp, float(np.median(temp))


def _slopes(size, rng):
    return size * rng.choice([-1.0, 1.0], 3) * rng.uniform(0.5, 1.0, 3)


def warm_imu(session, from_c: float = 20.0, to_c: float = 45.0, accel_slope: float = 0.002,
             gyro_slope_dps: float = GYRO_SLOPE_DPS, seed: int = 0) -> WarmBoard:
    """``session`` (an :class:`~bayescal.sim.imu.ImuSession`) warming from ``from_c`` to ``to_c`` as :func:`warm`
    warms one sensor, over its time column: the accelerometer's offsets drift by ``accel_slope`` of the field
    per °C (a random sign and a factor of 0.5 to 1 per axis), the gyro bias by ``gyro_slope_dps`` °/s per °C
    (likewise). The magnetometer, if any, does not drift."""
    from dataclasses import replace

    rng = np.random.default_rng(seed + 7919)
    temp, t0 = _trace(np.asarray(session.t, dtype=float), len(session.t), from_c, to_c, rng)
    s_a = _slopes(accel_slope * float(np.mean(np.abs(session.truth["accel"]["scale"]))), rng)
    s_g = _slopes(gyro_slope_dps, rng)
    d = (temp - t0)[:, None]
    moved = replace(session, accel=session.accel + d * s_a[None, :], gyro=session.gyro + d * s_g[None, :])
    return WarmBoard(moved, temp, {"accel": {"offset_slope": s_a}, "gyro": {"offset_slope": s_g}, "reference_c": t0})


def warm_pair(session, from_c: float = 20.0, to_c: float = 45.0, slope: float = 0.002, seed: int = 0) -> WarmBoard:
    """``session`` (a :class:`~bayescal.sim.pair.PairSession`) warming as :func:`warm_imu` warms a board, both
    sensors' offsets drifting by ``slope`` of their field per °C."""
    from dataclasses import replace

    rng = np.random.default_rng(seed + 7919)
    t = None if session.t is None else np.asarray(session.t, dtype=float)
    temp, t0 = _trace(t, len(session.accel), from_c, to_c, rng)
    d = (temp - t0)[:, None]
    truth, moved = {"reference_c": t0}, {}
    for name in ("accel", "mag"):
        radius = float(np.mean(np.abs(session.truth[name]["scale"]))) * getattr(session, f"field_{name}")
        s = _slopes(slope * radius, rng)
        truth[name] = {"offset_slope": s}
        moved[name] = getattr(session, name) + d * s[None, :]
    return WarmBoard(replace(session, **moved), temp, truth)
