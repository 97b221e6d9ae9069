"""An accelerometer and a magnetometer together, with offsets that follow the board's temperature
(``fit --sensor both`` or ``all`` on a file with a temperature column; docs/temperature.md).

1. **Each sensor's slopes.** Each sensor alone gets its offset slopes and their test, exactly as
   ``fit --sensor accel`` / ``mag`` would (:func:`bayescal.fitting.entry.fit_with_temperature`: the
   accelerometer's from its static poses when the file has a time column).
2. **The pair fit at T₀.** The readings of each sensor whose drift is significant are moved to ``T₀``
   (:func:`bayescal.fitting.temperature.corrected`), and the pair is fitted on them
   (:func:`bayescal.pair.joint.fit_pair`): the offsets are those at ``T₀``, the alignment and the dip
   are those of the corrected readings.
3. **The file.** Each sensor's section of the pair file holds its ``temperature`` section, ``applied``
   where its readings were moved; ``apply`` and ``heading`` then use the file's temperature column.

The slopes have Laplace errors and the likelihood-ratio test here; ``--samples`` samples the joint
posterior of the pair at ``T₀`` (:mod:`bayescal.pair.posterior`), not the slopes.
"""

from __future__ import annotations

import numpy as np

from bayescal.fitting.entry import fit_with_temperature
from bayescal.fitting.temperature import corrected
from bayescal.pair.joint import fit_pair
from bayescal.readings.formats import celsius
from bayescal.vocabulary import INT16_RAILS


def fit_pair_with_temperature(accel, mag, temperature, t=None, *, temperature_model: str = "linear",
                              static: str = "auto", accel_model: str | None = None, mag_model: str | None = None,
                              location: dict | None = None, source=None, rails=None, lines=None, **pair_options):
    """:func:`bayescal.pair.joint.fit_pair` with each sensor's offset slopes (see the module docstring);
    ``temperature`` in °C (kelvin when its median is above 200), one a row. ``rails`` as for ``fit_pair``."""
    accel = np.asarray(accel, dtype=float)
    mag = np.asarray(mag, dtype=float)
    temp = celsius(np.asarray(temperature, dtype=float).reshape(-1), {})
    rails = {"accel": INT16_RAILS, "mag": INT16_RAILS} if rails is None else rails
    common = dict(t=t, source=source, lines=lines, location=location)
    sections, rows = {}, {"accel": accel, "mag": mag}
    for name, model in (("accel", accel_model), ("mag", mag_model)):
        single = fit_with_temperature(rows[name], temp, temperature_model, sensor=name, model=model,
                                      rails=rails.get(name), static=static if name == "accel" else "auto", **common)
        section = single.temperature
        if section["applied"]:
            filled = np.where(np.isfinite(temp), temp, section["reference_c"])
            rows[name] = corrected(rows[name], filled, section)
        sections[name] = section
    cal = fit_pair(rows["accel"], rows["mag"], t, static=static, accel_model=accel_model, mag_model=mag_model,
                   location=location, source=source, rails=rails, lines=lines, **pair_options)
    cal.accel.temperature, cal.mag.temperature = sections["accel"], sections["mag"]
    return cal
