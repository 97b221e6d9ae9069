"""Readers for raw sessions: CSV with a header, headerless numeric columns, MotionCal ``Raw:`` lines.

Every problem is an :class:`~bayescal.errors.InputError` naming the file and the
line. With ``skip_bad_rows=True`` unparsable rows are skipped and counted
instead (``Readings.skipped``, ``Readings.skipped_lines``).

Recognised column names (case-insensitive; units in a name are ignored, so ``x_gauss`` is ``x``): ``ax ay az`` (accelerometer),
``mx my mz`` (magnetometer), ``gx gy gz`` (gyro), ``x y z`` (one sensor), and a
time column ``t``, ``time``, ``t_s``, ``t_host`` or ``timestamp``. Lines before
the header that are not data (``Fs,50.00``) are kept as ``preamble``.

Files are read in blocks (:data:`BLOCK_BYTES` of text at a time): memory is the
readings themselves, and :func:`read_readings` refuses more than :data:`MAX_ROWS`
rows with a message; :func:`iter_readings` streams a file of any length. A value
beyond ±1e12 (:data:`MAX_ABS`) is a bad row, as is NaN or infinity.
"""

from __future__ import annotations

import itertools
import math
import os
import re
from array import array
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path

import numpy as np

from bayescal.errors import InputError
from bayescal.readings.columns import (
    TEMPERATURE,
    TIME,
    TRIPLES,
    canonical_name,
    is_units_row,
    parse_name,
    seconds_per_unit,
    unit_of,
)
from bayescal.vocabulary import INT16_RAILS, MAX_ABS, RAW_PREFIX, RAW_SCALE

_NUM = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$|^[+-]?(nan|inf|infinity)$", re.IGNORECASE)
MAX_ROWS = 20_000_000  # read_readings refuses more (about 40 bytes a row in memory); BAYESCAL_MAX_ROWS changes it
BLOCK_BYTES = 1 << 22  # text is read and parsed this many bytes at a time
SNIFF_BYTES = 1 << 16  # the start of a file checked for binary data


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
    unit_scale: dict = dc_field(default_factory=dict)  # sensor -> unit per ADC count, where the reader scaled counts
    units: dict = dc_field(default_factory=dict)  # sensor (or "t") -> the unit the file names for it ("uT", "us")
    ignored: int = 0  # lines that are not readings and were passed over (Uni:/Cal1:/Cal2: lines of a Raw: log)
    names: dict = dc_field(default_factory=dict)  # sensor -> the file's own names of its three columns
    temperature: np.ndarray | None = None  # °C, one a row, when the file has a temperature column (K converted)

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

    def rails(self, sensor: str | None = None) -> tuple:
        """The values that mean a saturated 16-bit ADC (±32767, −32768 counts) in this file's units
        (Raw: lines are scaled to g and µT; other files are taken as they are)."""

        scale = self.unit_scale.get(sensor if sensor in self.arrays else "xyz")
        return INT16_RAILS if scale is None else tuple(float(np.float64(v) * scale) for v in INT16_RAILS)


def parse_columns(spec: str | None, path=None):
    """``"0,1,2"`` -> [0, 1, 2]; ``"mx,my,mz"`` -> names. None stays None. ``path`` names the file in errors."""
    if spec is None:
        return None
    parts = [p.strip() for p in str(spec).split(",") if p.strip()]
    if len(parts) != 3:
        raise InputError(f"--columns needs three columns, got {spec!r}", path=path,
                         hint="e.g. --columns 0,1,2 or --columns mx,my,mz")
    if all(p.lstrip("-").isdigit() for p in parts):
        idx = [int(p) for p in parts]
        if min(idx) < 0:
            raise InputError(f"--columns indices count from 0, got {spec!r}", path=path, hint="e.g. --columns 0,1,2")
        out = idx
    else:
        out = [canonical_name(p) for p in parts]
    if len(set(out)) != 3:
        raise InputError(f"--columns {spec!r} names a column twice", path=path, hint="name three different columns")
    return out


