"""The result you apply: :class:`Calibration`, and its versioned JSON file.

Estimating a calibration (:func:`bayescal.fit`) and the calibration you apply
are different objects; this module holds the second. The file format is
``{"format": "bayescal.calibration", "version": 1, ...}``; :meth:`Calibration.load`
checks the format, the version, every shape and that every number is finite.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field as dc_field
from pathlib import Path

import numpy as np

from . import model as _model
from .errors import InputError

FORMAT = "bayescal.calibration"
VERSION = 1
SHAPES = {"offset": (3,), "scale": (3,), "misalignment": (3, 3), "matrix": (3, 3)}
FIELD_UNITS = {"accel": "g", "mag": "normalised"}


@dataclass
class Calibration:
    """``c = A (r − b)`` with ``A = M · diag(1/k)``, and how well the data pinned it down."""

    sensor: str
    model: str
    field: float
    offset: np.ndarray
    scale: np.ndarray
    misalignment: np.ndarray
    matrix: np.ndarray
    uncertainty: dict
    quality: dict = dc_field(default_factory=dict)
    converged: bool = True
    steps: int = 0
    sigma: float = float("nan")
    n: int = 0
    undetermined: list = dc_field(default_factory=list)
    theta: np.ndarray | None = None
    cov: np.ndarray | None = None
    field_unit: str = ""
    extra: dict = dc_field(default_factory=dict)

    # -- use -----------------------------------------------------------------
    def apply(self, readings) -> np.ndarray:
        """Calibrated readings ``A (r − b)`` for an (n, 3) array (or one 3-vector)."""
        r = np.asarray(readings, dtype=float)
        return _model.apply(r, self.offset, self.matrix)

    @property
    def determined(self) -> bool:
        return not self.undetermined

    # -- file ----------------------------------------------------------------
    def to_json(self) -> dict:
        """The calibration file's content as a dict (plain lists and floats)."""
        from . import __version__

        out = {
            "format": FORMAT,
            "version": VERSION,
            "bayescal_version": __version__,
            "sensor": self.sensor,
            "model": self.model,
            "field": {"magnitude": float(self.field), "unit": self.field_unit or FIELD_UNITS.get(self.sensor, "")},
            "offset": _lst(self.offset),
            "scale": _lst(self.scale),
            "misalignment": _lst(self.misalignment),
            "matrix": _lst(self.matrix),
            "uncertainty": {k: _lst(self.uncertainty[k]) for k in SHAPES if k in self.uncertainty},
            "quality": _plain(self.quality),
            "fit": {
                "converged": bool(self.converged),
                "steps": int(self.steps),
                "n": int(self.n),
                "sigma": _num(self.sigma),
                "undetermined": list(self.undetermined),
                "parameters": _model.PARAM_NAMES[self.model],
                "theta": None if self.theta is None else _lst(self.theta),
                "covariance": None if self.cov is None else _lst(self.cov),
            },
        }
        for k, v in self.extra.items():
            if not k.startswith("_"):  # "_..." keys are in-memory only (report lines, arviz objects)
                out[k] = _plain(v)
        return out

    @classmethod
    def from_json(cls, data: dict, path=None) -> "Calibration":
        """Load from a dict as written by :meth:`to_json`, checking format, version and shapes."""
        where = path if path is not None else "<calibration>"
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise InputError("not a bayescal calibration file (no \"format\": \"bayescal.calibration\")", path=where,
                             hint="pass a file written by 'bayescal fit --out'")
        if data.get("version") != VERSION:
            raise InputError(f"calibration format version {data.get('version')!r} is not supported (this bayescal reads version {VERSION})",
                             path=where, hint="refit with this version of bayescal")
        values = {}
        for key, shape in SHAPES.items():
            values[key] = _array(data, key, shape, where)
        unc = {}
        for key, shape in SHAPES.items():
            if key in data.get("uncertainty", {}):
                unc[key] = _array(data["uncertainty"], key, shape, where, prefix="uncertainty.", allow_inf=True)
        fld = data.get("field", {})
        magnitude = fld.get("magnitude") if isinstance(fld, dict) else None
        if not isinstance(magnitude, (int, float)) or not math.isfinite(magnitude) or magnitude <= 0:
            raise InputError("field.magnitude must be a positive number", path=where)
        gauge = data.get("model")
        if gauge not in _model.GAUGES:
            raise InputError(f"unknown model {gauge!r}", path=where, hint=f"expected one of {', '.join(_model.GAUGES)}")
        fit = data.get("fit", {}) or {}
        known = {"format", "version", "bayescal_version", "sensor", "model", "field", "uncertainty", "quality", "fit", *SHAPES}
        theta = fit.get("theta")
        cov = fit.get("covariance")
        return cls(
            sensor=str(data.get("sensor", "")),
            model=gauge,
            field=float(magnitude),
            field_unit=str(fld.get("unit", "")),
            uncertainty=unc,
            quality=dict(data.get("quality", {})),
            converged=bool(fit.get("converged", True)),
            steps=int(fit.get("steps", 0)),
            n=int(fit.get("n", 0)),
            sigma=float(fit["sigma"]) if fit.get("sigma") is not None else float("nan"),
            undetermined=list(fit.get("undetermined", [])),
            theta=None if theta is None else np.asarray(theta, dtype=float),
            cov=None if cov is None else np.asarray(cov, dtype=float),
            extra={k: v for k, v in data.items() if k not in known},
            **values,
        )

    def save(self, path) -> Path:
        """Write the calibration file atomically (temporary file, then rename)."""
        data = self.to_json()
        _check_finite(data, path)
        return write_atomic(path, json.dumps(data, indent=2) + "\n")

    @classmethod
    def load(cls, path) -> "Calibration":
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise InputError("not a calibration file (not UTF-8 text)", path=path) from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError(f"not valid JSON ({e.msg})", path=path, line=e.lineno,
                             hint="pass a file written by 'bayescal fit --out'") from None
        return cls.from_json(data, path=path)

    # -- report --------------------------------------------------------------
    def summary(self) -> str:
        """A plain-text report: every parameter with its standard error, residuals, verdict."""
        from .report import summary

        return summary(self)

    def __repr__(self) -> str:  # keep notebooks readable
        return (f"Calibration(sensor={self.sensor!r}, model={self.model!r}, field={self.field:g}, "
                f"offset={np.round(self.offset, 4).tolist()}, scale={np.round(self.scale, 4).tolist()}, "
                f"residual={self.quality.get('residual_percent', float('nan')):.3g}%, converged={self.converged})")


