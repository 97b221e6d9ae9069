"""Serial capture with pyserial: read a board's sensor lines and write every complete one to CSV.

Line formats (``fmt="auto"`` detects them):

- ``raw``: MotionCal ``Raw:`` lines as the Adafruit and PJRC calibration
  sketches print them, 9 integers ``ax,ay,az,gx,gy,gz,mx,my,mz`` in units of
  1/8192 g, 1/16 °/s and 0.1 µT. They are written converted to g, °/s and µT
  (``int / 8192``, ``int / 16``, ``int / 10``, exactly invertible), as
  :func:`bayescal.readings.formats.read_readings` converts a ``Raw:`` log, so a recording and
  a raw log of the same session fit to the same numbers. The
  sketches' other lines (``Uni:``, ``Cal1:``, ``Cal2:``) are ignored.
- ``csv``: a header line naming the columns (``ax,ay,az``, ``mx,my,mz``,
  ``x,y,z``, ``t``...; comma, tab, semicolon or space separated) followed by
  numeric lines, written as they came.
- plain numeric columns without a header: named with ``columns=``, or by their
  count: 3 -> ``ax,ay,az`` / ``mx,my,mz`` by ``sensor`` (``x,y,z`` when it is not
  given), 6 -> ``ax,ay,az,mx,my,mz``, 9 -> ``ax,ay,az,gx,gy,gz,mx,my,mz``; one
  more leading column is ``t``. The count is settled by three lines in a row.

The output is CSV with a header ``t_host,<columns>``; ``t_host`` is the host's
Unix time in seconds when the line arrived (lines that arrive in one read share
it). Rows go to the file with one ``write`` per read as they arrive, so the file
is valid at every moment: a crash, a kill or an unplugged cable leaves every
complete line received, and never half a row.

What is not data is counted, never written: lines with the wrong number of
fields, unreadable lines (garbage bytes, a wrong baud rate, text, NaN), and a
first line that may have been cut: it is kept only when the port stayed silent
for a first read (:data:`READ_TIMEOUT`, 0.1 s) after opening, i.e. the device
started sending while we listened (a board that resets when the port opens, or
a sketch that waits for the host); a ``Raw:`` line, whose prefix marks its start,
is always kept. If nothing readable arrives within ``wait`` seconds
the capture stops with "no readable lines at 115200 baud; try --baud 9600 or
check the sketch".
"""

from __future__ import annotations

import errno as _errno
import math
import os
import re
import signal
import threading
import time
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path

import numpy as np

from bayescal.errors import DeviceError, InputError
from bayescal.readings.columns import AXIS_NAMES, KNOWN, TRIPLES, canonical_name
from bayescal.readings.sphere_coverage import SessionCoverage
from bayescal.vocabulary import RAW_COLUMNS, RAW_COUNTS_PER_UNIT, RAW_PREFIX, STREAM_SENSORS

FORMATS = ("auto", "raw", "csv")
SENSORS = STREAM_SENSORS
DEFAULT_BAUD = 115200
DEFAULT_WAIT = 5.0
READ_TIMEOUT = 0.1  # s; a read that times out before the first byte shows the first line was not cut
MAX_LINE = 4096  # bytes; a longer run without a newline is garbage
MIN_SAMPLES_COVERED = 50

_INT = re.compile(r"^[+-]?\d+$")
_NUM = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_ .()\[\]/%^-]*$")
_TAGGED = re.compile(r"^[A-Za-z][A-Za-z0-9]{0,11}:")  # Uni:, Cal1:, Ori: ... lines of the sketches
_PROSE = re.compile(r"^[A-Za-z*][^,;\t]*[A-Za-z]{3,}[^,;\t]* [^,;\t]*$")  # "Wrote calibration", "Failed to find sensors"
_AXES = AXIS_NAMES


# -- lines -> rows ---------------------------------------------------------------

def _fields(line: str) -> list[str]:
    for d in (",", "\t", ";"):
        if d in line:
            return [f.strip() for f in line.split(d)]
    return line.split()


