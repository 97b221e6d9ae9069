"""``fit_imu``: an accelerometer and a gyroscope from one timed, hand-turned session with pauses.

1. The accelerometer is calibrated on its static poses (:func:`bayescal.fit` with ``static="time"``).
2. The gyro bias comes from every static row, with its drift test (:mod:`bayescal.gyro.motions`).
3. The gyro scale and misalignment come from the rotations between consecutive poses, matched to
   the gravity the calibrated accelerometer measures (:mod:`bayescal.gyro.fit`).

Host time stamps taken per read of a serial port (``t_host`` of ``bayescal record``) come in bursts: a
line every microsecond, then a gap. When the median step is under half the mean one, the rows are taken
as evenly spaced at the mean interval (a sensor streams at a steady rate), and ``quality.time`` says so.

The raw rates' unit is ``deg/s`` or ``rad/s``. Without ``unit``, it is guessed from the motions: a
99th percentile of the absolute rate above 20 means °/s, since a hand does not turn a board at
20 rad/s.
"""

from __future__ import annotations

import numpy as np

from bayescal.calibration import GyroCalibration, ImuCalibration
from bayescal.errors import InputError
from bayescal.fitting.entry import fit_with_temperature
from bayescal.fitting.sensor import fit
from bayescal.fitting.temperature import corrected
from bayescal.gyro import fit as _fit
from bayescal.gyro.motions import bias_and_drift, motions_between
from bayescal.gyro.posterior import sample_gyro
from bayescal.gyro.temperature import bias_slopes
from bayescal.posterior.summary import save_chain
from bayescal.readings.formats import celsius
from bayescal.readings.static import bursty
from bayescal.vocabulary import INT16_RAILS

UNITS = tuple(_fit.UNIT_RAD)


def guess_unit(gyro, intervals) -> str:
    moving = np.ones(len(gyro), bool)
    for a, b in intervals:
        moving[a:b] = False
    r = np.abs(np.asarray(gyro, dtype=float)[moving])
    return "deg/s" if r.size and np.percentile(r, 99) > 20 else "rad/s"


def fit_imu(accel, gyro, t, *, unit: str | None = None, accel_model: str | None = None, source=None, lines=None,
            rails=INT16_RAILS, seed: int = 0, samples: int | None = None, walkers: int | None = None,
            chain=None, temperature=None, temperature_model: str = "linear") -> ImuCalibration:
    """Calibrate both sensors of a timed session (see the module docstring); ``t`` in seconds.

    ``samples=N`` also samples the gyroscope's posterior (:mod:`bayescal.gyro.posterior`) into
    ``cal.gyro.posterior``; ``chain`` saves its draws as netCDF.

    ``temperature`` (°C, one a row; kelvin when its median is above 200) adds offset slopes: the
    accelerometer's from its static poses (:func:`bayescal.fitting.entry.fit_with_temperature`), the gyro
    bias's from its static intervals (:mod:`bayescal.gyro.temperature`). Where they are significant, the
    rows are moved to ``T₀`` before the gyro bias and the rotations are fitted, and ``cal.accel.temperature``
    / ``cal.gyro.temperature`` say so (``applied``)."""
    if t is None:
        raise InputError("the gyroscope needs a time column (t, time, t_host, TimeUS ...)", path=source,
                         hint="log a timestamp with every reading")
    if unit is not None and unit not in UNITS:
        raise InputError(f"unknown gyro unit {unit!r}", hint=f"choose one of {', '.join(UNITS)}")
    accel = np.asarray(accel, dtype=float)
    gyro = np.asarray(gyro, dtype=float)
    t = np.asarray(t, dtype=float)
    if not np.all(np.isfinite(gyro)):
        i = int(np.flatnonzero(~np.all(np.isfinite(gyro), axis=1))[0])
        raise InputError("a gyro reading is not a number", path=source,
                         line=int(lines[i]) if lines is not None else None, hint="fix or drop that row")
    timing = "the file's time stamps"
    mean = (t[-1] - t[0]) / max(len(t) - 1, 1)
    if len(t) > 2 and t[-1] > t[0] and bursty(float(np.median(np.diff(t))), mean):
        t = t[0] + np.arange(len(t)) * mean
        timing = f"host time stamps in bursts: rows taken as evenly spaced, {mean * 1e3:.4g} ms apart"
    options = dict(sensor="accel", model=accel_model, t=t, static="time", source=source, lines=lines, rails=rails,
                   seed=seed)
    temp, section = None, None
    if temperature is None:
        cal_a = fit(accel, **options)
    else:
        temp = celsius(np.asarray(temperature, dtype=float).reshape(-1), {})
        cal_a = fit_with_temperature(accel, temp, temperature_model, **options)
        temp = np.where(np.isfinite(temp), temp, cal_a.temperature["reference_c"])
        if cal_a.temperature["applied"]:  # the gravity of each pose at T0, as the accelerometer was fitted
            accel = corrected(accel, temp, cal_a.temperature)
    intervals = [tuple(iv) for iv in cal_a.static["intervals"]]
    unit = unit or guess_unit(gyro, intervals)
    if temp is not None:
        section = bias_slopes(gyro, temp, intervals, temperature_model)
        if section["significant"] and not section["undetermined"]:
            gyro = corrected(gyro, temp, section)
            section["applied"] = True
    bias = bias_and_drift(gyro, intervals)
    mo = motions_between(t, accel, gyro, intervals, lines=lines, source=source)
    g0, g1 = cal_a.apply(mo.before), cal_a.apply(mo.after)
    rot = _fit.fit_rotations(mo.rates, mo.dt, bias["offset"], _fit.UNIT_RAD[unit], g0, g1)
    theta = rot["theta"]
    kept = rot["kept"]
    cov = rot["cov"] = _fit.with_accel_uncertainty(rot, cal_a, mo.before[kept], mo.after[kept])
    m, a = _fit.matrix_of(theta)
    unc = _fit.derived_uncertainty(theta, cov)
    unc["offset"] = bias["offset_sd"]
    undetermined = _fit.undetermined(rot["turn_deg"])
    first = intervals[0]
    quality = {
        "gravity_miss_deg": rot["miss_deg"], "poses": len(intervals), "motions": int(kept.sum()),
        "left_out": [{**o, "rows": [int(v) for v in mo.rows[o["motion"]]]} for o in rot["left_out"]],
        "initial_still_s": float(t[first[1] - 1] - t[first[0]]), "bias": {k: v for k, v in bias.items()
                                                                          if k in ("intervals", "drift")},
        "noise_sd": bias["noise_sd"], "sigma_rad": rot["sigma"], "turn_deg": rot["turn_deg"],
        "prior_share": rot["prior_share"], "held_by_prior": rot["held"],
        "time": timing,
        "integration": "midpoint rate on each step, exact exponential of its rotation vector, at the data's time stamps",
    }
    cal_g = GyroCalibration(unit=unit, offset=bias["offset"], scale=theta[:3].copy(), misalignment=m, matrix=a,
                            uncertainty=unc, quality=quality, converged=rot["converged"], steps=rot["steps"],
                            undetermined=undetermined, theta=theta, cov=cov, temperature=section)
    if samples:
        cal_g.posterior, idata = sample_gyro(rot["args"], theta, cov, samples, walkers=walkers, seed=seed)
        if chain:
            save_chain(idata, chain)
    return ImuCalibration(accel=cal_a, gyro=cal_g)
