"""The result you apply: :class:`Calibration`, and its versioned JSON file.

Estimating a calibration (:func:`bayescal.fit`) and the calibration you apply
are different objects; this module holds the second. The file format is
``{"format": "bayescal.calibration", "version": 1, ...}``; :meth:`Calibration.load`
checks the format, the version, every shape and that every number is finite.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field as dc_field
from pathlib import Path

import numpy as np

from bayescal import __version__, model as _model, report
from bayescal.errors import InputError
from bayescal.files import write_atomic
from bayescal.vocabulary import FIELD_UNITS

FORMAT = "bayescal.calibration"
VERSION = 1
SHAPES = {"offset": (3,), "scale": (3,), "misalignment": (3, 3), "matrix": (3, 3)}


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

    def heading(self, accel, mag, declination_deg: float | None = None) -> np.ndarray:
        """Tilt-compensated heading (degrees, [0, 360)) of raw paired readings, for a calibration from
        ``fit --sensor both`` (:func:`bayescal.pair.joint.fit_pair`): true north when a declination is known
        (given, or from the fit's location), magnetic otherwise. See :mod:`bayescal.pair.joint`."""

        from bayescal.pair.joint import heading_of_calibration  # the pair layer builds on this module

        return heading_of_calibration(self, accel, mag, declination_deg)

    # -- file ----------------------------------------------------------------
    def to_json(self) -> dict:
        """The calibration file's content as a dict (plain lists and floats)."""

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
        _check_consistent(values, where)
        uncertainty = _section(data, "uncertainty", where)
        unc = {}
        for key, shape in SHAPES.items():
            if key in uncertainty:
                unc[key] = _array(uncertainty, key, shape, where, prefix="uncertainty.", allow_inf=True)
        fld = data.get("field", {})
        magnitude = fld.get("magnitude") if isinstance(fld, dict) else None
        if (isinstance(magnitude, bool) or not isinstance(magnitude, (int, float)) or not math.isfinite(magnitude)
                or magnitude <= 0):
            raise InputError("field.magnitude must be a positive number", path=where, hint=_DAMAGED)
        gauge = data.get("model")
        if gauge not in _model.GAUGES:
            raise InputError(f"unknown model {gauge!r}", path=where, hint=f"expected one of {', '.join(_model.GAUGES)}")
        sensor = data.get("sensor", "")
        if sensor not in ("accel", "mag", ""):
            raise InputError(f"unknown sensor {sensor!r}", path=where, hint="expected accel or mag; " + _DAMAGED)
        fit = _section(data, "fit", where)
        known = {"format", "version", "bayescal_version", "sensor", "model", "field", "uncertainty", "quality", "fit", *SHAPES}
        p = _model.n_params(gauge)
        theta = _optional_array(fit, "theta", (p,), where)
        cov = _optional_array(fit, "covariance", (p, p), where)
        undetermined = fit.get("undetermined", [])
        if not isinstance(undetermined, list) or not all(isinstance(u, str) for u in undetermined):
            raise InputError("fit.undetermined must be a list of parameter names", path=where, hint=_DAMAGED)
        return cls(
            sensor=sensor,
            model=gauge,
            field=float(magnitude),
            field_unit=str(fld.get("unit", "")),
            uncertainty=unc,
            quality=_section(data, "quality", where),
            converged=bool(fit.get("converged", True)),
            steps=_count(fit, "steps", where),
            n=_count(fit, "n", where),
            sigma=_optional_float(fit, "sigma", where),
            undetermined=list(undetermined),
            theta=theta,
            cov=cov,
            extra={k: v for k, v in data.items() if k not in known},
            **values,
        )

    def save(self, path) -> Path:
        """Write the calibration file atomically (temporary file, then rename)."""
        data = self.to_json()
        _check_finite(data, path)
        try:
            text = json.dumps(data, indent=2, allow_nan=False) + "\n"  # NaN/inf never reach the file
        except ValueError:
            raise InputError("refusing to write a calibration holding a NaN or infinite value", path=path,
                             hint="this is a bug: rerun with --debug and report it") from None
        return write_atomic(path, text)

    @classmethod
    def load(cls, path) -> "Calibration":
        path = Path(path)
        hint = "pass a file written by 'bayescal fit --out'"
        try:
            if path.stat().st_size > MAX_FILE_BYTES:
                raise InputError(f"too large for a calibration file ({path.stat().st_size:,} bytes)", path=path, hint=hint)
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise InputError("no such file", path=path, hint="check the path of the calibration file") from None
        except IsADirectoryError:
            raise InputError("is a folder, not a calibration file", path=path, hint=hint) from None
        except PermissionError:
            raise InputError("cannot read the file (permission denied)", path=path, hint="check its permissions") from None
        except UnicodeDecodeError:
            raise InputError("not a calibration file (not UTF-8 text)", path=path, hint=hint) from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError(f"not valid JSON ({e.msg})", path=path, line=e.lineno, hint=hint) from None
        except RecursionError:
            raise InputError("not valid JSON (nested too deeply)", path=path, hint=hint) from None
        return cls.from_json(data, path=path)

    # -- report --------------------------------------------------------------
    def summary(self) -> str:
        """A plain-text report: every parameter with its standard error, residuals, verdict."""
        return report.summary(self)

    def __repr__(self) -> str:  # keep notebooks readable
        return (f"Calibration(sensor={self.sensor!r}, model={self.model!r}, field={self.field:g}, "
                f"offset={np.round(self.offset, 4).tolist()}, scale={np.round(self.scale, 4).tolist()}, "
                f"residual={self.quality.get('residual_percent', float('nan')):.3g}%, converged={self.converged})")


def _array(data, key, shape, where, prefix="", allow_inf=False):
    if key not in data:
        raise InputError(f"missing {prefix}{key}", path=where, hint="the file is not a complete calibration")
    value = _none_to_inf(data[key]) if allow_inf else data[key]
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{prefix}{key} is not numeric", path=where, hint=_DAMAGED) from None
    if a.shape != shape:
        raise InputError(f"{prefix}{key} has shape {a.shape}, expected {shape}", path=where, hint=_DAMAGED)
    if not (np.all(np.isfinite(a)) or (allow_inf and not np.any(np.isnan(a)))):
        raise InputError(f"{prefix}{key} holds a NaN or infinite value", path=where, hint=_DAMAGED)
    return a


def _none_to_inf(v):
    """An undetermined standard error is written as null; read it back as inf."""
    if isinstance(v, list):
        return [_none_to_inf(x) for x in v]
    return math.inf if v is None else v


_DAMAGED = "the file is damaged or not from bayescal: refit with 'bayescal fit --out'"
MAX_FILE_BYTES = 64 << 20


def _section(data: dict, key: str, where) -> dict:
    value = data.get(key, {})
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise InputError(f"{key} must be an object, not {type(value).__name__}", path=where, hint=_DAMAGED)
    return dict(value)


def _count(fit: dict, key: str, where) -> int:
    v = fit.get(key, 0)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or v != int(v):
        raise InputError(f"fit.{key} must be a whole number, not {v!r}", path=where, hint=_DAMAGED)
    return int(v)


def _optional_float(fit: dict, key: str, where) -> float:
    v = fit.get(key)
    if v is None:
        return float("nan")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(f"fit.{key} must be a number, not {v!r}", path=where, hint=_DAMAGED)
    return float(v)


def _optional_array(fit: dict, key: str, shape, where):
    if fit.get(key) is None:
        return None
    try:
        a = np.asarray(_none_to_inf(fit[key]), dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"fit.{key} is not numeric", path=where, hint=_DAMAGED) from None
    if a.shape != shape:
        raise InputError(f"fit.{key} has shape {a.shape}, expected {shape}", path=where, hint=_DAMAGED)
    return a


def _check_consistent(values: dict, where) -> None:
    """``matrix`` is what ``apply`` uses: it must be invertible and agree with ``misalignment · diag(1/scale)``."""
    a, k, m = values["matrix"], values["scale"], values["misalignment"]
    if np.any(k == 0) or not np.allclose(a * k[None, :], m, rtol=1e-6, atol=1e-9 * max(np.abs(m).max(), 1.0)):
        raise InputError("matrix does not agree with scale and misalignment (A = M · diag(1/k))", path=where, hint=_DAMAGED)
    sv = np.linalg.svd(a, compute_uv=False)
    if not sv[-1] > 1e-12 * sv[0]:
        raise InputError("matrix is singular", path=where, hint=_DAMAGED)


def _check_finite(data: dict, path) -> None:
    for key in SHAPES:
        if not np.all(np.isfinite(np.asarray(data[key], dtype=float))):
            raise InputError(f"refusing to write a calibration whose {key} is not finite", path=path,
                             hint="the fit failed: record more orientations and refit")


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
