"""Which sensor a file holds, when the user did not say, and the one line that says what was assumed.

- Named columns decide: magnetometer columns only (``mx``, ``MagX``, ``mag_x`` …) are the
  magnetometer, accelerometer columns only the accelerometer, both the pair (``--sensor both``).
- Unnamed ``x, y, z`` columns (a headerless file, ``x,y,z``, a ``--columns`` pick) are judged by the
  radius of the sphere that fits them (offset-free, unlike the mean norm): about 1 g or 9.8 m/s² is
  an accelerometer; 20–70 µT, 0.2–0.7 G (200–700 mG) is a magnetometer; a 16-bit accelerometer's
  1 g (2048, 4096, 8192 or 16384 counts) is an accelerometer. Anything else is ambiguous: an
  :class:`~bayescal.errors.InputError` (exit 2) that says which flag to pass.
"""

from __future__ import annotations

from bayescal.errors import InputError
from bayescal.readings.clean import check_readings, distinct_rows
from bayescal.readings.sphere_coverage import sphere_fit
from bayescal.vocabulary import MIN_ROWS, PAIR

# (low, high, sensor, what the radius looks like)
RADIUS_RANGES = (
    (0.8, 1.25, "accel", "1 g"),
    (8.0, 12.0, "accel", "9.8 m/s^2"),
    (15.0, 100.0, "mag", "a field in uT"),
    (0.15, 0.75, "mag", "a field in gauss"),
    (150.0, 750.0, "mag", "a field in milligauss"),
    *((0.9 * c, 1.1 * c, "accel", f"1 g at {c} counts/g") for c in (2048, 4096, 8192, 16384)),
)
SENSOR_WORDS = {"accel": "accelerometer", "mag": "magnetometer", PAIR: "accelerometer and magnetometer"}


def infer_sensor(readings) -> tuple[str, str]:
    """``(sensor, why)`` for :class:`~bayescal.readings.formats.Readings` without ``--sensor``:
    ``accel``, ``mag`` or ``both``; ``why`` is the note the CLI prints."""
    present = readings.sensors()
    if "accel" in present and "mag" in present:
        return PAIR, ("accelerometer and magnetometer columns: calibrating both together; "
                      "pass --sensor accel or --sensor mag for one")
    if present:
        sensor = present[0]
        other = "mag" if sensor == "accel" else "accel"
        cols = ",".join(readings.names.get(sensor) or [])
        unit = readings.units.get(sensor)
        return sensor, (f"{SENSOR_WORDS[sensor]} columns {cols}" + (f" ({unit})" if unit else "")
                        + f": calibrating the {SENSOR_WORDS[sensor]}; pass --sensor {other} if it is not")
    if "xyz" in readings.arrays:
        return _by_radius(readings.arrays["xyz"], readings.path, readings.units.get("xyz"))
    raise InputError(f"no accelerometer or magnetometer columns (found {', '.join(readings.columns) or 'none'})",
                     path=readings.path, hint="name the columns (docs/columns.md) or pick three with --columns I,J,K")


def _by_radius(r, path, unit=None) -> tuple[str, str]:
    if _degenerate(r):  # too few, stuck or flat: the fit's own checks say what is wrong
        return "accel", "unnamed columns taken as the accelerometer; pass --sensor mag if they are not"
    _, radius = sphere_fit(r)
    hits = [(s, what) for lo, hi, s, what in RADIUS_RANGES if lo <= radius <= hi]
    sensors = {s for s, _ in hits}
    if len(sensors) != 1:
        raise InputError(f"cannot tell which sensor unnamed columns hold (their sphere's radius is {radius:.4g}"
                         + (f" {unit}" if unit else "") + ")", path=path,
                         hint="pass --sensor accel or --sensor mag")
    sensor, what = hits[0]
    other = "mag" if sensor == "accel" else "accel"
    return sensor, (f"unnamed columns read as the {SENSOR_WORDS[sensor]} (sphere radius {radius:.4g}, like {what}); "
                    f"pass --sensor {other} if it is not")


def _degenerate(r) -> bool:
    """Readings no sphere can be told from: what :func:`~bayescal.readings.clean.check_readings` refuses
    (too few, non-finite, stuck, on a line or plane), or fewer than :data:`MIN_ROWS` distinct rows."""
    try:
        return distinct_rows(check_readings(r)) < MIN_ROWS
    except InputError:
        return True
