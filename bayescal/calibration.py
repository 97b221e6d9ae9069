"""The results you apply: :class:`Calibration` (one sensor) and :class:`PairCalibration` (an
accelerometer and a magnetometer together), and their versioned JSON file.

Estimating a calibration (:func:`bayescal.fit`, :func:`bayescal.fit_pair`) and the calibration
you apply are different objects; this module holds the second. :func:`load` reads any
calibration file; what a loaded object holds, and how it applies, reports and compares, is what
the fitted one did for everything the file holds. The posterior's draws (``draws``, an ArviZ
``DataTree``) and the rows a pair was fitted to stay in memory: never written, never compared.

**The file, version 2.** ``{"format": "bayescal.calibration", "version": 2, "kind": ...}``:

- ``kind = "sensor"``: ``sensor``, ``model``, ``field``, ``offset``, ``scale``, ``misalignment``,
  ``matrix``, ``uncertainty``, ``quality``, ``fit`` at the top level, as version 1 had them, and
  the optional sections ``objective``, ``posterior``, ``significance``, ``reference`` (location
  and World Magnetic Model values), ``static`` (the static poses averaged) and ``temperature``
  (offset slopes: :mod:`bayescal.fitting.temperature`);
- ``kind = "pair"``: ``accel`` and ``mag`` (each a sensor section: the keys above without
  ``format``/``version``/``kind``), ``alignment``, ``reference``, ``static`` and the joint
  ``posterior``;
- ``kind = "imu"``: ``accel`` (a sensor section) and ``gyro``: ``unit`` (of the raw rates, e.g.
  ``deg/s``), ``offset`` (in that unit), ``scale``, ``misalignment`` (unit diagonal, full),
  ``matrix`` (``M diag(1/k)``), ``uncertainty`` with the same shapes, ``quality`` and ``fit``
  (:mod:`bayescal.gyro`). A calibrated rate is ``matrix · (r − offset)``, in the raw unit.

Version 1 files (bayescal 0.1.0) load as well: a version 1 pair file was the magnetometer's
calibration at the top level with ``"sensors": "both"`` and the accelerometer under ``accel``.
A later version is refused with a message naming it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path
from typing import Any

import numpy as np

from bayescal import __version__
from bayescal import model as _model
from bayescal.draws import LazyDraws
from bayescal.errors import InputError
from bayescal.files import write_atomic
from bayescal.pair.align import Alignment
from bayescal.pair.align import heading as _tilt_heading
from bayescal.vocabulary import FIELD_UNITS, PAIR, SENSORS

FORMAT = "bayescal.calibration"
VERSION = 2
READS = (1, 2)
KINDS = ("sensor", "pair", "imu")
SHAPES = {"offset": (3,), "scale": (3,), "misalignment": (3, 3), "matrix": (3, 3)}
SECTIONS = ("objective", "posterior", "significance", "reference", "static", "temperature")  # optional sections
_CORE = ("sensor", "model", "field", "uncertainty", "quality", "fit", *SHAPES)


@dataclass(eq=False)
class Calibration:
    """``c = A (r − b)`` with ``A = M · diag(1/k)``, and how well the data pinned it down.

    ``objective``: which residual, estimate and priors made it; ``posterior`` and
    ``significance``: the posterior's summary (``fit(..., samples=N)``); ``reference``: the
    location and the World Magnetic Model's values (a fit given a location); ``static``: the
    static poses averaged into an accelerometer's readings; ``draws``: the posterior draws
    (an ArviZ ``DataTree``, memory only). Two calibrations are equal when their files would be.
    """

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
    objective: dict | None = None
    posterior: dict | None = None
    significance: dict | None = None
    reference: dict | None = None
    static: dict | None = None
    temperature: dict | None = None
    draws: Any = LazyDraws()  # the ArviZ DataTree, built from the arrays when first read (bayescal.draws)

    kind = "sensor"

    # -- use -----------------------------------------------------------------
    def apply(self, readings, temperature=None) -> np.ndarray:
        """Calibrated readings ``A (r − b)`` for an (n, 3) array (or one 3-vector); with offset slopes
        (``temperature.applied``), ``A (r − b₀ − s (T − T₀))`` at the rows' ``temperature`` (°C; without
        it, at the reference temperature)."""
        r = np.asarray(readings, dtype=float)
        t = self.temperature
        if temperature is not None and t and t.get("applied"):
            r = _model.at_reference_temperature(np.atleast_2d(r), np.atleast_1d(temperature), t).reshape(r.shape)
        return _model.apply(r, self.offset, self.matrix)

    @property
    def determined(self) -> bool:
        return not self.undetermined

    def heading(self, accel, mag, declination_deg: float | None = None, temperature=None) -> np.ndarray:
        """A heading needs both sensors: only a :class:`PairCalibration` (``fit --sensor both``) gives one."""
        raise InputError(
            f"this is a {self.sensor or 'single-sensor'} calibration, not one of an accelerometer and magnetometer together",
            hint="fit paired readings with 'bayescal fit FILE --sensor both'")

    # -- file ----------------------------------------------------------------
    def to_json(self) -> dict:
        """The calibration file's content as a dict (plain lists and floats)."""
        return {"format": FORMAT, "version": VERSION, "kind": self.kind, "bayescal_version": __version__,
                **self.section()}

    def section(self) -> dict:
        """This sensor's keys of the file (a pair file holds two of them, under ``accel`` and ``mag``)."""
        out = {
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
        for key in SECTIONS:
            if getattr(self, key) is not None:
                out[key] = _plain(getattr(self, key))
        return out

    @classmethod
    def from_json(cls, data: dict, path=None) -> "Calibration":
        """A sensor calibration from a file's content (any version :data:`READS`); a pair file gives its
        magnetometer only when asked through :func:`load`, so here it is refused."""
        where = path if path is not None else "<calibration>"
        _, kind = _check_header(data, where)
        if kind != "sensor":
            raise InputError("this is a pair calibration (accelerometer and magnetometer)", path=where,
                             hint="load it with bayescal.load() or PairCalibration.load()")
        return cls.from_section(data, where)

    @classmethod
    def from_section(cls, data: dict, where="<calibration>") -> "Calibration":
        """One sensor's keys (:meth:`section`), checked: shapes, finiteness, consistency."""
        if not isinstance(data, dict):
            raise InputError("a sensor section must be an object", path=where, hint=_DAMAGED)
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
        if sensor not in (*SENSORS, ""):
            raise InputError(f"unknown sensor {sensor!r}", path=where, hint="expected accel or mag; " + _DAMAGED)
        fit = _section(data, "fit", where)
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
            **{key: (_section(data, key, where) or None) if key in data else None for key in SECTIONS},
            **values,
        )

    def save(self, path) -> Path:
        """Write the calibration file atomically (temporary file, then rename)."""
        return _save(self.to_json(), path)

    @classmethod
    def load(cls, path) -> "Calibration | PairCalibration":
        """Any calibration file (:func:`load`): a pair file gives a :class:`PairCalibration`."""
        return load(path)

    # -- report --------------------------------------------------------------
    def summary(self) -> str:
        """A plain-text report: every parameter with its standard error, residuals, verdict."""
        from bayescal import report  # its posterior tables load jax; a calibration that is only applied need not

        return report.summary(self)

    def __eq__(self, other) -> bool:
        return type(other) is type(self) and _comparable(self.to_json()) == _comparable(other.to_json())

    __hash__ = None

    def __repr__(self) -> str:  # keep notebooks readable
        return (f"Calibration(sensor={self.sensor!r}, model={self.model!r}, field={self.field:g}, "
                f"offset={np.round(self.offset, 4).tolist()}, scale={np.round(self.scale, 4).tolist()}, "
                f"residual={self.quality.get('residual_percent', float('nan')):.3g}%, converged={self.converged})")


