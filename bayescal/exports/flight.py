"""ArduPilot ``.parm`` and PX4 (QGroundControl) parameter files of a calibration.

The conventions, from the projects' own code (docs/exports.md cites each):

- **ArduPilot, compass** (``libraries/AP_Compass/AP_Compass_Backend.cpp``, ``correct_field``):
  ``field = M · (raw + OFS)`` in milligauss, ``M = [[DIA_X, ODI_X, ODI_Y], [ODI_X, DIA_Y, ODI_Z],
  [ODI_Y, ODI_Z, DIA_Z]]``. So ``OFS = −b`` and ``M`` the symmetric matrix.
- **ArduPilot, accelerometer** (``libraries/AP_InertialSensor/AP_InertialSensor_Backend.cpp``,
  ``_rotate_and_correct_accel``): ``accel = (raw − ACCOFFS) ⊙ ACCSCAL`` in m/s².
- **PX4, magnetometer** (``src/lib/sensor_calibration/Magnetometer.hpp``, ``Correct``):
  ``field = S · (raw − OFF)`` in gauss, ``S`` symmetric with the scales on the diagonal and
  ``XODIAG = S₀₁``, ``YODIAG = S₀₂``, ``ZODIAG = S₁₂``.
- **PX4, accelerometer** (``src/lib/sensor_calibration/Accelerometer.hpp``, ``Correct``):
  ``accel = (raw − OFF) ⊙ SCALE`` in m/s².

A flight controller's raw readings are already in physical units (its driver scales them), so a
calibration normalised to 1 cannot be expressed: :class:`~bayescal.errors.InputError` (exit 2).
"""

from __future__ import annotations

import math

import numpy as np

from bayescal.errors import InputError

TO_MILLIGAUSS = {"mG": 1.0, "mgauss": 1.0, "G": 1000.0, "gauss": 1000.0, "uT": 10.0, "µT": 10.0, "nT": 0.01}
TO_MS2 = {"m/s2": 1.0, "m/s^2": 1.0, "m/s²": 1.0, "g": 9.80665}
RAW_UNITS = ("uT", "mG", "G", "nT", "m/s2", "g")
ARDUPILOT_LIMITS = {"diagonal": (0.2, 5.0), "off_diagonal": 1.0, "offset_mG": 1800.0}  # COMPASS_OFFS_MAX default
PX4_SCALE = (0.1, 3.0)
ACCEL_SANE = (0.5, 2.0)  # bayescal's own check: an accelerometer scale this far from 1 means a wrong --raw-unit
SIGMAS_WARN = 3.0


def parameters(cal, target: str, raw_unit: str | None = None, instance: int | None = None,
               field_unit: str | None = None) -> tuple[str, list]:
    """``(file text, warnings)`` of ``cal`` (one sensor) for ``target`` (``ardupilot`` or ``px4``).

    ``field_unit`` names the unit of the calibration's field where the file does not (a single-sensor
    fit with ``--field 50`` records the magnitude only); a field of 1 with no unit is refused."""
    if getattr(cal, "kind", "sensor") == "pair":
        raise InputError(f"--format {target} takes one sensor; this is a pair calibration",
                         hint="export each sensor from its own fit (bayescal fit FILE --sensor mag / accel)")
    first, last = (1, 3) if target == "ardupilot" else (0, 3)
    if instance is not None and not first <= instance <= last:
        raise InputError(f"--instance {instance}: {target} numbers its sensors {first} to {last}",
                         hint=f"e.g. --instance {first + 1}")
    sensor = cal.sensor
    table = TO_MILLIGAUSS if sensor == "mag" else TO_MS2
    known = cal.field_unit if cal.field_unit in table else None
    if field_unit is not None and field_unit not in table:
        raise InputError(f"--field-unit {field_unit} is not a {'magnetic' if sensor == 'mag' else 'acceleration'} unit",
                         hint=f"one of {', '.join(u for u in RAW_UNITS if u in table)}")
    if known is None and field_unit is not None and cal.field != 1.0:
        known = field_unit
    field_unit = known or cal.field_unit or ""
    if known is None:
        raise InputError(f"this calibration's field is in {field_unit or 'no unit'} ({cal.field:g}): {target} needs "
                         "the calibrated field in physical units",
                         hint="fit with --field and the local field (e.g. --field 50, then export with --field-unit uT) "
                              "or --lat/--lon/--date so the field is in uT (or m/s2)")
    raw_unit = raw_unit or field_unit
    if raw_unit not in table:
        raise InputError(f"--raw-unit {raw_unit} is not a {'magnetic' if sensor == 'mag' else 'acceleration'} unit",
                         hint=f"one of {', '.join(u for u in RAW_UNITS if u in table)}")
    target_unit = ("mG" if target == "ardupilot" else "G") if sensor == "mag" else "m/s2"
    t = table[target_unit]
    u = table[raw_unit] / t  # raw unit -> target unit
    k = table[field_unit] / t  # field unit -> target unit
    offset = u * np.asarray(cal.offset, dtype=float)  # b in the target's units
    notes, warnings = [f"raw readings in {raw_unit}; the calibrated field in {target_unit}"], []
    if sensor == "mag":
        a = np.asarray(cal.matrix, dtype=float) * (k / u)
        s, dropped_deg = _symmetric(a)
        if dropped_deg > 1e-6:
            notes.append(f"the rotation part of the matrix ({dropped_deg:.3g} deg) was dropped: {target} takes a "
                         "symmetric matrix")
        rows = _ardupilot_mag(s, offset, instance or 1) if target == "ardupilot" else _px4_mag(s, offset, instance or 0)
    else:
        scale = k / (u * np.asarray(cal.scale, dtype=float))
        mis = np.asarray(cal.misalignment, dtype=float)
        se = np.asarray((cal.uncertainty or {}).get("misalignment", np.zeros((3, 3))), dtype=float)
        for i, j in ((1, 0), (2, 0), (2, 1)):
            if mis[i, j] != 0:
                deg = math.degrees(math.atan(mis[i, j]))
                sd = abs(float(se[i, j]))
                line = (f"misalignment {'xyz'[i]}{'xyz'[j]} {deg:.3f} deg dropped ({target} takes diagonal scales; "
                        f"its sd is {math.degrees(sd):.3f} deg)")
                notes.append(line)
                if sd == 0 or abs(mis[i, j]) > SIGMAS_WARN * sd:  # no sd known: always said
                    warnings.append(line)
        rows = _ardupilot_accel(scale, offset, instance or 1) if target == "ardupilot" else \
            _px4_accel(scale, offset, instance or 0)
    _check_limits(target, sensor, rows)
    return _render(target, cal, rows, notes + [f"WARNING: {w}" for w in warnings]), warnings