def read_text(path) -> list[str]:
    """All lines of a text file, with the reader's checks (missing, folder, binary, UTF-16, not UTF-8)."""
    out: list[str] = []
    for _, lines in _Source(path).blocks():
        out.extend(lines)
    return out


def read_readings(path, columns=None, skip_bad_rows: bool = False, max_rows: int | None = None) -> Readings:
    """Read a session file; see the module docstring for the formats.

    The text is parsed block by block (numpy for blocks of plain numeric rows,
    line by line where a block holds comments or a bad row), so memory is the
    readings themselves, about 40 bytes a row, whatever the file. More than
    ``max_rows`` rows (default :data:`MAX_ROWS`, or the environment variable
    ``BAYESCAL_MAX_ROWS``) is an :class:`InputError` naming the line;
    :func:`iter_readings` reads a file of any length in blocks.
    """
    limit = _max_rows() if max_rows is None else int(max_rows)
    store, skipped_lines = None, []
    for part in iter_readings(path, columns=columns, skip_bad_rows=skip_bad_rows):
        if store is None:
            store = _Store(part, _capacity(path, limit, part))
        if store.n + part.n > limit:
            raise InputError(f"more than {limit:,} readings", path=str(path), line=int(part.lines[limit - store.n]),
                             hint="thin the file (keep every 10th row) or split it; "
                                  "the environment variable BAYESCAL_MAX_ROWS raises the limit")
        store.add(part)
        skipped_lines.extend(part.skipped_lines)
    return store.readings(skipped_lines)


def iter_readings(path, columns=None, skip_bad_rows: bool = False, block_bytes: int = BLOCK_BYTES):
    """Read a session file block by block: yields :class:`Readings` of consecutive rows.

    Memory stays at about one block of text (``block_bytes``) whatever the length
    of the file: :func:`read_readings` collects the parts, ``bayescal apply``
    streams them. Every part has the same columns; ``lines`` holds each row's
    line in the file. Errors are those of :func:`read_readings`.
    """
    src = _Source(path, block_bytes)
    blocks = src.blocks()
    try:
        cols = parse_columns(columns, path=src.path) if isinstance(columns, str) or columns is None else list(columns)
        ahead, seen = [], 0
        for block in blocks:  # the format is decided on the first 2000 lines
            ahead.append(block)
            seen += len(block[1])
            if seen >= 2000:
                break
        first = [line for _, lines in ahead for line in lines[:2000]][:2000]
        stream = itertools.chain(ahead, blocks)
        if any(line.lstrip().startswith(RAW_PREFIX) for line in first):
            parser = _RawParser(src.path, skip_bad_rows)
        else:
            parser, stream = _TableParser.start(stream, src.path, cols, skip_bad_rows)
        for no, lines in stream:
            yield parser.parse(lines, no)
        parser.finish()
    finally:
        blocks.close()


def _max_rows() -> int:
    env = os.environ.get("BAYESCAL_MAX_ROWS", "").strip()
    if not env:
        return MAX_ROWS
    try:
        value = int(env.replace("_", ""))
    except ValueError:
        value = 0
    if value < 1:
        raise InputError(f"BAYESCAL_MAX_ROWS={env!r} is not a positive whole number",
                         hint="unset it, or set a row limit such as BAYESCAL_MAX_ROWS=50000000")
    return value


def _capacity(path, limit: int, part: "Readings") -> int:
    """Rows to reserve: the file's size over the mean line length of its first 64 KiB, with a margin
    (the arrays grow if that was short, and numpy only reserves the memory until rows arrive)."""
    try:
        size = os.stat(path).st_size
        with open(path, "rb") as f:
            head = f.read(SNIFF_BYTES)
    except OSError:
        return max(part.n, 1)
    per_line = len(head) / max(head.count(b"\n"), 1)
    return max(min(limit, int(1.1 * size / per_line) + 1024), part.n, 1)