@dataclass(eq=False)
class PairCalibration:
    """An accelerometer and a magnetometer of one board (:func:`bayescal.fit_pair`): each sensor's
    :class:`Calibration` in its own frame, the :class:`~bayescal.pair.align.Alignment` ``R``
    (magnetometer → accelerometer frame) and dip, the reference field of the location
    (``reference``), the static poses (``static``) and the joint posterior's summary
    (``posterior``, with ``samples=N``; ``draws`` its ArviZ ``DataTree``, memory only).

    ``fit_rows`` and ``pairs`` (memory only) are the rows each sensor was fitted to and the pairs
    of the invariant; a loaded calibration has neither (plots and the posterior need a fit).
    """

    accel: Calibration
    mag: Calibration
    alignment: Alignment
    reference: dict | None = None
    static: dict | None = None
    posterior: dict | None = None
    draws: Any = LazyDraws()  # the ArviZ DataTree, built from the arrays when first read (bayescal.draws)
    fit_rows: dict | None = dc_field(default=None, repr=False)
    pairs: dict | None = dc_field(default=None, repr=False)

    kind = "pair"
    sensor = PAIR

    @property
    def converged(self) -> bool:
        return self.accel.converged and self.mag.converged

    @property
    def declination_deg(self) -> float | None:
        """The declination the location gave (degrees east), or None."""
        wmm = (self.reference or {}).get("model")
        return wmm.get("declination_deg") if isinstance(wmm, dict) else None

    @property
    def mag_matrix_in_accel_frame(self) -> np.ndarray:
        """``R · A_m``: the magnetometer's matrix taking raw readings into the accelerometer frame."""
        return self.alignment.rotation @ self.mag.matrix

    def apply(self, accel, mag, temperature=None) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated ``(a, m)`` of raw paired readings, both in the accelerometer frame (``m`` turned by ``R``);
        ``temperature`` (°C, one a row) moves each sensor's offsets by its applied slopes (:meth:`Calibration.apply`)."""
        return self.accel.apply(accel, temperature), self.mag.apply(mag, temperature) @ self.alignment.rotation.T

    def heading(self, accel, mag, declination_deg: float | None = None, temperature=None) -> np.ndarray:
        """Tilt-compensated heading (degrees, [0, 360)) of raw paired readings: true north when a
        declination is known (given, or from the fit's location), magnetic otherwise; ``temperature`` as
        for :meth:`apply`."""
        a, m = self.apply(np.asarray(accel, dtype=float), np.asarray(mag, dtype=float), temperature)
        dec = self.declination_deg if declination_deg is None else declination_deg
        return _tilt_heading(a, m, 0.0 if dec is None else float(dec))

    # -- file ----------------------------------------------------------------
    def to_json(self) -> dict:
        al = self.alignment.to_json()
        al["mag_matrix_in_accel_frame"] = _lst(self.mag_matrix_in_accel_frame)
        out = {"format": FORMAT, "version": VERSION, "kind": self.kind, "bayescal_version": __version__,
               "accel": self.accel.section(), "mag": self.mag.section(), "alignment": _plain(al)}
        for key in ("reference", "static", "posterior"):
            if getattr(self, key) is not None:
                out[key] = _plain(getattr(self, key))
        return out

    @classmethod
    def from_json(cls, data: dict, path=None) -> "PairCalibration":
        where = path if path is not None else "<calibration>"
        version, kind = _check_header(data, where)
        if kind != "pair":
            raise InputError(f"not a pair calibration (kind {kind!r})", path=where,
                             hint="fit paired readings with 'bayescal fit FILE --sensor both'")
        mag, accel = sensor_sections(data)
        alignment = data.get("alignment")
        if not isinstance(alignment, dict):
            raise InputError("a pair calibration needs an alignment section", path=where, hint=_DAMAGED)
        return cls(accel=Calibration.from_section(accel, f"{where} (accel)"),
                   mag=Calibration.from_section(mag, f"{where} (mag)"),
                   alignment=Alignment.from_json(alignment),
                   **{key: _section(data, key, where) if key in data else None
                      for key in ("reference", "static", "posterior")})

    def save(self, path) -> Path:
        return _save(self.to_json(), path)

    @classmethod
    def load(cls, path) -> "PairCalibration":
        cal = load(path)
        if not isinstance(cal, cls):
            raise InputError(f"this is a {cal.sensor or 'single-sensor'} calibration, not one of an accelerometer "
                             "and magnetometer together", path=path,
                             hint="fit paired readings with 'bayescal fit FILE --sensor both'")
        return cal

    def summary(self) -> str:
        """The pair report: both sensors, the alignment, the joint posterior, the reference field."""
        from bayescal import report  # its posterior tables load jax; a calibration that is only applied need not

        return report.pair_summary(self)

    def __eq__(self, other) -> bool:
        return type(other) is type(self) and _comparable(self.to_json()) == _comparable(other.to_json())

    __hash__ = None

    def __repr__(self) -> str:
        al = self.alignment
        return (f"PairCalibration(accel={self.accel!r}, mag={self.mag!r}, rotation={al.angle_deg:.3f} deg, "
                f"dip={al.dip_deg:.3f} deg)")


