"""Synthetic sensor sessions with known truth, for tests, demos and benchmarks.

Two sensor presets:

- ``accel``: MPU-9265-like accelerometer in counts, 16384 LSB/g, offsets of a
  few hundred counts, scales within ±3 %, axis misalignment about 1°; the
  reference field is 1 g.
- ``mag``: AK8963-like magnetometer in counts (0.15 µT/LSB, a 50 µT field is
  about 333 counts), hard iron up to three times the field, soft iron up to
  10 %; the reference field is 1 (normalised).

Coverage of the sphere of directions:

- ``full``: uniform over the sphere (the board turned through every orientation);
- ``cap``: directions within ``cap_deg`` (default 60°) of the +z axis;
- ``band``: the board kept near level (tilt up to ``tilt_deg``, default 15°) and
  turned through every heading, the field at dip ``dip_deg`` (default 60°); for
  an accelerometer this is a narrow cap around +z.

Noise is Gaussian with standard deviation ``noise · F``, isotropic in the
calibrated frame (``noise_in="field"``, the default) or in raw counts
(``noise_in="raw"``, sd ``noise · F · mean(k)`` counts).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path

import numpy as np

from bayescal import model as _model
from bayescal.vocabulary import SENSORS

COVERAGES = ("full", "band", "cap")
ACCEL_LSB_PER_G = 16384.0
MAG_LSB_PER_FIELD = 50.0 / 0.15  # a 50 µT field at 0.15 µT/LSB


@dataclass
class Session:
    """A simulated capture: raw ``readings`` (n×3) and the ``truth`` behind them."""

    readings: np.ndarray
    truth: dict
    sensor: str
    field: float
    noise: float
    coverage: str
    seed: int
    directions: np.ndarray = dc_field(repr=False)

    def columns(self) -> list[str]:
        p = "a" if self.sensor == "accel" else "m"
        return [p + "x", p + "y", p + "z"]

    def to_csv(self, path, truth_sidecar: bool = True) -> Path:
        """Write the readings as CSV with a header, and the truth beside it as ``<name>.truth.json``."""
        path = Path(path)
        header = ",".join(self.columns())
        np.savetxt(path, self.readings, delimiter=",", header=header, comments="", fmt="%.6f")
        if truth_sidecar:
            side = path.with_suffix(".truth.json")
            side.write_text(json.dumps(self.truth_json(), indent=2) + "\n")
        return path

    def truth_json(self) -> dict:
        t = {k: np.asarray(v).tolist() for k, v in self.truth.items() if k != "model"}
        return {
            "sensor": self.sensor,
            "model": self.truth["model"],
            "field": self.field,
            "noise": self.noise,
            "coverage": self.coverage,
            "seed": self.seed,
            "n": int(len(self.readings)),
            **t,
        }


def random_truth(
    sensor: str = "accel",
    rng=None,
    model: str | None = None,
    misalignment_deg: float | None = None,
    soft_iron: float | None = None,
    field: float = 1.0,
) -> dict:
    """A random distortion for ``sensor`` in gauge ``model``.

    Returns ``offset``, ``scale``, ``misalignment``, ``matrix`` and ``theta`` (the
    parameter vector of ``model``), plus ``model``. ``misalignment_deg`` is the sd
    of the triangular coupling angles (accelerometer, default 1°); ``soft_iron``
    the largest symmetric soft-iron term (magnetometer, default 0.1). The raw
    magnitudes are physical (1 g is 16384 counts whatever unit ``field`` is in):
    ``field`` only sets the unit of the calibrated output, ``|A (r - b)| = field``.
    """
    rng = np.random.default_rng(rng)
    if sensor not in SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}: choose accel or mag")
    if sensor == "accel":
        model = model or "triangular"
        k = ACCEL_LSB_PER_G * (1 + rng.uniform(-0.03, 0.03, 3))
        b = rng.uniform(-400, 400, 3)
        sd = np.deg2rad(1.0 if misalignment_deg is None else misalignment_deg)
        m = np.eye(3)
        if model == "triangular":
            m[1, 0], m[2, 0], m[2, 1] = rng.normal(0, sd, 3)
            a = m / k[None, :]
        elif model == "symmetric":
            e = np.zeros((3, 3))
            e[np.triu_indices(3, 1)] = rng.normal(0, sd, 3)
            a = (np.eye(3) + e + e.T) / k[None, :]
            a = 0.5 * (a + a.T)
        else:
            a = np.diag(1 / k)
    else:
        model = model or "symmetric"
        k0 = MAG_LSB_PER_FIELD
        b = rng.uniform(-3, 3, 3) * k0
        s = 0.1 if soft_iron is None else soft_iron
        if model == "diagonal":
            a = np.diag(1 / (k0 * (1 + rng.uniform(-s, s, 3))))
        else:
            e = rng.uniform(-s, s, (3, 3))
            e = 0.5 * (e + e.T)
            a = np.linalg.inv(k0 * (np.eye(3) + e))
            a = 0.5 * (a + a.T)
    _model.check_gauge(model)
    theta = _model.theta_from(b, a * field, model)
    d = _model.derived(theta, model, np)
    return {**{k: np.asarray(v) for k, v in d.items()}, "theta": theta, "model": model}


def directions(n: int, coverage: str = "full", rng=None, cap_deg: float = 60.0,
               tilt_deg: float = 15.0, dip_deg: float = 60.0, sensor: str = "mag") -> np.ndarray:
    """``n`` unit vectors in the sensor frame for the given coverage."""
    rng = np.random.default_rng(rng)
    if coverage == "full":
        v = rng.normal(size=(n, 3))
        return v / np.linalg.norm(v, axis=1, keepdims=True)
    if coverage == "cap":
        cos_lo = np.cos(np.deg2rad(cap_deg))
        z = rng.uniform(cos_lo, 1.0, n)  # uniform in area on the cap
        phi = rng.uniform(0, 2 * np.pi, n)
        s = np.sqrt(1 - z * z)
        return np.column_stack([s * np.cos(phi), s * np.sin(phi), z])
    if coverage == "band":
        dip = np.deg2rad(dip_deg)
        world = np.array([0.0, 0.0, 1.0]) if sensor == "accel" else np.array([np.cos(dip), 0.0, -np.sin(dip)])
        rot = level_rotations(n, rng, tilt_deg)
        return np.einsum("nji,j->ni", rot, world)  # body = Rᵀ world
    raise ValueError(f"unknown coverage {coverage!r}: choose one of {', '.join(COVERAGES)}")


def level_rotations(n: int, rng, tilt_deg: float) -> np.ndarray:
    """Rotations body→world with any heading and roll, pitch up to ``tilt_deg``."""
    yaw = rng.uniform(0, 2 * np.pi, n)
    t = np.deg2rad(tilt_deg)
    roll, pitch = rng.uniform(-t, t, n), rng.uniform(-t, t, n)
    return rotation_zyx(yaw, pitch, roll)


def rotation_zyx(yaw, pitch, roll) -> np.ndarray:
    """``Rz(yaw) Ry(pitch) Rx(roll)``, stacked (n×3×3)."""
    cy, sy, cp, sp, cr, sr = (np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll))
    r = np.empty(np.shape(yaw) + (3, 3))
    r[..., 0, 0] = cy * cp
    r[..., 0, 1] = cy * sp * sr - sy * cr
    r[..., 0, 2] = cy * sp * cr + sy * sr
    r[..., 1, 0] = sy * cp
    r[..., 1, 1] = sy * sp * sr + cy * cr
    r[..., 1, 2] = sy * sp * cr - cy * sr
    r[..., 2, 0] = -sp
    r[..., 2, 1] = cp * sr
    r[..., 2, 2] = cp * cr
    return r


def distort(calibrated, truth: dict) -> np.ndarray:
    """Raw readings ``r = b + A⁻¹ c`` from true calibrated vectors ``c``."""
    return truth["offset"] + np.asarray(calibrated) @ np.linalg.inv(truth["matrix"]).T


def simulate(
    sensor: str = "accel",
    n: int = 2000,
    noise: float = 0.01,
    coverage: str = "full",
    model: str | None = None,
    seed: int = 0,
    field: float = 1.0,
    noise_in: str = "field",
    misalignment_deg: float | None = None,
    soft_iron: float | None = None,
    truth: dict | None = None,
    **coverage_options,
) -> Session:
    """Simulate one capture of ``n`` readings; see the module docstring."""
    if sensor not in SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}: choose accel or mag")
    rng = np.random.default_rng(seed)
    truth = truth or random_truth(sensor, rng, model, misalignment_deg, soft_iron, field)
    u = directions(n, coverage, rng, sensor=sensor, **coverage_options)
    c = field * u
    if noise_in == "field":
        c = c + rng.normal(0, noise * field, c.shape)
        raw = distort(c, truth)
    elif noise_in == "raw":
        raw = distort(c, truth)
        raw = raw + rng.normal(0, noise * field * float(np.mean(truth["scale"])), raw.shape)
    else:
        raise ValueError("noise_in must be 'field' or 'raw'")
    return Session(raw, truth, sensor, float(field), float(noise), coverage, int(seed), u)
