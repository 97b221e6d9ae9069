"""Paired accelerometer + magnetometer sessions with known truth (paper §4), and timed sessions with pauses.

World frame: ``x`` magnetic north (horizontal), ``y`` west, ``z`` up (the frame
:mod:`bayescal.sim.sensor` uses). At rest the accelerometer measures specific
force ``+g·up``; the field points north and down, ``n = (cos I, 0, −sin I)``
for dip ``I``, so ``â·n̂ = −sin I``. A board orientation ``B`` maps body
(accelerometer) axes to world axes. The magnetometer's axes are turned by
``R`` (magnetometer frame → accelerometer frame): a vector ``v`` in the
accelerometer frame reads ``Rᵀ v`` in the magnetometer frame. Heading is that
of the body x axis, clockwise from magnetic north seen from above, in
``[0, 360)``; true heading adds the declination (east positive).

- :func:`simulate_pair`: raw accelerometer and magnetometer counts for random
  static orientations (every row a pose), or, with ``pauses=K``, a timed
  session of ``K`` pauses joined by motion.
- :func:`simulate_pauses`: an accelerometer-only timed session with pauses and
  motion (or pure motion) for static-interval detection.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path

import numpy as np

from bayescal.pair.align import rotation_from_vector, rotation_vector
from bayescal.sim.sensor import distort, level_rotations, random_truth

ORIENTATIONS = ("full", "level")


@dataclass
class PairSession:
    """Raw ``accel`` and ``mag`` counts (n×3), optional time ``t`` (s), and the ``truth`` behind them.

    ``truth`` holds ``accel`` and ``mag`` (each a :func:`bayescal.sim.sensor.random_truth`
    dict), ``rotation`` (3×3, magnetometer → accelerometer frame),
    ``rotation_vector_deg``, ``dip_deg``, ``declination_deg``, per row
    ``heading_deg`` (magnetic), ``true_heading_deg``, ``orientation`` (n×3×3, body →
    world) and, for timed sessions, ``static`` (n bool) and ``intervals``.
    """

    accel: np.ndarray
    mag: np.ndarray
    truth: dict
    t: np.ndarray | None = None
    noise_accel: float = 0.0
    noise_mag: float = 0.0
    field_accel: float = 1.0
    field_mag: float = 1.0
    seed: int = 0
    specific_force: np.ndarray = dc_field(default=None, repr=False)  # true calibrated accel (accel frame)
    field_vectors: np.ndarray = dc_field(default=None, repr=False)  # true calibrated mag (mag frame)

    def columns(self) -> list[str]:
        return (["t"] if self.t is not None else []) + ["ax", "ay", "az", "mx", "my", "mz"]

    def table(self) -> np.ndarray:
        parts = ([self.t[:, None]] if self.t is not None else []) + [self.accel, self.mag]
        return np.hstack(parts)

    def to_csv(self, path, truth_sidecar: bool = True) -> Path:
        """CSV with header ``[t,]ax,ay,az,mx,my,mz``; the truth beside it as ``<name>.truth.json``."""
        path = Path(path)
        np.savetxt(path, self.table(), delimiter=",", header=",".join(self.columns()), comments="", fmt="%.6f")
        if truth_sidecar:
            path.with_suffix(".truth.json").write_text(json.dumps(self.truth_json(), indent=2) + "\n")
        return path

    def truth_json(self) -> dict:
        def sensor(d):
            return {k: (v if k == "model" else np.asarray(v).tolist()) for k, v in d.items()}

        t = self.truth
        return {
            "accel": sensor(t["accel"]),
            "mag": sensor(t["mag"]),
            "rotation": np.asarray(t["rotation"]).tolist(),
            "rotation_vector_deg": np.asarray(t["rotation_vector_deg"]).tolist(),
            "dip_deg": t["dip_deg"],
            "declination_deg": t["declination_deg"],
            "field_accel": self.field_accel,
            "field_mag": self.field_mag,
            "noise_accel": self.noise_accel,
            "noise_mag": self.noise_mag,
            "seed": self.seed,
            "n": int(len(self.accel)),
            "intervals": t.get("intervals"),
        }


@dataclass
class PauseSession:
    """A timed accelerometer session: ``t`` (s), raw ``accel`` counts, true static ``intervals`` (start, stop)."""

    t: np.ndarray
    accel: np.ndarray
    intervals: list
    static: np.ndarray
    truth: dict
    orientation: np.ndarray = dc_field(repr=False)


# -- orientations and kinematics ----------------------------------------------------------------


def random_rotations(n: int, rng) -> np.ndarray:
    """``n`` rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    r = np.empty((n, 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - z * w)
    r[:, 0, 2] = 2 * (x * z + y * w)
    r[:, 1, 0] = 2 * (x * y + z * w)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - x * w)
    r[:, 2, 0] = 2 * (x * z - y * w)
    r[:, 2, 1] = 2 * (y * z + x * w)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def orientations(n: int, kind: str, rng, tilt_deg: float = 30.0) -> np.ndarray:
    """Body → world rotations: ``full`` (uniform) or ``level`` (any heading, roll/pitch up to ``tilt_deg``)."""
    if kind == "full":
        return random_rotations(n, rng)
    if kind == "level":
        return level_rotations(n, rng, tilt_deg)
    raise ValueError(f"unknown orientations {kind!r}: choose one of {', '.join(ORIENTATIONS)}")