@dataclass(eq=False)
class GyroCalibration:
    """``ω = A (r − b)`` with ``A = M · diag(1/k)``, ``M`` unit-diagonal and full (:mod:`bayescal.gyro`);
    ``unit`` is that of the raw rates, and of the calibrated ones."""

    unit: str
    offset: np.ndarray
    scale: np.ndarray
    misalignment: np.ndarray
    matrix: np.ndarray
    uncertainty: dict
    quality: dict = dc_field(default_factory=dict)
    converged: bool = True
    steps: int = 0
    undetermined: list = dc_field(default_factory=list)
    theta: np.ndarray | None = None
    cov: np.ndarray | None = None
    posterior: dict | None = None
    temperature: dict | None = None  # bias slopes (bayescal.gyro.temperature)

    sensor = "gyro"

    def apply(self, readings, temperature=None) -> np.ndarray:
        """Calibrated rates ``A (r − b)`` for an (n, 3) array, in :attr:`unit`; with applied bias slopes,
        ``A (r − b₀ − s (T − T₀))`` at the rows' ``temperature`` (°C)."""
        r = np.asarray(readings, dtype=float)
        t = self.temperature
        if temperature is not None and t and t.get("applied"):
            r = _model.at_reference_temperature(np.atleast_2d(r), np.atleast_1d(temperature), t).reshape(r.shape)
        return _model.apply(r, self.offset, self.matrix)

    def section(self) -> dict:
        return {"sensor": "gyro", "unit": self.unit, "offset": _lst(self.offset), "scale": _lst(self.scale),
                "misalignment": _lst(self.misalignment), "matrix": _lst(self.matrix),
                "uncertainty": {k: _lst(self.uncertainty[k]) for k in SHAPES if k in self.uncertainty},
                "quality": _plain(self.quality),
                "fit": {"converged": bool(self.converged), "steps": int(self.steps),
                        "undetermined": list(self.undetermined), "parameters": GYRO_PARAMS,
                        "theta": None if self.theta is None else _lst(self.theta),
                        "covariance": None if self.cov is None else _lst(self.cov)},
                **({"posterior": _plain(self.posterior)} if self.posterior is not None else {}),
                **({"temperature": _plain(self.temperature)} if self.temperature is not None else {})}

    @classmethod
    def from_section(cls, data: dict, where="<calibration>") -> "GyroCalibration":
        if not isinstance(data, dict):
            raise InputError("the gyro section must be an object", path=where, hint=_DAMAGED)
        values = {key: _array(data, key, shape, where, prefix="gyro.") for key, shape in SHAPES.items()}
        _check_consistent(values, where)
        uncertainty = _section(data, "uncertainty", where)
        unc = {key: _array(uncertainty, key, shape, where, prefix="gyro.uncertainty.", allow_inf=True)
               for key, shape in SHAPES.items() if key in uncertainty}
        unit = data.get("unit")
        if not isinstance(unit, str) or not unit:
            raise InputError("gyro.unit must name the unit of the rates (e.g. deg/s)", path=where, hint=_DAMAGED)
        fit = _section(data, "fit", where)
        return cls(unit=unit, uncertainty=unc, quality=_section(data, "quality", where),
                   converged=bool(fit.get("converged", True)), steps=_count(fit, "steps", where),
                   undetermined=list(fit.get("undetermined", [])),
                   theta=_optional_array(fit, "theta", (len(GYRO_PARAMS),), where),
                   cov=_optional_array(fit, "covariance", (len(GYRO_PARAMS),) * 2, where),
                   posterior=_section(data, "posterior", where) or None if "posterior" in data else None,
                   temperature=_section(data, "temperature", where) or None if "temperature" in data else None,
                   **values)


