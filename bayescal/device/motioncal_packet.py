"""MotionCal's 68-byte calibration packet, so an existing Adafruit / PJRC sketch stores a bayescal result.

The packet, as PJRC MotionCal's ``send_calibration()`` writes it and the
Adafruit AHRS ``calibration.ino`` sketch's ``receiveCalibration()`` reads it:

======  =====  ==============================================================
bytes   count  content
======  =====  ==============================================================
0–1     2      signature 117, 84 (``"uT"``)
2–13    3      accelerometer zero-g offsets, float32 (m/s², subtracted)
14–25   3      gyroscope zero-rate offsets, float32 (rad/s, subtracted)
26–37   3      magnetometer hard iron, float32 (µT, subtracted)
38–41   1      geomagnetic field strength, float32 (µT)
42–65   6      soft-iron matrix W, float32: W_xx, W_yy, W_zz, W_xy, W_xz, W_yz
66–67   2      CRC-16 of bytes 0–65, low byte first
======  =====  ==============================================================

All floats are little-endian. The CRC is the reflected CRC-16 with polynomial
0xA001 and initial value 0xFFFF (``crc16_update`` in Adafruit_Sensor_Calibration,
avr-libc's ``_crc16_update``). The sketches check it by running the same CRC over
all 68 bytes, which gives 0 for a good packet. The sketch then applies
``m_cal = W (m_uT − hard_iron)`` to each magnetometer event (in µT) and
subtracts the accelerometer and gyroscope offsets.

**From a bayescal calibration.** A magnetometer calibration ``c = A (r − b)``
with ``|c| = F`` maps to the packet like this, with ``u`` µT per reading unit
(``ut_per_unit``: 1 for readings in µT, which is what ``bayescal record`` writes
for MotionCal ``Raw:`` lines; 0.1 for the raw ``Raw:`` integers):

- hard iron ``V = u · b`` (µT);
- the packet holds only a symmetric W, so A is first replaced by
  ``S = sqrtm(AᵀA)``, which gives the same ``|c|`` for every reading (only the
  rotation gauge is dropped; a symmetric-gauge fit already has ``S = A``);
- ``A' = S / u`` maps µT to the calibrated unit. MotionCal's own convention is a
  W of unit determinant with the field strength ``B`` carrying the size, so by
  default ``s = det(A')^(1/3)``, ``W = A' / s`` and ``B = F / s`` (µT, the
  field the sensor sees). Given ``field_ut`` (the local field in µT, e.g. from
  the World Magnetic Model), ``W = A' · field_ut / F`` and ``B = field_ut``, so
  the calibrated output is in µT at the true strength.

An accelerometer calibration adds only its offsets (the packet has no scale):
``accel_zerog = b · g_per_unit · 9.8`` m/s² (the sketches' own 9.8 m/s² per g,
so ``Raw:`` counts of 1/8192 g round-trip). Gyroscope offsets are sent as 0.
"""

from __future__ import annotations

import json
import math
import struct
import time
from pathlib import Path

import numpy as np

from bayescal.calibration import file_kind, sensor_sections
from bayescal.device.capture import open_port
from bayescal.errors import DeviceError, InputError

SIGNATURE = bytes([117, 84])
PACKET_SIZE = 68
MS2_PER_G = 9.8  # what the Adafruit sketches use for 8192 counts
_FLOATS = struct.Struct("<16f")
_SOFT_ORDER = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def crc16_update(crc: int, byte: int) -> int:
    """One byte of the reflected CRC-16 (polynomial 0xA001), exactly as the sketches compute it."""
    crc ^= byte
    for _ in range(8):
        crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    for b in data:
        crc = crc16_update(crc, b)
    return crc


def build_packet(mag_offset, field, softiron, accel_offset=(0.0, 0.0, 0.0), gyro_offset=(0.0, 0.0, 0.0)) -> bytes:
    """The 68-byte packet from physical values (µT, µT, symmetric 3×3, m/s², rad/s)."""
    w = np.asarray(softiron, dtype=float)
    if w.shape != (3, 3):
        raise ValueError("softiron must be a 3x3 matrix")
    if not np.allclose(w, w.T, rtol=1e-6, atol=1e-9):
        raise ValueError("the MotionCal packet holds a symmetric soft-iron matrix; symmetrise it first")
    values = [*np.ravel(accel_offset), *np.ravel(gyro_offset), *np.ravel(mag_offset), float(field),
              *(w[i, j] for i, j in _SOFT_ORDER)]
    if len(values) != 16 or not all(math.isfinite(v) for v in values):
        raise ValueError("the packet needs 16 finite numbers")
    body = SIGNATURE + _FLOATS.pack(*values)
    return body + struct.pack("<H", crc16(body))


