"""The words and limits every layer shares, defined once: axes, sensors, static-pose modes, the
MotionCal ``Raw:`` line format and its units, and the limits on readings.

Column names (what a file's header may call an axis) live with the readers, in
:mod:`bayescal.readings.columns`; parameter names live with the model, in :mod:`bayescal.model`.
This module imports nothing.
"""

from __future__ import annotations

AXES = ("x", "y", "z")
SENSORS = ("accel", "mag")  # what one Calibration calibrates
PAIR = "both"  # --sensor both: accelerometer and magnetometer together
STREAM_SENSORS = SENSORS + (PAIR,)  # what a recording can carry
DEFAULT_MODEL = {"accel": "triangular", "mag": "symmetric"}
FIELD_UNITS = {"accel": "g", "mag": "normalised"}
STATIC_MODES = ("auto", "all", "rows", "time")  # how static poses are found in a pair recording

# MotionCal's Raw: lines: nine integers, accel in 1/8192 g, gyro in 1/16 deg/s, mag in 0.1 uT
RAW_PREFIX = "Raw:"
RAW_COLUMNS = ("ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz")
RAW_COUNTS = {"accel": 8192, "gyro": 16, "mag": 10}  # counts per g, per deg/s, per uT
RAW_COUNTS_PER_UNIT = (RAW_COUNTS["accel"],) * 3 + (RAW_COUNTS["gyro"],) * 3 + (RAW_COUNTS["mag"],) * 3
RAW_SCALE = {k: 1 / v for k, v in RAW_COUNTS.items()}  # units per count

MIN_ROWS = 10  # fewer readings cannot pin down a calibration
MAX_ABS = 1e12  # no sensor reads more: a larger value is a wrong column or a corrupt row
INT16_RAILS = (-32768.0, -32767.0, 32767.0)  # a 16-bit sensor's saturated values

ESS_DEFAULT = 400.0  # effective samples of every parameter at which --samples N stops (at most N steps)

# the live page of ``record --view`` and ``bayescal view`` (bayescal.live.server): this machine only by default
VIEW_PORT = 8765
VIEW_HOST = "127.0.0.1"