class _Store:
    """Rows collected from the parts, in preallocated arrays (grown only if the bound was wrong)."""

    def __init__(self, part: "Readings", capacity: int):
        self.first, self.n, self.cap = part, 0, capacity
        self.arrays = {k: np.empty((capacity, 3)) for k in part.arrays}
        self.time = np.empty(capacity) if part.time is not None else None
        self.temperature = np.empty(capacity) if part.temperature is not None else None
        self.lines = np.empty(capacity, dtype=np.int64)
        self.ignored = 0

    def _grow(self, need: int) -> None:
        cap = max(need, int(self.cap * 1.5))

        def grown(a):
            b = np.empty((cap,) + a.shape[1:], dtype=a.dtype)
            b[: self.n] = a[: self.n]
            return b

        self.arrays = {k: grown(a) for k, a in self.arrays.items()}
        self.time = None if self.time is None else grown(self.time)
        self.temperature = None if self.temperature is None else grown(self.temperature)
        self.lines, self.cap = grown(self.lines), cap

    def add(self, part: "Readings") -> None:
        m = part.n
        if self.n + m > self.cap:
            self._grow(self.n + m)
        sl = slice(self.n, self.n + m)
        for k, a in self.arrays.items():
            a[sl] = part.arrays[k]
        if self.time is not None:
            self.time[sl] = part.time
        if self.temperature is not None:
            self.temperature[sl] = part.temperature
        self.lines[sl] = part.lines
        self.n += m
        self.ignored += part.ignored

    def readings(self, skipped_lines: list) -> "Readings":
        f, n = self.first, self.n
        units = dict(f.units)
        temperature = None if self.temperature is None else celsius(self.temperature[:n], units)
        return Readings(f.path, {k: a[:n] for k, a in self.arrays.items()},
                        None if self.time is None else self.time[:n], f.columns, f.format, len(skipped_lines),
                        skipped_lines, f.preamble, self.lines[:n], dict(f.unit_scale), units=units,
                        ignored=self.ignored, names=dict(f.names), temperature=temperature)


def celsius(temp, units: dict) -> np.ndarray:
    """A temperature column in °C: kelvin when its unit says K or when its median is above 200 (no board runs
    at 200 °C); ``units["temp"]`` then says ``"K"``."""
    temp = np.asarray(temp, dtype=float)
    finite = temp[np.isfinite(temp)]
    if units.get("temp") == "K" or (finite.size and np.median(finite) > 200):
        units["temp"] = "K"
        return temp - 273.15
    return temp


class _Source:
    """A file of readings opened for reading in blocks of whole lines, with the checks a user can act on."""

    def __init__(self, path, block_bytes: int = BLOCK_BYTES):
        self.path, self.block_bytes = str(path), int(block_bytes)
        try:
            self.f = open(Path(path), "rb")
        except FileNotFoundError:
            raise InputError("no such file", path=path, hint="check the path") from None
        except IsADirectoryError:
            raise InputError("is a folder, not a file", path=path, hint="pass the file of readings inside it") from None
        except PermissionError:
            raise InputError("cannot read the file (permission denied)", path=path, hint="check its permissions") from None
        except OSError as e:
            raise InputError(f"cannot read the file ({e.strerror or e})", path=path, hint="check the path") from None
        try:
            self.head = self.f.read(SNIFF_BYTES)
            _sniff(self.head, self.path)
        except BaseException:
            self.f.close()
            raise

    def blocks(self):
        """Yield ``(number of the first line, lines)`` block by block; blocks end at a line break."""
        f, buf, eof, first, no, size = self.f, self.head, False, True, 1, self.block_bytes
        try:
            while True:
                if not eof and len(buf) < size:
                    more = f.read(size)
                    eof = not more
                    buf += more
                    continue
                if not buf:
                    return
                if eof and len(buf) <= size:
                    piece, buf = buf, b""
                else:
                    window = buf[:size]
                    cut = window.rfind(b"\n")
                    if cut < 0:
                        cut = window.rfind(b"\r")
                    if cut < 0:
                        raise InputError(f"more than {size:,} bytes without a line break", path=self.path, line=no,
                                         hint="a file of readings holds one reading per line")
                    piece, buf = buf[: cut + 1], buf[cut + 1:]
                lines = _decode(piece, first, self.path, no).splitlines()
                first = False
                yield no, lines
                no += len(lines)
        finally:
            f.close()