def parse_packet(packet: bytes) -> dict:
    """Check a packet as the sketches do (signature, length, CRC over all 68 bytes is 0) and decode it."""
    packet = bytes(packet)
    if len(packet) != PACKET_SIZE:
        raise ValueError(f"a MotionCal packet has {PACKET_SIZE} bytes, not {len(packet)}")
    if packet[:2] != SIGNATURE:
        raise ValueError("a MotionCal packet starts with bytes 117, 84")
    if crc16(packet) != 0:
        raise ValueError("CRC check failed")
    v = _FLOATS.unpack(packet[2:66])
    w = np.empty((3, 3))
    for (i, j), x in zip(_SOFT_ORDER, v[10:16]):
        w[i, j] = w[j, i] = x
    return {"accel_offset": np.array(v[0:3]), "gyro_offset": np.array(v[3:6]), "mag_offset": np.array(v[6:9]),
            "field": v[9], "softiron": w}


class PacketReceiver:
    """Byte-by-byte receiver, a port of the sketches' ``receiveCalibration()`` (including its resync).

    ``feed(data)`` returns the list of packets (decoded dicts) completed by ``data``.
    """

    def __init__(self):
        self.buf = bytearray()
        self.bad = 0  # packets that failed the CRC

    def feed(self, data: bytes) -> list[dict]:
        out = []
        for b in bytes(data):
            if len(self.buf) == 0 and b != 117:
                continue
            if len(self.buf) == 1 and b != 84:
                self.buf.clear()
                continue
            self.buf.append(b)
            if len(self.buf) < PACKET_SIZE:
                continue
            if crc16(self.buf) == 0:
                out.append(parse_packet(bytes(self.buf)))
                self.buf.clear()
                continue
            self.bad += 1
            for i in range(2, PACKET_SIZE - 1):  # look for 117, 84 in the data before discarding
                if self.buf[i] == 117 and self.buf[i + 1] == 84:
                    del self.buf[:i]
                    break
            else:
                self.buf = bytearray([117]) if self.buf[-1] == 117 else bytearray()
        return out


# -- from bayescal calibrations ------------------------------------------------

def _load(path) -> list[dict]:
    """Each sensor a calibration file holds (a pair file, version 2, holds two), read leniently: only the
    offset, matrix and field the packet needs."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("no such file", path=path) from None
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise InputError("not a calibration file (not JSON)", path=path, hint="pass a file written by 'bayescal fit --out'") from None
    if not isinstance(data, dict) or data.get("format") != "bayescal.calibration":
        raise InputError("not a bayescal calibration file", path=path, hint="pass a file written by 'bayescal fit --out'")
    if file_kind(data) == "pair":
        return [_sensor(section, path) for section in sensor_sections(data)]
    return [_sensor(data, path)]


def _sensor(data, path) -> dict:
    if not isinstance(data, dict):
        raise InputError("calibration file lacks a sensor section", path=path)
    try:
        off = np.asarray(data["offset"], dtype=float).reshape(3)
        mat = np.asarray(data["matrix"], dtype=float).reshape(3, 3)
        fld = data.get("field", 1.0)
        mag = float(fld["magnitude"] if isinstance(fld, dict) else fld)
    except (KeyError, TypeError, ValueError):
        raise InputError("calibration file lacks offset (3), matrix (3x3) or field.magnitude", path=path) from None
    if not (np.all(np.isfinite(off)) and np.all(np.isfinite(mat)) and math.isfinite(mag) and mag > 0):
        raise InputError("calibration file holds non-finite numbers", path=path)
    unit = fld.get("unit", "") if isinstance(fld, dict) else ""
    return {"sensor": data.get("sensor", ""), "offset": off, "matrix": mat, "field": mag, "unit": unit, "path": str(path)}


def load_calibrations(paths) -> tuple[dict | None, dict | None]:
    """Read one or two calibration files; returns (mag, accel) by their ``sensor`` key."""
    mag = accel = None
    for p in paths:
        for c in _load(p):
            if c["sensor"] == "mag" and mag is None:
                mag = c
            elif c["sensor"] == "accel" and accel is None:
                accel = c
            else:
                raise InputError(f"sensor {c['sensor']!r} (expected one mag and at most one accel calibration)",
                                 path=p)
    if mag is None and accel is None:
        raise InputError("no calibration given")
    return mag, accel


def _sym_sqrt(m: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(m)
    return (v * np.sqrt(np.clip(w, 0, None))) @ v.T


def packet_values(mag: dict | None, accel: dict | None = None, ut_per_unit: float = 1.0,
                  field_ut: float | None = None, g_per_unit: float = 1.0) -> dict:
    """The packet's physical values from calibrations (dicts with offset, matrix, field); see the module docstring."""
    out = {"accel_offset": np.zeros(3), "gyro_offset": np.zeros(3), "mag_offset": np.zeros(3),
           "field": 50.0, "softiron": np.eye(3)}
    if mag is not None:
        u = float(ut_per_unit)
        if not (math.isfinite(u) and u > 0):
            raise InputError(f"--ut-per-unit must be a positive number, not {ut_per_unit!r}")
        a = np.asarray(mag["matrix"], dtype=float)
        s = _sym_sqrt(a.T @ a) / u  # µT -> calibrated unit, symmetric
        det = np.linalg.det(s)
        if not det > 0:
            raise InputError("the magnetometer matrix is singular", path=mag.get("path"))
        if field_ut is None:
            scale = det ** (1 / 3)
            w, b = s / scale, mag["field"] / scale
        else:
            if not (math.isfinite(field_ut) and field_ut > 0):
                raise InputError(f"--field-ut must be a positive number, not {field_ut!r}")
            w, b = s * (field_ut / mag["field"]), float(field_ut)
        out.update(mag_offset=np.asarray(mag["offset"]) * u, field=float(b), softiron=0.5 * (w + w.T))
    if accel is not None:
        out["accel_offset"] = np.asarray(accel["offset"]) * float(g_per_unit) * MS2_PER_G
    return out


