"""Readers for raw sessions: CSV with a header, headerless numeric columns, MotionCal ``Raw:`` lines.

Every problem is an :class:`~bayescal.errors.InputError` naming the file and the
line. With ``skip_bad_rows=True`` unparsable rows are skipped and counted
instead (``Readings.skipped``, ``Readings.skipped_lines``).

Recognised column names (case-insensitive; units in a name are ignored, so ``x_gauss`` is ``x``): ``ax ay az`` (accelerometer),
``mx my mz`` (magnetometer), ``gx gy gz`` (gyro), ``x y z`` (one sensor), and a
time column ``t``, ``time``, ``t_s``, ``t_host`` or ``timestamp``. Lines before
the header that are not data (``Fs,50.00``) are kept as ``preamble``.
"""

from __future__ import annotations

import math
import re
from array import array
from dataclasses import dataclass, field as dc_field
from pathlib import Path

import numpy as np

from .errors import InputError

TIME_NAMES = ("t", "time", "t_s", "t_host", "timestamp", "time_s")
TRIPLES = {"accel": ("ax", "ay", "az"), "mag": ("mx", "my", "mz"), "gyro": ("gx", "gy", "gz"), "xyz": ("x", "y", "z")}
RAW_PREFIX = "Raw:"
# MotionCal Raw: lines: accel 1/8192 g, gyro 1/16 deg/s, mag 0.1 uT
RAW_SCALE = {"accel": 1 / 8192, "gyro": 1 / 16, "mag": 0.1}
_NUM = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$|^[+-]?(nan|inf|infinity)$", re.IGNORECASE)


@dataclass
class Readings:
    """What a reader found: named (n, 3) arrays, an optional time column, and bookkeeping."""

    path: str
    arrays: dict  # "accel" / "mag" / "gyro" / "xyz" -> (n, 3)
    time: np.ndarray | None = None
    columns: list = dc_field(default_factory=list)
    format: str = "csv"
    skipped: int = 0
    skipped_lines: list = dc_field(default_factory=list)
    preamble: list = dc_field(default_factory=list)
    lines: np.ndarray | None = None  # source line number of each row

    @property
    def n(self) -> int:
        return len(next(iter(self.arrays.values()))) if self.arrays else 0

    def sensors(self) -> list[str]:
        return [k for k in ("accel", "mag") if k in self.arrays]

    def data(self, sensor: str | None = None) -> np.ndarray:
        """The (n, 3) readings of ``sensor``; an unnamed ``x,y,z`` triple serves either sensor."""
        if sensor in self.arrays:
            return self.arrays[sensor]
        if "xyz" in self.arrays:
            return self.arrays["xyz"]
        if sensor is None:
            present = self.sensors()
            if len(present) == 1:
                return self.arrays[present[0]]
            raise InputError(f"the file holds {' and '.join(present)} readings", path=self.path,
                             hint="choose one with --sensor")
        raise InputError(f"no {sensor} columns (found {', '.join(self.columns) or 'none'})", path=self.path,
                         hint=f"name them {','.join(TRIPLES.get(sensor, ('x', 'y', 'z')))} or pick them with --columns")

    def guess_sensor(self) -> str | None:
        present = self.sensors()
        return present[0] if len(present) == 1 else None


def parse_columns(spec: str | None):
    """``"0,1,2"`` -> [0, 1, 2]; ``"mx,my,mz"`` -> names. None stays None."""
    if spec is None:
        return None
    parts = [p.strip() for p in str(spec).split(",") if p.strip()]
    if len(parts) != 3:
        raise InputError(f"--columns needs three columns, got {spec!r}", hint="e.g. --columns 0,1,2 or --columns mx,my,mz")
    if all(p.lstrip("-").isdigit() for p in parts):
        idx = [int(p) for p in parts]
        if min(idx) < 0:
            raise InputError(f"--columns indices count from 0, got {spec!r}")
        return idx
    return [p.lower() for p in parts]