GYRO_PARAMS = ["k_x", "k_y", "k_z", "m_xy", "m_xz", "m_yx", "m_yz", "m_zx", "m_zy"]


@dataclass(eq=False)
class ImuCalibration:
    """An accelerometer and a gyroscope of one board (``bayescal fit --sensor imu``): the accelerometer's
    :class:`Calibration` and the :class:`GyroCalibration`, whose axes are given in the accelerometer's frame.
    With ``--sensor all``, ``pair`` is the accelerometer + magnetometer :class:`PairCalibration` of the same
    session (the file's ``pair`` key holds its whole document)."""

    accel: Calibration
    gyro: GyroCalibration
    pair: PairCalibration | None = None

    kind = "imu"

    @property
    def converged(self) -> bool:
        return self.accel.converged and self.gyro.converged

    def apply(self, accel, gyro, mag=None, temperature=None) -> tuple:
        """Calibrated ``(accel, gyro)``, and the magnetometer in the accelerometer's frame when ``mag`` is given
        (a ``--sensor all`` calibration); ``temperature`` (°C, one a row) applies each sensor's offset slopes."""
        a, g = self.accel.apply(accel, temperature), self.gyro.apply(gyro, temperature)
        if mag is None:
            return a, g
        if self.pair is None:
            raise InputError("this calibration has no magnetometer", hint="fit with --sensor all")
        return a, g, self.pair.apply(accel, mag, temperature)[1]

    def heading(self, accel, mag, declination_deg: float | None = None, temperature=None) -> np.ndarray:
        """The heading of the pair fit of a ``--sensor all`` calibration (:meth:`PairCalibration.heading`)."""
        if self.pair is None:
            raise InputError("this calibration has no magnetometer", hint="fit with --sensor all (or --sensor both)")
        return self.pair.heading(accel, mag, declination_deg, temperature)

    def to_json(self) -> dict:
        out = {"format": FORMAT, "version": VERSION, "kind": self.kind, "bayescal_version": __version__,
               "accel": self.accel.section(), "gyro": self.gyro.section()}
        if self.pair is not None:
            out["pair"] = self.pair.to_json()
        return out

    @classmethod
    def from_json(cls, data: dict, path=None) -> "ImuCalibration":
        where = path if path is not None else "<calibration>"
        _, kind = _check_header(data, where)
        if kind != "imu":
            raise InputError(f"this is a {kind} calibration, not an accelerometer + gyroscope one", path=where,
                             hint="load it with bayescal.load()")
        pair = data.get("pair")
        return cls(accel=Calibration.from_section(data.get("accel"), where),
                   gyro=GyroCalibration.from_section(data.get("gyro"), where),
                   pair=None if pair is None else PairCalibration.from_json(pair, path=f"{where} (pair)"))

    def save(self, path) -> Path:
        return _save(self.to_json(), path)

    def summary(self) -> str:
        from bayescal import report  # its posterior tables load jax; a calibration that is only applied need not

        text = report.summary(self.accel) + "\n\n" + report.gyro_summary(self.gyro)
        return text + ("\n\n" + report.pair_summary(self.pair) if self.pair is not None else "")

    def __eq__(self, other) -> bool:
        return type(other) is type(self) and _comparable(self.to_json()) == _comparable(other.to_json())

    __hash__ = None