def heading_of(orientation) -> np.ndarray:
    """Magnetic heading (degrees, [0, 360)) of the body x axis for body → world rotations."""
    b = np.asarray(orientation)
    north, west = b[..., 0, 0], b[..., 1, 0]
    return np.mod(np.degrees(np.arctan2(-west, north)), 360.0)


def _smooth(s):
    return s * s * s * (10 - 15 * s + 6 * s * s)  # quintic: zero velocity and acceleration at both ends


def pause_kinematics(rng, poses: np.ndarray, rate_hz: float, pause_s=(1.5, 3.0), move_s=(1.0, 2.0),
                     bump_g: float = 0.1, jitter_g: float = 0.01):
    """Pauses at the given ``poses`` (K×3×3) joined by smooth rotations.

    Returns ``t``, ``orientation`` (n×3×3), linear acceleration in the world frame
    in g (n×3), the static mask and the true static ``intervals`` [(start, stop)].
    """
    dt = 1.0 / rate_hz
    blocks_b, blocks_a, static, intervals = [], [], [], []
    n = 0
    for k, pose in enumerate(poses):
        m = max(2, int(round(rng.uniform(*pause_s) * rate_hz)))
        blocks_b.append(np.broadcast_to(pose, (m, 3, 3)))
        blocks_a.append(np.zeros((m, 3)))
        static.append(np.ones(m, bool))
        intervals.append((n, n + m))
        n += m
        if k + 1 == len(poses):
            break
        nxt = poses[k + 1]
        m = max(2, int(round(rng.uniform(*move_s) * rate_hz)))
        s = (np.arange(1, m + 1) / (m + 1))
        phi = rotation_vector(pose.T @ nxt)
        rot = np.stack([pose @ rotation_from_vector(phi * si) for si in _smooth(s)])
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        acc = bump_g * np.sin(2 * np.pi * s)[:, None] * d + rng.normal(0, jitter_g, (m, 3))
        blocks_b.append(rot)
        blocks_a.append(acc)
        static.append(np.zeros(m, bool))
        n += m
    orient = np.concatenate(blocks_b)
    return np.arange(n) * dt, orient, np.concatenate(blocks_a), np.concatenate(static), intervals


def motion_kinematics(rng, duration_s: float, rate_hz: float, rate_dps=(40.0, 120.0), jitter_g: float = 0.01):
    """Continuous tumbling with no pause: the gravity direction in the body frame always turns.

    The body-frame rotation axis stays perpendicular to gravity (a rotation about
    the vertical would leave an accelerometer reading unchanged, i.e. static for
    it) and drifts slowly; the rate stays within ``rate_dps``.
    """
    n = int(round(duration_s * rate_hz))
    dt = 1.0 / rate_hz
    t = np.arange(n) * dt
    lo, hi = np.radians(rate_dps)
    phase = rng.uniform(0, 2 * np.pi, 4)
    speed = lo + (hi - lo) * 0.5 * (1 + np.sin(2 * np.pi * 0.13 * t + phase[0]))
    turn = np.radians(30.0) * np.sin(2 * np.pi * 0.05 * t + phase[1])  # how fast the great circle turns, rad/s
    up = np.array([0.0, 0.0, 1.0])
    orient = np.empty((n, 3, 3))
    b = random_rotations(1, rng)[0]
    axis = np.cross(b.T @ up, rng.normal(size=3))
    for i in range(n):
        orient[i] = b
        g_body = b.T @ up
        axis = axis - (axis @ g_body) * g_body
        axis /= np.linalg.norm(axis)
        axis = rotation_from_vector(g_body * turn[i] * dt) @ axis
        b = b @ rotation_from_vector(axis * speed[i] * dt)
    acc = rng.normal(0, jitter_g, (n, 3))
    return t, orient, acc


# -- sessions -------------------------------------------------------------------------------------


def _rotation(rotation_deg, rng) -> np.ndarray:
    r = np.asarray(rotation_deg, dtype=float)
    if r.shape == (3, 3):
        return r
    if r.shape == (3,):
        return rotation_from_vector(np.radians(r))
    if r.shape == ():
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        return rotation_from_vector(np.radians(float(r)) * axis)
    raise ValueError("rotation_deg: an angle (random axis), a rotation vector in degrees, or a 3×3 matrix")