def _normalise(name: str) -> str:
    """Axis names made canonical (``"Acc_X"``, ``"ax [g]"``, ``"mag_x_uT"`` -> ``"ax"``, ``"ax"``, ``"mx"``);
    other names (``time_ms``) only lower-cased."""
    n = canonical_name(name)
    return n if n in _AXES else name.strip().lower()


def default_columns(count: int, sensor: str | None) -> list[str] | None:
    """Column names for ``count`` headerless numeric fields (see the module docstring), or None."""
    lead = ["t"] if count in (4, 7, 10) else []
    n = count - len(lead)
    if n == 3:
        if sensor == "both":
            return None
        return lead + list(TRIPLES.get(sensor or "xyz"))
    if n == 6:
        return lead + ["ax", "ay", "az", "mx", "my", "mz"]
    if n == 9:
        return lead + list(RAW_COLUMNS)
    return None


class LineParser:
    """Turns text lines into rows of field strings, detecting the format and counting what it skips.

    ``feed(line, t)`` returns the rows ``(t, [field, ...])`` that became ready
    (format detection may release several at once); ``columns`` is the list of
    names once known. Counters: ``wrong_count``, ``unreadable``, ``ignored``.
    """

    def __init__(self, fmt: str = "auto", sensor: str | None = None, columns=None):
        if fmt not in FORMATS:
            raise InputError(f"unknown --format {fmt!r}", hint=f"choose one of {', '.join(FORMATS)}")
        if sensor is not None and sensor not in SENSORS:
            raise InputError(f"unknown --sensor {sensor!r}", hint=f"choose one of {', '.join(SENSORS)}")
        self.fmt, self.sensor = fmt, sensor
        self.names = [_normalise(c) for c in columns] if columns else None
        if self.names and (len(set(self.names)) != len(self.names) or "t_host" in self.names):
            raise InputError(f"--columns {','.join(columns)}: names must be distinct and not t_host")
        self.kind: str | None = None  # "raw" | "csv" | "plain"
        self.columns: list[str] | None = None
        self.header: list[str] | None = None
        self.wrong_count = self.unreadable = self.ignored = 0
        self.examples: list[str] = []  # a few skipped lines, for the summary
        self.last_text: str | None = None  # the last message the sketch printed (Failed to find sensors...)
        self._pending: list[tuple[float, list[str]]] = []

    # bookkeeping
    def _skip(self, kind: str, line: str):
        setattr(self, kind, getattr(self, kind) + 1)
        if len(self.examples) < 3:
            self.examples.append(line[:60])
        return []

    def _lock(self, kind: str, columns: list[str]):
        self.kind, self.columns = kind, columns

    def feed(self, line: str, t: float) -> list[tuple[float, list[str]]]:
        s = line.strip()
        if not s or s.startswith("#"):
            return self._ignore()
        if not s.isascii() or not s.replace("\t", " ").isprintable():
            return self._skip("unreadable", s)
        if self.fmt == "raw" or self.kind == "raw" or (self.kind is None and RAW_PREFIX in s):
            return self._raw(s, t)
        if _TAGGED.match(s):
            return self._ignore()  # a labelled line of a sketch (Uni:, Cal1:, ...), not a table row
        fields = _fields(s)
        if all(_NUM.match(f) for f in fields):
            return self._numeric(fields, t, s)
        return self._text(fields, s)

    def _ignore(self, text: str | None = None):
        self.ignored += 1
        if text is not None:
            self.last_text = text[:60]
        return []

    def _other(self, s: str):
        """A line that is not a row: a sketch's message or labelled line is ignored, anything else skipped."""
        if _TAGGED.match(s) or _PROSE.match(s):
            return self._ignore(s if _PROSE.match(s) else None)
        return self._skip("unreadable", s)

    def _raw(self, s: str, t: float):
        i = s.rfind(RAW_PREFIX)
        if i < 0:
            return self._other(s)
        if self.kind is None:
            self._lock("raw", list(RAW_COLUMNS))
        fields = [f.strip() for f in s[i + len(RAW_PREFIX):].split(",")]
        if len(fields) != 9:
            return self._skip("wrong_count", s)
        if not all(_INT.match(f) for f in fields):
            return self._skip("unreadable", s)
        return [(t, [repr(int(f) / c) for f, c in zip(fields, RAW_COUNTS_PER_UNIT)])]

    def _text(self, fields, s):
        """A non-numeric line: a header, a repeated header, a message, or junk."""
        names = [_normalise(f) for f in fields]
        looks_header = (len(names) >= 2 and all(_NAME.match(f) for f in fields) and len(set(names)) == len(names)
                        and sum(canonical_name(f) in KNOWN for f in fields) >= 2)
        if looks_header and self.kind is None and self.names is None:
            if "t_host" in names:
                raise InputError("the device's header has a t_host column", hint="rename it in the sketch")
            self.header = list(names)
            if self.sensor in ("accel", "mag") and set(TRIPLES["xyz"]) <= set(names) \
                    and not set(TRIPLES[self.sensor]) & set(names):
                names = [dict(zip(TRIPLES["xyz"], TRIPLES[self.sensor])).get(n, n) for n in names]  # x -> ax / mx
            self._lock("csv", names)
            for _, f in self._pending:  # numbers before the header: of unknown layout, not written
                self._skip("unreadable", ",".join(f))
            self._pending.clear()
            return []
        if looks_header and (self.header is None or names == self.header):
            return self._ignore()  # a repeated header (the board reset), or one the user's --columns replace
        if self.kind is None:
            return self._ignore(s)  # a banner before the data
        return self._other(s)

    def _numeric(self, fields, t, s):
        if self.kind in ("csv", "plain"):
            if len(fields) != len(self.columns):
                return self._skip("wrong_count", s)
            if not all(math.isfinite(float(f)) for f in fields):
                return self._skip("unreadable", s)
            return [(t, fields)]
        if self.names is not None:  # the user named the columns: no need to wait
            self._lock("plain", self.names)
            return self._numeric(fields, t, s)
        self._pending.append((t, fields))
        counts = [len(f) for _, f in self._pending[-3:]]
        if len(counts) == 3 and len(set(counts)) == 1:
            return self._settle(counts[0])
        if len(self._pending) > 30:  # never agreeing: drop the oldest
            self._pending.pop(0)
            self.wrong_count += 1
        return []

    def _settle(self, count: int):
        cols = default_columns(count, self.sensor)
        if cols is None:
            raise InputError(f"the device prints {count} numbers a line and no header",
                             hint="name the columns with --columns (e.g. --columns ax,ay,az,gx,gy,gz)"
                             if count != 3 else "a line of 3 numbers is one sensor: pass --sensor accel or mag")
        self._lock("plain", cols)
        pending, self._pending = self._pending, []
        rows = []
        for t, f in pending:
            if len(f) == count:
                rows.append((t, f))
            else:
                self._skip("wrong_count", ",".join(f))
        return rows

    def finish(self) -> list[tuple[float, list[str]]]:
        """At the end: rows still waiting for the column count to settle (if they agree)."""
        if self.kind is None and self._pending:
            counts = {len(f) for _, f in self._pending}
            if len(counts) == 1 and default_columns(next(iter(counts)), self.sensor) is not None:
                return self._settle(counts.pop())
            self.wrong_count += len(self._pending)
            self._pending = []
        return []

    @property
    def skipped(self) -> int:
        return self.wrong_count + self.unreadable