_CONTROL = bytes(c for c in range(32) if c not in (9, 10, 12, 13)) + b"\x7f"


def _sniff(head: bytes, path: str) -> None:
    """Refuse what is plainly not text: NUL bytes or many control characters in the first 64 KiB, UTF-16."""
    if head.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise InputError("UTF-16 text, not UTF-8", path=path, hint="save the file as UTF-8 (or plain ASCII) CSV")
    control = len(head) - len(head.translate(None, _CONTROL))
    if b"\x00" in head or control > 2 + 0.01 * len(head):
        raise InputError("binary data, not a text file of readings", path=path, hint="export the readings as CSV text")


def _decode(piece: bytes, first: bool, path: str, no: int) -> str:
    try:
        return piece.decode("utf-8-sig" if first else "utf-8")
    except UnicodeDecodeError as e:
        line = no + piece[: e.start].count(b"\n")
        raise InputError("not UTF-8 text", path=path, line=line, hint="save the file as UTF-8 (or plain ASCII) CSV") from None


def _bad_value(text: str, value: float, column: str, limit: float = MAX_ABS) -> str | None:
    """Why a parsed number cannot be a reading (beyond ``limit``, NaN, infinite), or None."""
    if math.isnan(value) or (math.isinf(value) and "inf" in text.lower()):
        return f"NaN or infinite value in column {column}"
    if math.isinf(value):
        return f"value {text[:24]} in column {column} is too large for floating point"
    if abs(value) > limit:
        return f"value {text[:24]} in column {column} is beyond any sensor's range (|value| > {limit:.0e})"
    return None


class _RawParser:
    """MotionCal ``Raw:`` lines: 9 integers (accel, gyro, mag), scaled by :data:`RAW_SCALE`."""

    def __init__(self, path: str, skip_bad_rows: bool):
        self.path, self.skip_bad_rows, self.rows = path, skip_bad_rows, 0

    def parse(self, lines, no) -> "Readings":
        rows, where, skipped, ignored = array("d"), array("q"), [], 0
        for k, line in enumerate(lines):
            s = line.strip()
            if not s.startswith(RAW_PREFIX):
                ignored += bool(s)  # MotionCal sketches also print Uni:/Cal1:/Cal2: lines; they are not raw data
                continue
            fields = [f.strip() for f in s[len(RAW_PREFIX):].split(",")]
            problem = None
            if len(fields) != 9:
                problem = f"a Raw: line needs 9 integers, found {len(fields)}"
            else:
                try:
                    vals = [int(f) for f in fields]
                except ValueError:
                    problem = "a Raw: line needs 9 integers"
                else:
                    if any(abs(v) > MAX_ABS for v in vals):
                        problem = f"a Raw: value is out of range (|value| > {MAX_ABS:.0e})"
            if problem:
                if self.skip_bad_rows:
                    skipped.append(no + k)
                    continue
                raise InputError(problem, path=self.path, line=no + k, hint="fix the line or pass --skip-bad-rows")
            rows.extend(vals)
            where.append(no + k)
        data = np.frombuffer(rows, dtype=float).reshape(-1, 9) if rows else np.empty((0, 9))
        self.rows += len(data)
        arrays = {"accel": data[:, 0:3] * RAW_SCALE["accel"], "gyro": data[:, 3:6] * RAW_SCALE["gyro"],
                  "mag": data[:, 6:9] * RAW_SCALE["mag"]}
        return Readings(self.path, arrays, None, ["ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz"], "raw",
                        len(skipped), skipped, [], np.frombuffer(where, dtype=np.int64).copy(), dict(RAW_SCALE),
                        units={"accel": "g", "gyro": "deg/s", "mag": "uT"}, ignored=ignored,
                        names={k: list(TRIPLES[k]) for k in ("accel", "gyro", "mag")})

    def finish(self) -> None:
        if self.rows == 0:
            raise InputError("no Raw: readings found", path=self.path,
                             hint="a Raw: line holds 9 integers: Raw:ax,ay,az,gx,gy,gz,mx,my,mz")