def from_json(data: dict, path=None) -> "Calibration | PairCalibration | ImuCalibration":
    """A calibration of any kind from a file's content (version 1 or 2)."""
    where = path if path is not None else "<calibration>"
    _, kind = _check_header(data, where)
    if kind not in KINDS:
        raise InputError(f"unknown calibration kind {kind!r}", path=where, hint=f"expected one of {', '.join(KINDS)}")
    return {"pair": PairCalibration, "imu": ImuCalibration}.get(kind, Calibration).from_json(data, path=path)


def load(path) -> "Calibration | PairCalibration":
    """Read a calibration file of any version this bayescal reads: a :class:`Calibration` or a
    :class:`PairCalibration` (by the file's ``kind``)."""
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
    return from_json(data, path=path)


def file_kind(data: dict) -> str | None:
    """``"sensor"`` or ``"pair"`` for a calibration file's content of either version (version 1 had no
    ``kind``: a pair file was marked ``"sensors": "both"``)."""
    if data.get("version") == 1:
        return "pair" if data.get("sensors") == PAIR else "sensor"
    return data.get("kind")


def sensor_sections(data: dict) -> tuple:
    """``(mag, accel)`` sections of a pair file's content, either version (version 1: the magnetometer's
    keys at the top level, the accelerometer's under ``accel``)."""
    if data.get("version") == 1:
        return {k: v for k, v in data.items() if k in _CORE or k == "objective"}, data.get("accel")
    return data.get("mag"), data.get("accel")