class LineSplitter:
    """Bytes in, complete lines out (``\\n`` or ``\\r\\n``); the unfinished tail waits for more."""

    def __init__(self):
        self.tail = b""
        self.overlong = 0

    def feed(self, data: bytes) -> list[bytes]:
        parts = (self.tail + data).split(b"\n")
        self.tail = parts.pop()
        if len(self.tail) > MAX_LINE:  # no newline for too long: garbage
            self.tail = b""
            self.overlong += 1
        return [p.rstrip(b"\r") for p in parts]


# -- the port ----------------------------------------------------------------------

def list_ports() -> list[tuple[str, str, str]]:
    """``(device, description, hardware id)`` of each serial port pyserial finds."""
    from serial.tools import list_ports as lp

    return sorted((p.device, p.description or "", p.hwid or "") for p in lp.comports())


def open_port(port: str, baud: int = DEFAULT_BAUD, timeout: float = READ_TIMEOUT):
    """Open ``port`` with pyserial (exclusively); a missing, busy or forbidden port is an :class:`InputError`."""
    import serial as pyserial

    try:
        return pyserial.Serial(port, int(baud), timeout=timeout, exclusive=True)
    except ValueError as e:
        raise InputError(f"cannot use {baud} baud ({e})", path=port) from None
    except pyserial.SerialException as e:
        raise _port_error(port, e) from None


