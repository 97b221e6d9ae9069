"""bayescal: calibrate 3-axis MEMS accelerometers and magnetometers from a cloud of raw readings.

``bayescal.fit(readings, sensor=..., model=..., field=...)`` returns a
:class:`~bayescal.calibration.Calibration`. Heavy modules load on first use.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["fit", "fit_many", "Calibration", "simulate", "read_readings", "BayescalError", "InputError", "NotConverged"]


def __getattr__(name):  # lazy: `import bayescal` stays fast
    if name == "fit":
        from .fitting import fit

        return fit
    if name == "fit_many":
        from .fleet import fit_many

        return fit_many
    if name == "Calibration":
        from .calibration import Calibration

        return Calibration
    if name == "read_readings":
        from .io import read_readings

        return read_readings
    if name in ("BayescalError", "InputError", "NotConverged"):
        from . import errors

        return getattr(errors, name)
    if name == "simulate":
        import importlib

        return importlib.import_module(".simulate", __name__)
    raise AttributeError(f"module 'bayescal' has no attribute {name!r}")