def plausibility(values: dict) -> list[str]:
    """Warnings for values that look like a unit mistake."""
    notes = []
    if not 10.0 <= values["field"] <= 200.0:
        notes.append(f"field strength {values['field']:.3g} uT is outside 10-200 uT: are the readings in uT? "
                     "(pass --ut-per-unit, e.g. 0.1 for raw Raw: integers, or --field-ut)")
    if np.max(np.abs(values["mag_offset"])) > 2000.0:
        notes.append("hard iron above 2000 uT looks like raw counts: pass --ut-per-unit")
    return notes


# -- talking to a sketch ---------------------------------------------------------

def _echo_values(line: str):
    """``Cal1:`` (10 numbers) / ``Cal2:`` (9 numbers) lines the sketches print; None for other lines."""
    for tag, n in (("Cal1:", 10), ("Cal2:", 9)):
        i = line.find(tag)
        if i >= 0:
            try:
                v = [float(x) for x in line[i + len(tag):].split(",")]
            except ValueError:
                return None
            return (tag, v) if len(v) == n else None
    return None


def echo_matches(values: dict, cal1, cal2) -> bool:
    """Whether a sketch's ``Cal1:``/``Cal2:`` echo (printed with 3 and 4 decimals) shows ``values``."""
    want1 = [*values["accel_offset"], *values["gyro_offset"], *values["mag_offset"], values["field"]]
    w = values["softiron"]
    want2 = list(np.ravel(w))
    ok1 = all(abs(a - b) <= 1.5e-3 + 1e-6 * abs(b) for a, b in zip(cal1, want1))
    ok2 = all(abs(a - b) <= 1.5e-4 + 1e-6 * abs(b) for a, b in zip(cal2, want2))
    return ok1 and ok2


def send(port: str, packet: bytes, values: dict, baud: int = 115200, wait: float = 3.0) -> str:
    """Write ``packet`` to the sketch on ``port``; then listen up to ``wait`` s for its confirmation.

    Returns ``"confirmed"`` when the sketch printed "Wrote calibration" or echoed
    the new values in its ``Cal1:``/``Cal2:`` lines, ``"unconfirmed"`` when it
    printed neither (not every sketch echoes). Raises :class:`DeviceError` when
    the sketch says it could not save, or kept echoing other values.
    """
    import serial as pyserial


    ser = open_port(port, baud)
    try:
        ser.write(packet)
        ser.flush()
        deadline = time.monotonic() + wait
        buf, cal1, stale = b"", None, 0
        while time.monotonic() < deadline:
            buf += ser.read(max(1, ser.in_waiting))
            *lines, buf = buf.split(b"\n")
            for raw in lines:
                line = raw.decode("ascii", "replace").strip()
                if "Couldn't save calibration" in line:
                    raise DeviceError(f"{port}: the sketch received the calibration but could not save it")
                if "Wrote calibration" in line:
                    return "confirmed"
                echo = _echo_values(line)
                if echo is None:
                    continue
                tag, v = echo
                if tag == "Cal1:":
                    cal1 = v
                elif cal1 is not None:
                    if echo_matches(values, cal1, v):
                        return "confirmed"
                    stale, cal1 = stale + 1, None
        if stale >= 2:
            raise DeviceError(f"{port}: the sketch still reports a different calibration after {wait:g} s",
                              hint="check that it runs a MotionCal-compatible receiveCalibration() and retry")
        return "unconfirmed"
    except pyserial.SerialException as e:
        raise DeviceError(f"{port}: {e}") from None
    finally:
        ser.close()