def _port_error(port, e) -> InputError:
    code = e.errno if isinstance(e.errno, int) else None
    text = str(e)
    if code in (_errno.ENOENT, _errno.ENODEV, _errno.ENXIO):
        return InputError("no such serial port", path=port,
                          hint="plug the board in, or run 'bayescal ports' to list the ports")
    if code in (_errno.EACCES, _errno.EPERM):
        return InputError("permission denied", path=port,
                          hint="on Linux add yourself to the dialout group (sudo usermod -aG dialout $USER) and log in again")
    if code in (_errno.EBUSY, _errno.EAGAIN, _errno.EWOULDBLOCK) or "exclusively lock" in text:
        return InputError("the port is busy: another program has it open", path=port,
                          hint="close the Arduino serial monitor, MotionCal or another 'bayescal record'")
    if "configure port" in text or code == _errno.ENOTTY:
        return InputError("not a serial port", path=port, hint="run 'bayescal ports' to list the ports")
    return InputError(f"cannot open the port ({text})", path=port)


# -- capture ------------------------------------------------------------------------

@dataclass
class Summary:
    """What a capture did; ``text()`` is the report printed at the end."""

    port: str
    out: str
    baud: int
    samples: int = 0
    elapsed: float = 0.0
    columns: list = dc_field(default_factory=list)
    format: str | None = None
    wrong_count: int = 0
    unreadable: int = 0
    ignored: int = 0
    first_line_dropped: bool = False
    last_line_cut: bool = False
    examples: list = dc_field(default_factory=list)
    coverage: dict = dc_field(default_factory=dict)
    stopped: str = ""  # samples | duration | covered | sd | interrupted | disconnected

    @property
    def skipped(self) -> int:
        return self.wrong_count + self.unreadable

    @property
    def rate(self) -> float:
        return self.samples / self.elapsed if self.elapsed > 0 else 0.0

    def text(self) -> str:
        reason = {"samples": "sample count reached", "duration": "duration reached", "covered": "coverage reached",
                  "sd": "every offset and scale standard error below the --until-sd target",
                  "interrupted": "stopped by you", "disconnected": "the device disconnected"}.get(self.stopped, self.stopped)
        lines = [f"recorded {self.samples} samples in {self.elapsed:.1f} s ({self.rate:.1f}/s) to {self.out}"
                 + (f" [{self.format}: {','.join(self.columns)}]" if self.columns else "") + f"; {reason}"]
        if self.skipped:
            ex = f" (e.g. {self.examples[0]!r})" if self.examples else ""
            lines.append(f"skipped {self.skipped} lines: {self.wrong_count} with the wrong number of fields, "
                         f"{self.unreadable} unreadable{ex}")
        notes = []
        if self.ignored:
            notes.append(f"ignored {self.ignored} non-data lines (headers, comments, Uni:/Cal lines)")
        if self.first_line_dropped:
            notes.append("dropped the first line (it may have been cut)")
        if self.last_line_cut and self.stopped in ("interrupted", "disconnected"):
            notes.append("the last line was cut off and not written")
        if notes:
            lines.append("; ".join(notes))
        if self.coverage:
            lines.append("coverage of the sphere: " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in self.coverage.items()))
        return "\n".join(lines)