def _check_header(data, where) -> tuple[int, str | None]:
    """``(version, kind)`` of a calibration file's content, or the error that says why it cannot be read."""
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError("not a bayescal calibration file (no \"format\": \"bayescal.calibration\")", path=where,
                         hint="pass a file written by 'bayescal fit --out'")
    version = data.get("version")
    if isinstance(version, bool) or version not in READS:
        newer = isinstance(version, int) and not isinstance(version, bool) and version > VERSION
        raise InputError(f"calibration format version {version!r} is not supported (this bayescal "
                         f"{__version__} reads versions {', '.join(map(str, READS))})", path=where,
                         hint="upgrade bayescal to read it" if newer else "refit with this version of bayescal")
    return int(version), file_kind(data)


def _save(data: dict, path) -> Path:
    _check_finite(data, path)
    try:
        text = json.dumps(data, indent=2, allow_nan=False) + "\n"  # NaN/inf never reach the file
    except ValueError:
        raise InputError("refusing to write a calibration holding a NaN or infinite value", path=path,
                         hint="this is a bug: rerun with --debug and report it") from None
    return write_atomic(path, text)


def _comparable(data: dict) -> dict:
    return {k: v for k, v in data.items() if k != "bayescal_version"}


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
    sections = {"pair": ("accel", "mag"), "imu": ("accel", "gyro")}.get(data.get("kind"))
    if data.get("kind") == "imu" and "pair" in data:
        _check_finite(data["pair"], path)
    for section in ([data[k] for k in sections] if sections else [data]):
        for key in SHAPES:
            if not np.all(np.isfinite(np.asarray(section[key], dtype=float))):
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
