"""The column vocabulary, in one place for every reader (``fit``, ``apply``, ``heading``, ``fit-many``,
``record``): which header names mean an axis of which sensor, time or temperature, and the unit a
name carries. The table is in ``docs/columns.md``.

:func:`parse_name` splits a header field into its canonical name and its unit::

    "MagX", "mag_x", "mag.x", "Mag X", "magX", "Bx", "hx", "m_x"  ->  ("mx", None)
    "mag_x [uT]", "mag_x(uT)", "mag_x_uT", "MagX_mgauss"          ->  ("mx", "uT") / ("mx", "mgauss")
    "AccX", "acc_x", "accel.x", "ax (g)"                           ->  ("ax", None) / ("ax", "g")
    "GyroZ", "gyr_z", "gz"                                         ->  ("gz", None)
    "t", "time", "Time", "timestamp", "t_host", "TimeUS", "millis" ->  ("t", None / "us" / "ms")
    "temp", "temp_c", "temperature", "T", "die_temp"               ->  ("temp", None / "c")

Case, spaces, ``_``, ``.`` and ``-`` between prefix and axis do not matter; a name it does not
know comes back lower-cased, without its unit.
"""

from __future__ import annotations

import re
from typing import NamedTuple

from bayescal.vocabulary import RAW_COLUMNS

TIME = "t"
TEMPERATURE = "temp"
TRIPLES = {"accel": ("ax", "ay", "az"), "mag": ("mx", "my", "mz"), "gyro": ("gx", "gy", "gz"), "xyz": ("x", "y", "z")}
AXIS_NAMES = frozenset(n for t in TRIPLES.values() for n in t) | frozenset(RAW_COLUMNS)
KNOWN = AXIS_NAMES | {TIME, TEMPERATURE}

PREFIXES = {  # the words a logger puts before the axis letter
    "a": ("a", "acc", "accel", "accl", "acceleration", "accelerometer", "imu_acc", "imu_a",
          "acceleration_including_gravity", "accelerationincludinggravity"),
    "g": ("g", "gyr", "gyro", "gyroscope", "w", "omega", "imu_gyr", "imu_g"),
    "m": ("m", "mag", "magn", "magnetometer", "compass", "b", "h", "imu_mag", "imu_m", "magnetic_field",
          "magneticfield", "mag_field", "magnetic", "field"),
    "": ("",),
}
UNITS = {  # unit words a name may end with (lower case) -> the unit as reported
    "ut": "uT", "µt": "uT", "microtesla": "uT", "nt": "nT", "mt": "mT", "t": "T", "gauss": "G", "g_auss": "G",
    "mgauss": "mG", "mgs": "mG", "mg": "mg", "g": "g", "ms2": "m/s^2", "m/s2": "m/s^2", "m/s^2": "m/s^2",
    "mps2": "m/s^2", "dps": "deg/s", "deg/s": "deg/s", "degs": "deg/s", "rads": "rad/s", "rad/s": "rad/s",
    "counts": "counts", "lsb": "counts", "raw": "counts", "us": "us", "ms": "ms", "s": "s", "sec": "s", "c": "C",
    "degc": "C", "k": "K",
}
TIME_WORDS = {"t": None, "time": None, "timestamp": None, "t_host": "s", "host_t": "s", "t_s": "s", "time_s": "s",
              "timeus": "us", "time_us": "us", "t_us": "us", "us": "us", "micros": "us", "timems": "ms",
              "time_ms": "ms", "t_ms": "ms", "ms": "ms", "millis": "ms", "timestamp_ms": "ms", "timestamp_us": "us"}
TEMPERATURE_WORDS = {"temp": None, "temperature": None, "temp_c": "C", "tempc": "C", "die_temp": None,
                     "dietemp": None, "imu_temp": None, "t_c": "C", "temp_k": "K"}
SECONDS_PER = {"s": 1.0, "ms": 1e-3, "us": 1e-6}