def _split(line: str, delim: str | None) -> list[str]:
    return [f.strip() for f in (line.split(delim) if delim else line.split())]


def _delimiter(line: str) -> str | None:
    if ";" in line and _decimal_comma_row(_split(line, ";")):
        return ";"  # 1,5;2,5;3,5: a spreadsheet's decimal commas, not comma delimiters
    if "," in line:
        return ","
    if "\t" in line:
        return "\t"
    if ";" in line:
        return ";"
    return None


def _is_numeric_line(fields) -> bool:
    fields = _trim(fields)
    return bool(fields) and all(_NUM.match(f) or _DECIMAL_COMMA.match(f) for f in fields)


_DECIMAL_COMMA = re.compile(r"^[+-]?\d+,\d+([eE][+-]?\d+)?$")


def _decimal_comma_row(fields) -> bool:
    fields = _trim(fields)
    return len(fields) > 1 and all(_DECIMAL_COMMA.match(f) or _NUM.match(f) for f in fields) \
        and any(_DECIMAL_COMMA.match(f) for f in fields)


def _trim(fields):
    """Fields without the empty ones a trailing delimiter leaves at the end."""
    end = len(fields)
    while end > 1 and fields[end - 1] == "":
        end -= 1
    return fields[:end]


def _other_delimiter(s: str, delim: str | None) -> bool:
    return any(d in s for d in (",", "\t", ";") if d != delim)


