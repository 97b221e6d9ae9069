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