class _CoverageTracker:
    """The live coverage of each sensor: :class:`~bayescal.readings.sphere_coverage.SessionCoverage` of its readings so far.

    That figure never decreases as rows arrive (it does not refit one centre to everything
    seen, which made the old figure fall while the board was turned), and it is the same
    as :func:`~bayescal.readings.sphere_coverage.session_coverage` of the recorded rows. Each update costs
    the new rows plus, once per block, a small sphere fit.
    """

    def __init__(self, columns: list[str], sensor: str | None):
        want = {"accel": ["accel", "xyz"], "mag": ["mag", "xyz"], "both": ["accel", "mag"],
                None: ["accel", "mag", "xyz"]}[sensor]
        self.index = {}
        for key in want:
            if all(c in columns for c in TRIPLES[key]):
                if key == "xyz" and self.index:
                    continue
                label = key if key != "xyz" else (sensor if sensor in ("accel", "mag") else "xyz")
                self.index[label] = [columns.index(c) for c in TRIPLES[key]]
        self.sessions = {k: SessionCoverage() for k in self.index}
        self._finite = {k: 0 for k in self.index}  # finite rows, and their range (a missing sensor prints zeros)
        self._lo = {k: None for k in self.index}
        self._hi = {k: None for k in self.index}

    def add(self, rows) -> dict:
        """Bins the new rows; returns each tracked sensor's finite rows among them, as (k, 3) arrays."""
        if not rows:
            return {}
        parsed = {}
        for k, idx in self.index.items():
            a = np.array([[float(f[i]) for i in idx] for _, f in rows], dtype=float).reshape(-1, 3)
            fin = a[np.all(np.isfinite(a), axis=1)]
            if len(fin):
                lo, hi = fin.min(axis=0), fin.max(axis=0)
                self._lo[k] = lo if self._lo[k] is None else np.minimum(self._lo[k], lo)
                self._hi[k] = hi if self._hi[k] is None else np.maximum(self._hi[k], hi)
                self._finite[k] += len(fin)
            self.sessions[k].add(fin)
            parsed[k] = fin
        return parsed

    def coverage(self) -> dict:
        out = {}
        for k, sc in self.sessions.items():
            if self._finite[k] > 10 and np.all(self._hi[k] == self._lo[k]):
                continue  # a sensor that is not there prints zeros
            out[k] = sc.coverage()
        return out