_BRACKET_UNIT = re.compile(r"[\[(]\s*([^\])]*?)\s*[\])]")
_SEP = re.compile(r"[\s_.\-]+")
_AXIS = {}  # "acc_x", "accx", "mag.x", ... (separators removed or single) -> "ax"
for _p, _words in PREFIXES.items():
    for _w in _words:
        for _ax in "xyz":
            _AXIS[f"{_w}{_ax}"] = f"{_p}{_ax}" if _p else _ax
            _AXIS[f"{_w}_{_ax}"] = f"{_p}{_ax}" if _p else _ax


class Column(NamedTuple):
    name: str  # canonical: ax..mz, gx..gz, x/y/z, t, temp, or the lower-cased name
    unit: str | None  # as written in the name or a units row, normalised where known ("uT", "g", "us")
    original: str


def parse_name(text: str) -> Column:
    """The canonical name and the unit of one header field (module docstring)."""
    original = text
    raw = text.strip().strip('"').strip("'").strip()
    if raw == "T":  # a capital T alone is a temperature; t is time
        return Column(TEMPERATURE, None, original)
    unit = None
    m = _BRACKET_UNIT.search(raw)
    if m:
        unit = _unit(m.group(1))
        raw = (raw[:m.start()] + raw[m.end():]).strip()
    words = [w for w in _SEP.split(_split_camel(raw).lower()) if w]
    key = "_".join(words)
    found = _known(key)
    if found is not None:
        return Column(found[0], unit or found[1], original)
    for k in range(len(words) - 1, 0, -1):  # a trailing unit word: mag_x_uT, MagX_mgauss, acc_x_ms2
        tail = "_".join(words[k:])
        flat = tail.replace("_", "")
        if flat in UNITS or tail in UNITS:
            found = _known("_".join(words[:k]))
            if found is not None:
                return Column(found[0], unit or UNITS.get(tail) or UNITS[flat], original)
    return Column(key.replace("_", "") if key.replace("_", "") in KNOWN else key, unit, original)


def canonical_name(text: str) -> str:
    """:func:`parse_name`'s canonical name alone."""
    return parse_name(text).name


def seconds_per_unit(unit: str | None) -> float:
    """Seconds per unit of a time column: from its unit (``us``, ``ms``, ``s``), else 1."""
    return SECONDS_PER.get(unit or "s", 1.0)


def is_units_row(fields) -> bool:
    """A row of units under the header (``uT,uT,uT`` or ``[s],[g],[g],[g]``): every non-empty field a unit."""
    cells = [f.strip().strip('"').strip("[]()").strip() for f in fields]
    cells = [c for c in cells if c]
    return bool(cells) and all(_unit(c, strict=True) is not None for c in cells)


def unit_of(text: str) -> str | None:
    """A unit as reported (``"uT"``, ``"m/s^2"``), or None when ``text`` is not one."""
    return _unit(text.strip().strip('"').strip("[]()").strip(), strict=True)


def _known(key: str):
    """``(canonical, unit)`` for a separator-normalised key, or None."""
    if key in TIME_WORDS:
        return TIME, TIME_WORDS[key]
    if key in TEMPERATURE_WORDS:
        return TEMPERATURE, TEMPERATURE_WORDS[key]
    flat = key.replace("_", "")
    if flat in TIME_WORDS:
        return TIME, TIME_WORDS[flat]
    if flat in TEMPERATURE_WORDS:
        return TEMPERATURE, TEMPERATURE_WORDS[flat]
    for cand in (key, flat):
        if cand in _AXIS:
            return _AXIS[cand], None
        if cand in AXIS_NAMES:
            return cand, None
    return None


def _unit(text: str, strict: bool = False) -> str | None:
    t = text.strip().lower().replace("µ", "u").replace(" ", "")
    if t in UNITS:
        return UNITS[t]
    t2 = t.replace("²", "2").replace("^", "").replace("/", "")
    for k, v in UNITS.items():
        if t2 == k.replace("^", "").replace("/", ""):
            return v
    return None if strict else (text.strip() or None)


def _split_camel(text: str) -> str:
    """``MagX`` -> ``Mag X``, ``TimeUS`` -> ``Time US``, ``AccelX`` -> ``Accel X`` (lower-case runs kept)."""
    return re.sub(r"(?<=[a-z])(?=[A-Z])", " ", text)