class _TableParser:
    """CSV with a header or headerless numeric columns; one instance per file, fed block by block.

    What loggers and spreadsheets write is read as it is: quoted names, a trailing delimiter (empty
    columns are ignored), one row of units under the header, ``;`` with decimal commas, a time
    column in seconds, milliseconds or microseconds (``TimeUS``)."""

    def __init__(self, path, header, delim, width, cols, skip_bad_rows, preamble, line, units_row=None,
                 decimal_comma=False):
        parsed = [parse_name(n) for n in header] if header is not None else None
        names = [c.name for c in parsed] if parsed is not None else None
        self.path, self.names, self.delim, self.width = path, names, delim, width
        self.skip_bad_rows, self.preamble, self.decimal_comma = skip_bad_rows, preamble, decimal_comma
        self.select, self.spec, self.time_idx, self.temp_idx = _choose_columns(names, width, cols, path, line,
                                                                originals=header)
        self.columns = names or [str(i) for i in range(width)]
        units = [c.unit for c in parsed] if parsed is not None else [None] * width
        if units_row is not None:
            units = [u or (unit_of(f) if f else None) for u, f in zip(units, list(units_row) + [""] * width)]
        self.units, self.names_of = {}, {}
        for key, pos in self.spec.items():
            idx = [self.select[p] for p in pos]
            found = {units[i] for i in idx if units[i]}
            if len(found) == 1:
                self.units[key] = found.pop()
            if header is not None:
                self.names_of[key] = [header[i].strip().strip('"') for i in idx]
        if self.temp_idx is not None and units[self.select[self.temp_idx]]:
            self.units["temp"] = units[self.select[self.temp_idx]]
        self.time_scale = 1.0
        if self.time_idx is not None:
            tu = units[self.select[self.time_idx]]
            if tu:
                self.units["t"] = tu
            self.time_scale = seconds_per_unit(tu)

    @classmethod
    def start(cls, stream, path, cols, skip_bad_rows):
        """Find the first data line; the last non-comment line before it is the header (or, when that
        line is a row of units, the line before it).

        Returns the parser and the stream of blocks from the first data line on.
        """
        texts_seen, preamble, texts, found = [], [], 0, None
        for no, lines in stream:
            for k, line in enumerate(lines):
                s = line.strip()
                if not s or s.startswith("#"):
                    continue
                d = _delimiter(s)
                if _is_numeric_line(_split(s, d)):
                    found = (no, lines, k, d)
                    break
                texts_seen.append((no + k, s, d))
                texts += 1
            if found:
                break
        if found is None:
            if not texts_seen:
                raise InputError("the file is empty (no readings)", path=path, hint="record a session first")
            if texts == 1:
                raise InputError("no numeric rows after the header", path=path, line=texts_seen[-1][0],
                                 hint="the file holds a header only: record readings")
            raise InputError(f"no numeric rows in {texts} lines of text", path=path,
                             hint="is this a file of readings? expected a header such as ax,ay,az, then one reading a line")
        no, lines, k, delim = found
        start = no + k
        units_row = None
        header = texts_seen[-1] if texts_seen else None
        if header is not None and len(texts_seen) > 1 and is_units_row(_split(header[1], header[2])):
            units_row, header = _split(header[1], header[2]), texts_seen[-2]
        preamble = [t[1] for t in texts_seen[:-1 - (units_row is not None)]][-1000:]
        decimal_comma = delim != "," and any(_DECIMAL_COMMA.match(f) for f in _split(lines[k].strip(), delim))
        width = len(_trim(_split(lines[k].strip(), delim)))
        names = None
        if header is not None:
            if header[2] != delim and not (delim == ";" and header[2] is None):
                raise InputError("the header and the first data row use different delimiters", path=path,
                                 line=start, hint="use one delimiter (comma) throughout")
            names = _trim(_split(header[1], delim))
            if len(names) != width:
                raise InputError(f"the header has {len(names)} columns but the first row has {width}", path=path,
                                 line=start, hint="fix the header or the row")
        parser = cls(path, names, delim, width, cols, skip_bad_rows, preamble, start, units_row, decimal_comma)

        def rest():
            yield start, lines[k:]
            yield from stream

        return parser, rest()

    def parse(self, lines, no) -> "Readings":
        if self.decimal_comma:
            lines = [line.replace(",", ".") for line in lines]
        data = self._fast(lines) if lines else None
        if data is not None:
            where, skipped = np.arange(no, no + len(lines), dtype=np.int64), []
        else:
            data, where, skipped = self._slow(lines, no)
        arrays = {key: data[:, idx] for key, idx in self.spec.items()}
        time = data[:, self.time_idx] * self.time_scale if self.time_idx is not None else None
        temperature = data[:, self.temp_idx] if self.temp_idx is not None else None
        return Readings(self.path, arrays, time, self.columns, "csv", len(skipped), skipped, self.preamble, where,
                        units=dict(self.units), names=dict(self.names_of), temperature=temperature)

    def finish(self) -> None:
        pass

    def _fast(self, lines):
        """numpy's parser for a block of plain rows; None when the block needs the line-by-line parser
        (comments, blank lines, a bad row), which then names the line."""
        d = self.delim
        w = self.width - 1
        if d is not None and not all(line.count(d) == w or (line.count(d) == w + 1 and line.rstrip().endswith(d))
                                     for line in lines):
            return None  # a row with another number of fields: the slow path names it
        try:
            a = self._load(lines)
        except ValueError:
            return None
        if a is None or a.shape != (len(lines), len(self.select)):
            return None
        sensors = a if self.time_idx is None else np.delete(a, self.time_idx, axis=1)  # epoch ns exceed MAX_ABS
        if not np.isfinite(a).all() or np.abs(sensors).max(initial=0.0) > MAX_ABS:
            return None
        return a

    def _load(self, lines):
        """The selected fields of ``lines`` by ``np.loadtxt``; None when a row has another number of fields.
        With a delimiter the caller has counted them. Split on whitespace, every field is read and the width
        checked: numpy raises ValueError where rows differ, and a block whose rows are all of one other width
        (a single row, say) has that many columns."""
        if self.delim is not None:
            return np.loadtxt(lines, delimiter=self.delim, comments=None, ndmin=2, dtype=float, usecols=self.select)
        a = np.loadtxt(lines, comments=None, ndmin=2, dtype=float)
        return a[:, self.select] if a.shape[1] == self.width else None

    def _column(self, i: int) -> str:
        return self.names[i] if self.names else str(i)

    def _slow(self, lines, no):
        rows, where, skipped = array("d"), array("q"), []
        for k, line in enumerate(lines):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            fields = _trim(_split(s, self.delim))
            problem, vals = None, []
            if len(fields) != self.width:
                problem = (f"expected {self.width} fields, found {len(fields)}"
                           + (" (mixed delimiters?)" if _other_delimiter(s, self.delim) else ""))
            else:
                for j, i in enumerate(self.select):
                    try:
                        v = float(fields[i])
                    except ValueError:
                        problem = f"not a number in column {self._column(i)}: {fields[i][:24]!r}"
                        if _DECIMAL_COMMA.match(fields[i]):
                            problem += " (a decimal comma? use a point)"
                        break
                    limit = math.inf if j == self.time_idx else MAX_ABS  # epoch ns exceed any sensor's range
                    problem = _bad_value(fields[i], v, self._column(i), limit)
                    if problem:
                        break
                    vals.append(v)
            if problem:
                if self.skip_bad_rows:
                    skipped.append(no + k)
                    continue
                raise InputError(problem, path=self.path, line=no + k, hint="fix the row or pass --skip-bad-rows")
            rows.extend(vals)
            where.append(no + k)
        n_sel = len(self.select)
        data = np.frombuffer(rows, dtype=float).reshape(-1, n_sel) if rows else np.empty((0, n_sel))
        return data, np.frombuffer(where, dtype=np.int64).copy(), skipped