def read_text(path) -> list[str]:
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError("no such file", path=path) from None
    except IsADirectoryError:
        raise InputError("is a folder, not a file", path=path) from None
    if b"\x00" in raw[:65536]:
        raise InputError("binary data, not a text file of readings", path=path, hint="export the readings as CSV text")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise InputError("not UTF-8 text", path=path, line=line, hint="save the file as UTF-8 (or plain ASCII) CSV") from None
    return text.splitlines()


def read_readings(path, columns=None, skip_bad_rows: bool = False) -> Readings:
    """Read a session file; see the module docstring for the formats."""
    lines = read_text(path)
    cols = parse_columns(columns) if isinstance(columns, str) or columns is None else list(columns)
    if any(line.lstrip().startswith(RAW_PREFIX) for line in lines[:2000]):
        return _read_raw(lines, str(path), skip_bad_rows)
    return _read_table(lines, str(path), cols, skip_bad_rows)


def _read_raw(lines, path, skip_bad_rows) -> Readings:
    rows, where, skipped = array("d"), array("l"), []
    for no, line in enumerate(lines, 1):
        s = line.strip()
        if not s.startswith(RAW_PREFIX):
            continue  # MotionCal sketches also print Uni:/Cal1: lines; they are not raw data
        fields = [f.strip() for f in s[len(RAW_PREFIX):].split(",")]
        try:
            if len(fields) != 9:
                raise ValueError(f"a Raw: line needs 9 integers, found {len(fields)}")
            vals = [int(f) for f in fields]
        except ValueError as e:
            msg = str(e) if "needs" in str(e) else "a Raw: line needs 9 integers"
            if skip_bad_rows:
                skipped.append(no)
                continue
            raise InputError(msg, path=path, line=no, hint="fix the line or pass --skip-bad-rows") from None
        rows.extend(vals)
        where.append(no)
    data = np.frombuffer(rows, dtype=float).reshape(-1, 9) if rows else np.empty((0, 9))
    if len(data) == 0:
        raise InputError("no Raw: readings found", path=path)
    arrays = {"accel": data[:, 0:3] * RAW_SCALE["accel"], "gyro": data[:, 3:6] * RAW_SCALE["gyro"],
              "mag": data[:, 6:9] * RAW_SCALE["mag"]}
    return Readings(path, arrays, None, ["ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz"], "raw",
                    len(skipped), skipped, [], np.frombuffer(where, dtype=np.int64).copy())


def _split(line: str, delim: str | None) -> list[str]:
    return [f.strip() for f in (line.split(delim) if delim else line.split())]


def _delimiter(line: str) -> str | None:
    if "," in line:
        return ","
    if "\t" in line:
        return "\t"
    if ";" in line:
        return ";"
    return None


_KNOWN = {n for t in TRIPLES.values() for n in t} | set(TIME_NAMES)


def canonical_name(name: str) -> str:
    """``"X_gauss"``, ``"ax [g]"``, ``"mx(uT)"`` -> ``"x"``, ``"ax"``, ``"mx"``: units in a name are ignored."""
    n = re.sub(r"[\[(].*?[\])]", "", name).strip().lower()
    if n in _KNOWN:
        return n
    head = re.split(r"[_ ]", n, maxsplit=1)[0]
    return head if head in _KNOWN else n


def _is_numeric_line(fields) -> bool:
    return bool(fields) and all(_NUM.match(f) for f in fields)