def record(port: str, out, *, baud: int = DEFAULT_BAUD, fmt: str = "auto", sensor: str | None = None,
           columns=None, duration: float | None = None, samples: int | None = None,
           until_covered: float | None = None, wait: float = DEFAULT_WAIT, force: bool = False,
           progress=None, on_open=None, handle_signals: bool = True, live=None) -> Summary:
    """Capture from ``port`` into the CSV file ``out`` until a limit, Ctrl-C, or the device goes away.

    Stops after ``samples`` rows, ``duration`` seconds, or when the coverage of
    every tracked sensor reaches ``until_covered`` (0 to 1; at least
    :data:`MIN_SAMPLES_COVERED` rows); without a limit it runs until Ctrl-C
    (SIGINT) or SIGTERM, which end it cleanly. ``on_open()`` is called once the
    port is open; ``progress(status)`` about 4 times a second with a dict
    (samples, elapsed, rate, skipped, coverage, and ``live``: the live fit's line of text).

    ``live`` (a :class:`bayescal.live.session.LiveSession`) is handed every sensor's new rows as
    they are written; its fit runs in its own thread. When it was made with ``until_sd``, the
    capture stops once its :meth:`~bayescal.live.session.LiveSession.sd_reached` (``stopped`` is
    ``"sd"``).

    Returns the :class:`Summary`. Raises :class:`~bayescal.errors.InputError`
    for a bad option, an existing ``out`` (unless ``force``), a missing or busy
    port, and when no readable line arrives within ``wait`` seconds (no file is
    written then); :class:`DeviceError` (with ``.summary``) when the device
    disconnects, after closing a complete file.
    """
    parser = LineParser(fmt, sensor, columns)
    for name, v in (("--duration", duration), ("--samples", samples), ("--wait", wait)):
        if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise InputError(f"{name} must be a positive number, not {v!r}")
    if until_covered is not None and not 0 < until_covered <= 1:
        raise InputError(f"--until-covered takes a fraction between 0 and 1, not {until_covered!r}")
    out = Path(out)
    if out.exists() and not force:
        raise InputError("the output file exists", path=out, hint="choose another --out or pass --force to overwrite")
    if not out.parent.is_dir():
        raise InputError("no such folder for the output file", path=out)

    summary = Summary(str(port), str(out), int(baud))
    stop: list[str] = []
    ser = open_port(port, baud)
    if on_open is not None:
        on_open()
    restore = _install_signals(stop) if handle_signals else {}
    writer = _RowWriter(out, force)
    splitter = LineSplitter()
    tracker = None
    t_open = time.monotonic()
    first_byte = last_cov = last_progress = None
    suspect = quiet = False
    try:
        while True:
            try:
                chunk = _read(ser)
            except KeyboardInterrupt:  # no handler of ours (handle_signals=False)
                stop.append("interrupted")
                chunk = b""
            now = time.monotonic()
            if stop:  # take what the OS has already received, then finish
                chunk += _read(ser, drain=True)
            if not chunk and first_byte is None:
                quiet = True  # a read timed out: the port was silent after opening
            if chunk:
                if first_byte is None:
                    first_byte = now
                    suspect = not quiet
                rows = []
                t_host = time.time()
                for raw in splitter.feed(chunk):
                    line = raw.decode("ascii", "replace")
                    if suspect:
                        suspect = False
                        if RAW_PREFIX not in line and line.strip():
                            summary.first_line_dropped = True
                            continue
                    rows.extend(parser.feed(line, t_host))
                if rows:
                    if samples is not None:
                        rows = rows[: samples - writer.rows]
                    if not writer.started:
                        tracker = _CoverageTracker(parser.columns, sensor)
                        if until_covered is not None and not tracker.index:
                            raise InputError(f"--until-covered needs accel or mag columns (found {','.join(parser.columns)})")
                        writer.start(parser.columns)
                    writer.write(rows)
                    parsed = tracker.add(rows)
                    if live is not None:
                        live.add(parsed, len(rows))
            if stop:
                summary.stopped = stop[0]
                break
            if samples is not None and writer.rows >= samples:
                summary.stopped = "samples"
                break
            if duration is not None and now - t_open >= duration:
                summary.stopped = "duration"
                break
            if not writer.started and now - t_open >= wait:
                alt = 9600 if int(baud) != 9600 else 115200
                said = f" (the device printed {parser.last_text!r})" if parser.last_text else ""
                raise InputError(f"no readable lines at {int(baud)} baud{said}", path=port,
                                 hint=f"try --baud {alt} or check the sketch")
            if tracker is not None and (until_covered is not None or progress is not None) and (
                    last_cov is None or now - last_cov >= 0.5):
                last_cov = now
                summary.coverage = tracker.coverage()
                if (until_covered is not None and writer.rows >= MIN_SAMPLES_COVERED and summary.coverage
                        and min(summary.coverage.values()) >= until_covered):
                    summary.stopped = "covered"
                    break
            if live is not None and live.until_sd is not None and live.sd_reached():
                summary.stopped = "sd"
                break
            if progress is not None and (last_progress is None or now - last_progress >= 0.25):
                last_progress = now
                progress(_status(summary, writer, parser, now - t_open, live))
    except _Gone as e:
        summary.stopped = "disconnected"
        _finish(summary, writer, parser, splitter, tracker, t_open, samples)
        writer.close()
        kept = (f"{out} holds the {writer.rows} complete rows received" if writer.started
                else "nothing was written")
        raise DeviceError(f"{port}: the device disconnected ({e})", hint=kept, summary=summary) from None
    except KeyboardInterrupt:  # outside the read, without our handler
        summary.stopped = "interrupted"
        _finish(summary, writer, parser, splitter, tracker, t_open, samples)
    else:
        _finish(summary, writer, parser, splitter, tracker, t_open, samples)
    finally:
        _restore_signals(restore)
        try:
            ser.close()
        except Exception:  # a vanished device may fail to close
            pass
        writer.close()
    return summary


class _Gone(Exception):
    """The port failed under us (unplugged, the other end closed)."""