def _choose_columns(names, width, cols, path, line, originals=None):
    """Which fields to parse: returns (selected field indices, {sensor: positions in selection}, time position,
    temperature position)."""
    select: list[int] = []

    def pos(i):
        if i not in select:
            select.append(i)
        return select.index(i)

    time_pos = temp_pos = None
    if names is not None and TIME in names:
        time_pos = pos(names.index(TIME))
    if names is not None and TEMPERATURE in names:
        temp_pos = pos(names.index(TEMPERATURE))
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
                                 path=path, line=line, hint="name columns of the header, or count them from 0")
            idx = [names.index(c) for c in cols]
        key = "xyz"
        if names is not None:
            picked = [names[i] for i in idx]
            key = next((k for k, t in TRIPLES.items() if list(t) == picked), "xyz")
        return select, {key: [pos(i) for i in idx]}, time_pos, temp_pos
    if names is not None:
        spec = {}
        for key, triple in TRIPLES.items():
            if all(t in names for t in triple):
                spec[key] = [pos(names.index(t)) for t in triple]
        if not spec:
            seen = [o.strip().strip('"') for o in originals] if originals is not None else names
            raise InputError(f"no x,y,z columns in the header ({', '.join(seen)})", path=path, line=line - 1,
                             hint="name them ax,ay,az / mx,my,mz / x,y,z (or MagX, acc_x, …: docs/columns.md), "
                                  "or pick them with --columns I,J,K")
        return select, spec, time_pos, temp_pos
    # headerless
    if width == 3:
        return select, {"xyz": [pos(0), pos(1), pos(2)]}, None, None
    if width == 4:
        return select, {"xyz": [pos(1), pos(2), pos(3)]}, pos(0), None
    if width == 6:
        return select, {"accel": [pos(i) for i in range(3)], "mag": [pos(i) for i in range(3, 6)]}, None, None
    raise InputError(f"{width} numeric columns and no header", path=path, line=line,
                     hint="choose three with --columns I,J,K (counting from 0)")
