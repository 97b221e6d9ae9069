"""``bayescal.fit``: one sensor's calibration, with offset slopes when the readings come with their temperatures.

:func:`fit` is :func:`bayescal.fitting.sensor.fit` (clean → starts → posterior mode → Laplace → Calibration),
and with ``temperature=T`` (°C, one per reading) :func:`fit_with_temperature`: the point fit, the offset
slopes and their test on the same rows (:mod:`bayescal.fitting.temperature`), their posterior with
``samples=N`` (:mod:`bayescal.fitting.temperature_posterior`), and, when the drift is significant, the
fit again on the readings moved to ``T₀``. The two steps live in two modules that do not import each
other; this one composes them, so the import graph keeps no cycle.
"""

from __future__ import annotations

import numpy as np

from bayescal.errors import InputError
from bayescal.fitting.sensor import fit as fit_sensor
from bayescal.fitting.temperature import MODELS, corrected, solve_slopes
from bayescal.fitting.temperature_posterior import sample_slopes
from bayescal.readings.clean import saturated
from bayescal.readings.formats import celsius
from bayescal.readings.static import pose_means
from bayescal.vocabulary import ESS_DEFAULT, INT16_RAILS

# keyword arguments of fit that only the posterior takes (bayescal.posterior.sample.sample's)
POSTERIOR_KEYS = ("walkers", "robust", "progress", "chain", "dependence", "compare", "ess")


def fit(readings, sensor: str = "accel", model: str | None = None, field: float | None = None, *,
        temperature=None, temperature_model: str = "linear", **options):
    """Calibrate one sensor from raw ``readings`` (n×3); the options are
    :func:`bayescal.fitting.sensor.fit`'s (``samples=N`` samples the posterior).

    ``temperature`` (one value a reading, °C; kelvin when its median is above 200) adds offset slopes
    ``b(T) = b₀ + s (T − T₀)`` (``temperature_model="quadratic"``: also ``+ q (T − T₀)²``) and a test of
    whether they are real: :func:`fit_with_temperature`. The calibration's ``temperature`` holds them.
    """
    if temperature is None:
        if temperature_model != "linear":
            raise ValueError("temperature_model needs temperature= (the readings' temperatures, °C)")
        return fit_sensor(readings, sensor, model, field, **options)
    return fit_with_temperature(readings, temperature, temperature_model, sensor=sensor, model=model, field=field,
                                **options)


def fit_with_temperature(readings, temperature, temperature_model: str = "linear", rails=INT16_RAILS, **fit_options):
    """:func:`bayescal.fitting.sensor.fit` with offset slopes (docs/temperature.md).

    1. The point fit without slopes.
    2. The slopes (:func:`bayescal.fitting.temperature.solve_slopes`) on the same rows: the rows not at the
       ``rails``, or a timed accelerometer's static pose means, each with its mean temperature.
    3. With ``samples=N`` and slopes the range determines, their posterior
       (:func:`bayescal.fitting.temperature_posterior.sample_slopes`); it then decides ``significant``,
       unless its chain did not mix.
    4. When they are significant, the fit again on the readings moved to ``T₀`` (``applied: true``), else the
       plain fit; with ``samples=N`` this fit samples the calibration's posterior as :func:`fit` does.

    ``cal.temperature`` holds the section of the calibration file.
    """
    if temperature_model not in MODELS:
        raise InputError(f"unknown temperature model {temperature_model!r}", hint=f"choose one of {', '.join(MODELS)}")
    r = np.asarray(readings, dtype=float)
    temp = celsius(np.asarray(temperature, dtype=float).reshape(-1), {})
    if r.ndim != 2 or len(temp) != len(r):
        raise InputError(f"{len(temp)} temperatures for {len(r)} readings: give one temperature a reading",
                         path=fit_options.get("source"), hint="pass the temperature column of the same rows")
    if not np.any(np.isfinite(temp)):
        raise InputError("the temperature column has no finite value", path=fit_options.get("source"),
                         hint="check the column, or fit without it (--no-temperature)")
    samples = fit_options.pop("samples", None)
    posterior = {k: fit_options.pop(k) for k in POSTERIOR_KEYS if k in fit_options}
    if posterior and not samples:
        raise TypeError(f"unexpected options without samples=: {', '.join(posterior)}")
    cal = fit_sensor(r, rails=rails, **fit_options)
    keep = ~saturated(r, rails) if rails else np.ones(len(r), bool)
    rows, temps = r[keep], temp[keep]
    intervals = (cal.static or {}).get("intervals")
    if intervals:  # poses in the file's rows: their means, and the mean temperature of each
        rows = pose_means(r, intervals)
        temps = np.array([np.nanmean(temp[a:b]) for a, b in intervals])
    section, slope_fit = solve_slopes(rows, temps, cal, temperature_model)
    if samples:
        if slope_fit is None or section["undetermined"] or not cal.converged:
            why = "the point fit did not converge" if not cal.converged else "the slopes are undetermined"
            section["posterior"] = {"sampled": False, "reason": why}
        else:
            post, _ = sample_slopes(slope_fit, samples, walkers=posterior.get("walkers"),
                                    seed=fit_options.get("seed", 0), progress=posterior.get("progress"),
                                    ess=posterior.get("ess", ESS_DEFAULT))
            section["posterior"] = post
            if post["test"]["used"]:  # a chain that did not mix decides nothing (temperature_posterior)
                section["significant"] = post["test"]["significant"]
                section["decided_by"] = "posterior"
    if section["significant"] and not section["undetermined"]:
        moved = corrected(r, np.where(np.isfinite(temp), temp, section["reference_c"]), section)
        cal = fit_sensor(moved, rails=rails, samples=samples, **posterior, **fit_options)
        section["applied"] = True
    elif samples:  # the same point fit, now with the calibration's posterior
        cal = fit_sensor(r, rails=rails, samples=samples, **posterior, **fit_options)
    cal.temperature = section
    return cal