def _symmetric(a):
    """The symmetric polar factor ``S`` of ``a`` (``a = R S``) and the angle of ``R`` in degrees."""
    w, v = np.linalg.eigh(a.T @ a)
    s = (v * np.sqrt(np.clip(w, 0, None))) @ v.T
    r = a @ np.linalg.inv(s)
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2))))
    return (a if np.allclose(a, a.T, rtol=0, atol=1e-12 * np.abs(a).max()) else s), angle


def _suffix(instance: int, first: int) -> str:
    return "" if instance == first else str(instance)


def _ardupilot_mag(s, b, instance):
    n = _suffix(instance, 1)
    rows = [(f"COMPASS_OFS{n}_{ax}", -b[i]) for i, ax in enumerate("XYZ")]
    rows += [(f"COMPASS_DIA{n}_{ax}", s[i, i]) for i, ax in enumerate("XYZ")]
    rows += [(f"COMPASS_ODI{n}_X", s[0, 1]), (f"COMPASS_ODI{n}_Y", s[0, 2]), (f"COMPASS_ODI{n}_Z", s[1, 2])]
    return rows


def _ardupilot_accel(scale, b, instance):
    n = _suffix(instance, 1)
    return ([(f"INS_ACC{n}OFFS_{ax}", b[i]) for i, ax in enumerate("XYZ")]
            + [(f"INS_ACC{n}SCAL_{ax}", scale[i]) for i, ax in enumerate("XYZ")])


def _px4_mag(s, b, instance):
    p = f"CAL_MAG{instance}_"
    return ([(f"{p}{ax}OFF", b[i]) for i, ax in enumerate("XYZ")]
            + [(f"{p}{ax}SCALE", s[i, i]) for i, ax in enumerate("XYZ")]
            + [(f"{p}XODIAG", s[0, 1]), (f"{p}YODIAG", s[0, 2]), (f"{p}ZODIAG", s[1, 2])])


def _px4_accel(scale, b, instance):
    p = f"CAL_ACC{instance}_"
    return [(f"{p}{ax}OFF", b[i]) for i, ax in enumerate("XYZ")] + [(f"{p}{ax}SCALE", scale[i]) for i, ax in enumerate("XYZ")]


def _check_limits(target, sensor, rows):
    for name, value in rows:
        if target == "ardupilot" and sensor == "mag":
            lo, hi = ARDUPILOT_LIMITS["diagonal"]
            if "_DIA" in name and not lo <= value <= hi:
                raise InputError(f"{name} = {value:.4g} is outside ArduPilot's range {lo:g} to {hi:g}",
                                 hint="the soft iron is too strong for ArduPilot, or --raw-unit is wrong")
            if "_ODI" in name and not abs(value) < ARDUPILOT_LIMITS["off_diagonal"]:
                raise InputError(f"{name} = {value:.4g}: ArduPilot takes off-diagonals below 1 in size",
                                 hint="the soft iron is too strong for ArduPilot, or --raw-unit is wrong")
            if "_OFS" in name and not abs(value) < ARDUPILOT_LIMITS["offset_mG"]:
                raise InputError(f"{name} = {value:.4g} mG is beyond COMPASS_OFFS_MAX (1800 mG by default)",
                                 hint="raise COMPASS_OFFS_MAX on the vehicle, or check --raw-unit")
        if sensor == "accel" and "SCAL" in name and not ACCEL_SANE[0] <= value <= ACCEL_SANE[1]:
            raise InputError(f"{name} = {value:.4g} is far from 1 ({ACCEL_SANE[0]:g} to {ACCEL_SANE[1]:g}): the raw "
                             "readings are not in the unit assumed",
                             hint="say what they were in with --raw-unit (g or m/s2); counts cannot be exported")
        if target == "px4" and "SCALE" in name and not PX4_SCALE[0] <= value <= PX4_SCALE[1]:
            raise InputError(f"{name} = {value:.4g} is outside PX4's scale range {PX4_SCALE[0]:g} to {PX4_SCALE[1]:g}",
                             hint="check --raw-unit and the field the calibration was fitted with")


def _render(target, cal, rows, notes) -> str:
    q = cal.quality or {}
    head = [f"bayescal calibration: {cal.sensor}, model {cal.model}, field {cal.field:g} {cal.field_unit}",
            f"verdict: {q.get('verdict', 'unknown')}", *notes]
    if target == "ardupilot":
        return "\n".join([f"# {h}" for h in head] + [f"{n} {v:.9g}" for n, v in rows]) + "\n"
    lines = ["# Onboard parameters for Vehicle 1", "#", *[f"# {h}" for h in head], "#",
             "# Vehicle-Id Component-Id Name Value Type"]
    return "\n".join(lines + [f"1\t1\t{n}\t{v:.9g}\t9" for n, v in rows]) + "\n"
