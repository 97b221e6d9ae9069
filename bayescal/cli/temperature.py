"""The temperature column of a file that ``apply`` and ``heading`` read: the offset slopes a calibration applies,
and the warnings when the file cannot give them what they need (docs/temperature.md)."""

from __future__ import annotations

import sys


def applied_slopes(cal) -> list[dict]:
    """The ``temperature`` sections of a calibration (of any kind) whose slopes are applied."""
    if cal.kind == "imu":
        parts = [cal.accel, cal.gyro] + ([cal.pair.accel, cal.pair.mag] if cal.pair is not None else [])
    elif cal.kind == "pair":
        parts = [cal.accel, cal.mag]
    else:
        parts = [cal]
    sections = [getattr(c, "temperature", None) for c in parts]
    return [t for t in sections if isinstance(t, dict) and t.get("applied")]


class TemperatureColumn:
    """The temperature (°C) a calibration with applied offset slopes needs, from each block of a file: None
    where it has none. Warns once (``bayescal COMMAND: warning: FILE: ...``) when the file has no
    temperature column (the readings are then taken at ``T₀``) and when its temperatures reach more than
    1 °C outside the fitted range (the slopes are then extrapolated)."""

    def __init__(self, cal, command: str, path):
        self.sections, self.command, self.path, self.said = applied_slopes(cal), command, path, set()

    def warn(self, key, text):
        if key not in self.said:
            self.said.add(key)
            print(f"bayescal {self.command}: warning: {self.path}: {text}", file=sys.stderr)

    def __call__(self, temperature, units):
        import numpy as np

        from bayescal.readings.formats import celsius

        if not self.sections:
            return None
        if temperature is None:
            t0 = self.sections[0]["reference_c"]
            self.warn("none", f"the calibration has offset slopes (per °C) and the file no temperature column: "
                              f"applied at its reference, {t0:.1f} °C")
            return None
        temp = celsius(temperature, dict(units))
        lo, hi = min(t["range_c"][0] for t in self.sections), max(t["range_c"][1] for t in self.sections)
        if np.nanmin(temp) < lo - 1 or np.nanmax(temp) > hi + 1:
            self.warn("range", f"temperatures {np.nanmin(temp):.1f} to {np.nanmax(temp):.1f} °C reach outside "
                               f"the fitted {lo:.1f} to {hi:.1f} °C: the slopes are extrapolated")
        return temp