def simulate_pair(
    n: int = 2000,
    noise_accel: float = 0.003,
    noise_mag: float = 0.005,
    rotation_deg=3.0,
    dip_deg: float = 60.0,
    declination_deg: float = 0.0,
    seed: int = 0,
    orientation: str = "full",
    tilt_deg: float = 30.0,
    pauses: int | None = None,
    rate_hz: float = 100.0,
    pause_s=(1.5, 3.0),
    move_s=(1.0, 2.0),
    field_accel: float = 1.0,
    field_mag: float = 1.0,
    soft_iron: float | None = None,
    misalignment_deg: float | None = None,
    truth: dict | None = None,
) -> PairSession:
    """A paired session: raw accelerometer counts (MPU-9265-like) and raw magnetometer counts (AK8963-like).

    ``rotation_deg``: the magnetometer → accelerometer rotation, as an angle about a
    random axis, a rotation vector in degrees, or a 3×3 matrix. ``orientation``:
    ``full`` (uniform) or ``level`` (tilt up to ``tilt_deg``). ``pauses=K``: a timed
    session (column ``t`` at ``rate_hz``) of ``K`` static pauses joined by motion,
    with linear acceleration during motion; ``n`` is then ignored. ``truth``: reuse
    the sensors, rotation, dip and declination of an earlier session (for a
    held-out set). Noise is Gaussian, sd ``noise·field`` per axis in the calibrated
    frame. The accelerometer's truth is in the triangular gauge, the
    magnetometer's symmetric, so that each sensor's true matrix is the one its
    default gauge estimates.
    """
    rng = np.random.default_rng(seed)
    if truth is None:
        ta = random_truth("accel", rng, "triangular", misalignment_deg=misalignment_deg, field=field_accel)
        tm = random_truth("mag", rng, "symmetric", soft_iron=soft_iron, field=field_mag)
        rot = _rotation(rotation_deg, rng)
        dip, dec = float(dip_deg), float(declination_deg)
    else:
        ta, tm, rot = truth["accel"], truth["mag"], np.asarray(truth["rotation"])
        dip, dec = float(truth["dip_deg"]), float(truth["declination_deg"])
    t = static = intervals = None
    if pauses:
        poses = orientations(int(pauses), orientation, rng, tilt_deg)
        t, orient, lin, static, intervals = pause_kinematics(rng, poses, rate_hz, pause_s, move_s)
    else:
        orient = orientations(n, orientation, rng, tilt_deg)
        lin = np.zeros((n, 3))
    up = np.array([0.0, 0.0, 1.0])
    i_rad = np.radians(dip)
    north = np.array([np.cos(i_rad), 0.0, -np.sin(i_rad)])
    f_body = np.einsum("nji,nj->ni", orient, up + lin)  # Bᵀ (up + a), in g
    m_accel_frame = np.einsum("nji,j->ni", orient, north)  # Bᵀ n
    m_mag_frame = m_accel_frame @ rot  # Rᵀ v for each row v
    c_a = field_accel * f_body + rng.normal(0, noise_accel * field_accel, f_body.shape)
    c_m = field_mag * m_mag_frame + rng.normal(0, noise_mag * field_mag, m_mag_frame.shape)
    heading = heading_of(orient)
    tr = {
        "accel": ta,
        "mag": tm,
        "rotation": rot,
        "rotation_vector_deg": np.degrees(rotation_vector(rot)),
        "dip_deg": dip,
        "declination_deg": dec,
        "heading_deg": heading,
        "true_heading_deg": np.mod(heading + dec, 360.0),
        "orientation": orient,
        "static": static,
        "intervals": intervals,
    }
    return PairSession(
        accel=distort(c_a, ta),
        mag=distort(c_m, tm),
        truth=tr,
        t=t,
        noise_accel=float(noise_accel),
        noise_mag=float(noise_mag),
        field_accel=float(field_accel),
        field_mag=float(field_mag),
        seed=int(seed),
        specific_force=field_accel * f_body,
        field_vectors=field_mag * m_mag_frame,
    )


def simulate_pauses(
    n_poses: int = 20,
    rate_hz: float = 100.0,
    pause_s=(1.5, 3.0),
    move_s=(1.0, 2.0),
    noise: float = 0.003,
    seed: int = 0,
    motion_only: bool = False,
    duration_s: float = 60.0,
    truth: dict | None = None,
) -> PauseSession:
    """A timed accelerometer session: ``n_poses`` pauses at random orientations joined by motion.

    With ``motion_only`` the board never stops: ``duration_s`` of continuous
    tumbling at 40–120 °/s (the gravity direction always turning in the body
    frame) with hand jitter, and no static interval.
    """
    rng = np.random.default_rng(seed)
    truth = truth or random_truth("accel", rng, "triangular")
    if motion_only:
        t, orient, lin = motion_kinematics(rng, duration_s, rate_hz)
        static, intervals = np.zeros(len(t), bool), []
    else:
        poses = random_rotations(n_poses, rng)
        t, orient, lin, static, intervals = pause_kinematics(rng, poses, rate_hz, pause_s, move_s)
    f = np.einsum("nji,nj->ni", orient, np.array([0.0, 0.0, 1.0]) + lin)
    c = f + rng.normal(0, noise, f.shape)
    return PauseSession(t=t, accel=distort(c, truth), intervals=intervals, static=static, truth=truth, orientation=orient)
