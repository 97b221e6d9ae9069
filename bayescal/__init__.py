"""bayescal: calibrate 3-axis MEMS accelerometers and magnetometers from a cloud of raw readings.

``bayescal.fit(readings, sensor=..., model=..., field=...)`` returns a
:class:`~bayescal.calibration.Calibration`; ``bayescal.fit_pair(accel, mag, ...)`` a
:class:`~bayescal.calibration.PairCalibration`. The layers are in ``docs/architecture.md``.
Everything loads on first use, so ``import bayescal`` stays fast.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> (module, attribute); attribute None: the module itself
_PUBLIC = {
    "fit": ("bayescal.fitting.entry", "fit"),
    "fit_pair": ("bayescal.pair.joint", "fit_pair"),
    "fit_many": ("bayescal.fleet.tray", "fit_many"),
    "fit_pooled": ("bayescal.fleet.pool", "fit_pooled"),
    "Calibration": ("bayescal.calibration", "Calibration"),
    "PairCalibration": ("bayescal.calibration", "PairCalibration"),
    "load": ("bayescal.calibration", "load"),
    "read_readings": ("bayescal.readings.formats", "read_readings"),
    "BayescalError": ("bayescal.errors", "BayescalError"),
    "InputError": ("bayescal.errors", "InputError"),
    "NotConverged": ("bayescal.errors", "NotConverged"),
    "simulate": ("bayescal.sim.sensor", None),
}
__all__ = list(_PUBLIC)


def __getattr__(name):
    try:
        module, attr = _PUBLIC[name]
    except KeyError:
        raise AttributeError(f"module 'bayescal' has no attribute {name!r}") from None
    mod = importlib.import_module(module)
    return mod if attr is None else getattr(mod, attr)