def write_atomic(path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError("the output folder does not exist", path=path, hint="create it or choose another --out")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    except PermissionError:
        raise InputError("cannot write here (permission denied)", path=path, hint="choose a writable folder") from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


def _array(data, key, shape, where, prefix="", allow_inf=False):
    if key not in data:
        raise InputError(f"missing {prefix}{key}", path=where, hint="the file is not a complete calibration")
    value = _none_to_inf(data[key]) if allow_inf else data[key]
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{prefix}{key} is not numeric", path=where) from None
    if a.shape != shape:
        raise InputError(f"{prefix}{key} has shape {a.shape}, expected {shape}", path=where)
    if not (np.all(np.isfinite(a)) or (allow_inf and not np.any(np.isnan(a)))):
        raise InputError(f"{prefix}{key} holds a NaN or infinite value", path=where)
    return a


def _none_to_inf(v):
    """An undetermined standard error is written as null; read it back as inf."""
    if isinstance(v, list):
        return [_none_to_inf(x) for x in v]
    return math.inf if v is None else v


def _check_finite(data: dict, path) -> None:
    for key in SHAPES:
        if not np.all(np.isfinite(np.asarray(data[key], dtype=float))):
            raise InputError(f"refusing to write a calibration whose {key} is not finite", path=path)


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _lst(a):
    a = np.asarray(a, dtype=float)
    return [_lst(row) for row in a] if a.ndim > 1 else [_num(v) for v in np.atleast_1d(a)]


def _plain(v):
    """JSON-safe copy: numpy arrays to lists, non-finite floats to None."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return _lst(v) if v.dtype.kind in "fiu" else v.tolist()
    if isinstance(v, (np.floating, float)):
        return _num(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v
