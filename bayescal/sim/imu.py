"""Accelerometer + gyroscope sessions as imu_tk records them, with known truth: an initial still period,
then the board moved by hand between static poses.

World frame ``z`` up; a board orientation ``B(t)`` maps body (accelerometer) axes to world axes. Each
motion turns the board from one pose ``P`` to the next ``Q`` about the fixed body axis
``φ = log(Pᵀ Q)``: ``B(t) = P exp([φ q(s)]×)`` with ``s`` the fraction of the motion's duration ``T``
and ``q`` the quintic ease (zero rate and acceleration at both ends), so the true body rate is
``ω(t) = φ q'(s) / T``, exactly. The gyroscope reads ``r = b + diag(k) M⁻¹ ω`` (°/s) plus white
noise, with ``M`` unit-diagonal and full (its six off-diagonal terms: the gyro axes relative to the
accelerometer frame); the accelerometer reads gravity plus the hand's linear acceleration, distorted
as :func:`bayescal.sim.sensor.random_truth` says, in counts.

``axes=("x", "y")`` keeps every motion's rotation axis in that plane of the body, so the third scale
is not excited (for the guidance test).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bayescal.pair.align import rotation_from_vector
from bayescal.sim.pair import random_rotations
from bayescal.sim.sensor import distort, random_truth

GYRO_NOISE_DPS = 0.1  # white noise per sample at 100 Hz (MPU-9250: 0.01 °/s/√Hz)
ACCEL_NOISE_G = 0.004
DEG = np.pi / 180


def _ease(s):
    return s * s * s * (10 - 15 * s + 6 * s * s)


def _ease_rate(s):
    return 30 * s * s * (1 - s) ** 2


def random_gyro_truth(rng, bias_dps: float = 1.0, scale_sd: float = 0.02, mis_sd: float = 0.01) -> dict:
    """``offset`` (°/s), ``scale``, ``misalignment`` (unit diagonal, full) and ``matrix = M diag(1/k)``."""
    b = rng.normal(0, bias_dps, 3)
    k = 1 + rng.normal(0, scale_sd, 3)
    m = np.eye(3) + rng.normal(0, mis_sd, (3, 3)) * (1 - np.eye(3))
    return {"offset": b, "scale": k, "misalignment": m, "matrix": m @ np.diag(1 / k), "unit": "deg/s"}


@dataclass
class ImuSession:
    """``t`` (s), raw ``accel`` (counts) and ``gyro`` (°/s), and the ``truth``: ``accel`` and ``gyro``
    dicts, ``orientation`` (n×3×3), ``rate`` (n×3 true body rate, rad/s), ``intervals`` (the static ones)."""

    t: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    truth: dict
    seed: int = 0
    mag: np.ndarray | None = None  # raw magnetometer counts, with magnetometer=True

    def table(self) -> np.ndarray:
        return np.column_stack([self.t, self.accel, self.gyro] + ([self.mag] if self.mag is not None else []))

    def to_csv(self, path) -> Path:
        path = Path(path)
        header = "t,ax,ay,az,gx,gy,gz" + (",mx,my,mz" if self.mag is not None else "")
        np.savetxt(path, self.table(), delimiter=",", fmt="%.9g", header=header, comments="")
        path.with_suffix(".truth.json").write_text(json.dumps(self.truth_json(), indent=2) + "\n")
        return path

    def truth_json(self) -> dict:
        """The truth as the ``.truth.json`` beside the CSV holds it (plain lists)."""
        truth = {"format": "bayescal.sim.imu.truth", "version": 1, "seed": self.seed,
                 "accel": {k: np.asarray(v).tolist() for k, v in self.truth["accel"].items() if k != "model"}
                 | {"model": self.truth["accel"]["model"]},
                 "gyro": {k: (np.asarray(v).tolist() if k != "unit" else v) for k, v in self.truth["gyro"].items()},
                 "intervals": [list(map(int, iv)) for iv in self.truth["intervals"]]}
        if self.mag is not None:
            m = self.truth["mag"]
            truth["mag"] = {k: np.asarray(v).tolist() for k, v in m.items() if k != "model"} | {"model": m["model"]}
            truth["rotation"] = np.asarray(self.truth["rotation"]).tolist()
            truth["dip_deg"] = self.truth["dip_deg"]
        return truth


def simulate_imu(motions: int = 36, rate_hz: float = 100.0, still_s: float = 50.0, pause_s=(2.5, 4.0),
                 move_s=(1.0, 2.0), angle_deg=(60.0, 150.0), gyro_noise_dps: float = GYRO_NOISE_DPS,
                 accel_noise_g: float = ACCEL_NOISE_G, axes=("x", "y", "z"), bump_g: float = 0.1,
                 drop: float = 0.0, bias_drift_dps: float = 0.0, seed: int = 0,
                 gyro_truth: dict | None = None, magnetometer: bool = False) -> ImuSession:
    """A session of ``motions`` hand motions between ``motions + 1`` static poses (see the module docstring).

    ``drop`` leaves out that fraction of the rows at random, keeping their true time stamps (uneven
    sampling; a lost row doubles one step);
    ``bias_drift_dps`` makes the bias walk linearly by that much on each axis over the session (the
    truth's ``offset`` is then the mean bias of the static rows); ``magnetometer`` adds a magnetometer
    (dip 60°, its axes turned 3° off the accelerometer's, 1 % noise) with its truth under ``mag`` and
    ``rotation`` (magnetometer → accelerometer frame)."""
    rng = np.random.default_rng(seed)
    accel_truth = random_truth("accel", rng)
    gyro = gyro_truth or random_gyro_truth(rng)
    plane = np.array([a in axes for a in "xyz"], dtype=float)
    pose = random_rotations(1, rng)[0]
    dt = 1.0 / rate_hz
    orient, rates, lin, intervals = [], [], [], []
    n = 0

    def hold(p, seconds):
        nonlocal n
        m = max(2, int(round(seconds * rate_hz)))
        orient.append(np.broadcast_to(p, (m, 3, 3)))
        rates.append(np.zeros((m, 3)))
        lin.append(np.zeros((m, 3)))
        intervals.append((n, n + m))
        n += m

    hold(pose, still_s)
    for _ in range(motions):
        axis = rng.normal(size=3) * plane
        axis /= np.linalg.norm(axis)
        phi = axis * rng.uniform(*angle_deg) * DEG  # body axis of the turn
        seconds = rng.uniform(*move_s)
        m = max(3, int(round(seconds * rate_hz)))
        s = np.arange(1, m + 1) / (m + 1)
        T = (m + 1) * dt
        orient.append(np.stack([pose @ rotation_from_vector(phi * q) for q in _ease(s)]))
        rates.append(phi[None, :] * _ease_rate(s)[:, None] / T)
        d = rng.normal(size=3)
        lin.append(bump_g * np.sin(2 * np.pi * s)[:, None] * d / np.linalg.norm(d))
        n += m
        pose = pose @ rotation_from_vector(phi)
        hold(pose, rng.uniform(*pause_s))
    B = np.concatenate(orient)
    omega = np.concatenate(rates)
    a_world = np.concatenate(lin)
    t = np.arange(n) * dt
    up = np.array([0.0, 0.0, 1.0])
    f = np.einsum("nji,nj->ni", B, up[None, :] + a_world)  # specific force in the body frame, g
    f = f + rng.normal(0, accel_noise_g, f.shape)
    accel = distort(f, accel_truth)
    drift = bias_drift_dps * (np.arange(n) / max(n - 1, 1) - 0.5)[:, None] * np.ones(3)
    r = gyro["offset"] + drift + (omega / DEG) @ np.linalg.inv(gyro["matrix"]).T
    r = r + rng.normal(0, gyro_noise_dps, omega.shape)
    mag = None
    if magnetometer:
        mag_truth = random_truth("mag", rng)
        axis = rng.normal(size=3)
        rot = rotation_from_vector(axis / np.linalg.norm(axis) * 3.0 * DEG)
        dip = 60.0 * DEG
        field = np.array([np.cos(dip), 0.0, -np.sin(dip)])
        body = np.einsum("nji,j->ni", B, field)  # the field in the accelerometer frame
        mag = distort(body @ rot + rng.normal(0, 0.01, body.shape), mag_truth)  # rot.T @ v for each row
    if drop:
        keep = rng.uniform(size=n) >= drop
        keep[0] = keep[-1] = True
        rows = np.flatnonzero(keep)
        new = np.cumsum(keep) - 1
        intervals = [(int(new[a]), int(new[b - 1]) + 1) for a, b in intervals]
        t, accel, r, B, omega = t[rows], accel[rows], r[rows], B[rows], omega[rows]
        mag = None if mag is None else mag[rows]
    truth = {"accel": accel_truth, "gyro": gyro, "orientation": B, "rate": omega, "intervals": intervals}
    if mag is not None:
        truth.update({"mag": mag_truth, "rotation": rot, "dip_deg": 60.0})
    return ImuSession(t=t, accel=accel, gyro=r, truth=truth, seed=seed, mag=mag)