def _read_table(lines, path, cols, skip_bad_rows) -> Readings:
    # find the first data line; the last non-comment line before it is the header
    header, preamble, start, delim = None, [], None, None
    for no, line in enumerate(lines):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        d = _delimiter(s)
        fields = _split(s, d)
        if _is_numeric_line(fields):
            start, delim = no, d
            break
        if header is not None:
            preamble.append(header[1])
        header = (no, s, d)
    if start is None:
        if header is None:
            raise InputError("the file is empty (no readings)", path=path, hint="record a session first")
        raise InputError("no numeric rows after the header", path=path, line=header[0] + 1,
                         hint="the file holds a header only: record readings")
    if header is not None:
        names = [canonical_name(n) for n in _split(header[1], header[2])]
        if header[2] != delim:
            raise InputError("the header and the first data row use different delimiters", path=path,
                             line=start + 1, hint="use one delimiter (comma) throughout")
    else:
        names = None
    first = _split(lines[start].strip(), delim)
    width = len(first)
    if names is not None and len(names) != width:
        raise InputError(f"the header has {len(names)} columns but the first row has {width}", path=path,
                         line=start + 1, hint="fix the header or the row")

    select, arrays_spec, time_idx = _choose_columns(names, width, cols, path, start + 1)
    rows, where, skipped = array("d"), array("l"), []
    for no in range(start, len(lines)):
        s = lines[no].strip()
        if not s or s.startswith("#"):
            continue
        fields = _split(s, delim)
        try:
            if len(fields) != width:
                raise ValueError(f"expected {width} fields, found {len(fields)}"
                                 + (" (mixed delimiters?)" if _delimiter(s) != delim else ""))
            vals = [float(fields[i]) for i in select]
            if not all(math.isfinite(v) for v in vals):
                raise ValueError("NaN or infinite value")
        except ValueError as e:
            if skip_bad_rows:
                skipped.append(no + 1)
                continue
            msg = str(e) if str(e).startswith(("expected", "NaN")) else f"not a number in {s[:40]!r}"
            raise InputError(msg, path=path, line=no + 1, hint="fix the row or pass --skip-bad-rows") from None
        rows.extend(vals)
        where.append(no + 1)
    data = np.frombuffer(rows, dtype=float).reshape(-1, len(select)) if rows else np.empty((0, len(select)))
    arrays = {key: data[:, idx] for key, idx in arrays_spec.items()}
    time = data[:, time_idx] if time_idx is not None else None
    return Readings(path, arrays, time, names or [str(i) for i in range(width)], "csv", len(skipped), skipped,
                    preamble, np.frombuffer(where, dtype=np.int64).copy())


def _choose_columns(names, width, cols, path, line):
    """Which fields to parse: returns (selected field indices, {sensor: positions in selection}, time position)."""
    select: list[int] = []

    def pos(i):
        if i not in select:
            select.append(i)
        return select.index(i)

    time_pos = None
    if names is not None:
        for t in TIME_NAMES:
            if t in names:
                time_pos = pos(names.index(t))
                break
    if cols is not None:
        if all(isinstance(c, int) for c in cols):
            bad = [c for c in cols if c >= width]
            if bad:
                raise InputError(f"--columns {','.join(map(str, cols))}: the file has only {width} columns (0 to {width - 1})",
                                 path=path, line=line, hint="count columns from 0")
            idx = cols
        else:
            missing = [c for c in cols if names is None or c not in names]
            if missing:
                raise InputError(f"--columns: no column named {', '.join(missing)} (found {', '.join(names or []) or 'no header'})",
                                 path=path, line=line)
            idx = [names.index(c) for c in cols]
        key = "xyz"
        if names is not None:
            picked = [names[i] for i in idx]
            key = next((k for k, t in TRIPLES.items() if list(t) == picked), "xyz")
        return select, {key: [pos(i) for i in idx]}, time_pos
    if names is not None:
        spec = {}
        for key, triple in TRIPLES.items():
            if all(t in names for t in triple):
                spec[key] = [pos(names.index(t)) for t in triple]
        if not spec:
            raise InputError(f"no x,y,z columns in the header ({', '.join(names)})", path=path, line=line - 1,
                             hint="name them ax,ay,az / mx,my,mz / x,y,z, or pick them with --columns I,J,K")
        return select, spec, time_pos
    # headerless
    if width == 3:
        return select, {"xyz": [pos(0), pos(1), pos(2)]}, None
    if width == 4:
        return select, {"xyz": [pos(1), pos(2), pos(3)]}, pos(0)
    if width == 6:
        return select, {"accel": [pos(i) for i in range(3)], "mag": [pos(i) for i in range(3, 6)]}, None
    raise InputError(f"{width} numeric columns and no header", path=path, line=line,
                     hint="choose three with --columns I,J,K (counting from 0)")