def _read(ser, drain: bool = False) -> bytes:
    """What the port has (waits up to its timeout for the first byte unless ``drain``); errors become _Gone."""
    import serial as pyserial

    try:
        n = ser.in_waiting
        if drain:
            return ser.read(min(n, 1 << 20)) if n else b""
        return ser.read(max(1, min(n, 1 << 16)))
    except (pyserial.SerialException, OSError) as e:
        if drain:
            return b""
        text = str(e)
        raise _Gone("read failed" if "readiness to read" in text else text.replace("read failed: ", "")) from None


def _finish(summary, writer, parser, splitter, tracker, t_open, samples):
    rows = parser.finish()  # lines still waiting for the column count to settle
    if samples is not None:
        rows = rows[: max(0, samples - writer.rows)]
    if rows:
        if not writer.started:
            writer.start(parser.columns)
        writer.write(rows)
    summary.samples = writer.rows
    summary.elapsed = time.monotonic() - t_open
    summary.columns = list(parser.columns or [])
    summary.format = parser.kind
    summary.wrong_count, summary.unreadable = parser.wrong_count, parser.unreadable + splitter.overlong
    summary.ignored, summary.examples = parser.ignored, list(parser.examples)
    summary.last_line_cut = bool(splitter.tail.strip())
    if tracker is not None:
        summary.coverage = tracker.coverage()


def _status(summary, writer, parser, elapsed, live=None) -> dict:
    return {"samples": writer.rows, "elapsed": elapsed, "rate": writer.rate(), "skipped": parser.skipped,
            "coverage": dict(summary.coverage), "columns": parser.columns,
            "live": live.line() if live is not None else ""}


class _RowWriter:
    """The CSV file: created with its header when the first row is ready; one ``os.write`` per batch of rows."""

    def __init__(self, path: Path, force: bool):
        self.path, self.force = path, force
        self.fd = None
        self.rows = 0
        self.started = False
        self.last_us = -1  # the last t_host written, in whole microseconds
        self._last_sync = time.monotonic()
        self._times: list[tuple[float, int]] = []

    def start(self, columns):
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if self.force else os.O_EXCL)
        try:
            self.fd = os.open(self.path, flags, 0o644)
        except FileExistsError:
            raise InputError("the output file appeared while recording started", path=self.path,
                             hint="choose another --out or pass --force") from None
        self.started = True
        self._write(("t_host," + ",".join(columns) + "\n").encode())

    def write(self, rows):
        if not rows:
            return
        out = []
        for t, f in rows:  # lines read together share a host time: 1 µs apart, so t_host strictly increases
            us = max(int(round(t * 1e6)), self.last_us + 1)  # integer µs: float steps of 1e-6 at 1.8e9 s drift
            self.last_us = us
            out.append(f"{us // 1_000_000}.{us % 1_000_000:06d},{','.join(f)}\n")
        text = "".join(out)
        self._write(text.encode())
        self.rows += len(rows)
        now = time.monotonic()
        self._times.append((now, self.rows))
        if len(self._times) > 64:
            self._times = self._times[-32:]
        if now - self._last_sync > 1.0:
            os.fsync(self.fd)
            self._last_sync = now

    def rate(self) -> float:
        recent = [x for x in self._times if x[0] >= time.monotonic() - 2.0]
        if len(recent) < 2 or recent[-1][0] == recent[0][0]:
            return 0.0
        return (recent[-1][1] - recent[0][1]) / (recent[-1][0] - recent[0][0])

    def _write(self, data: bytes):
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)
            view = view[n:]

    def close(self):
        if self.fd is not None:
            try:
                os.fsync(self.fd)
            finally:
                os.close(self.fd)
                self.fd = None


def _install_signals(stop: list) -> dict:
    if threading.current_thread() is not threading.main_thread():
        return {}

    def handler(signum, frame):
        if not stop:
            stop.append("interrupted")

    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(sig) is not signal.SIG_IGN:  # a shell's background job ignores SIGINT: keep that
            old[sig] = signal.signal(sig, handler)
    return old


def _restore_signals(old: dict):
    for sig, h in old.items():
        signal.signal(sig, h)
