"""A simulated production lot of accelerometers: boards scattered around a lot-wide distribution, some
turned fully, some only through a cap, a few defective (for ``fit-many --pool``, :mod:`bayescal.fleet.pool`).

    >>> boards = simulate_lot(full=28, cap=12, defective=1, seed=0)
    >>> boards[0].readings, boards[0].truth["offset"], boards[0].coverage, boards[0].defective

Each board's offset is the lot mean plus ``offset_sd`` counts of normal scatter per axis, its scales
16384 counts/g times ``1 + N(0, scale_sd)`` around a lot mean, its three misalignment angles
``N(0, misalignment_sd)`` rad around a lot mean. A defective board's x offset is ``defect_sd`` offset sd
from the lot mean. A cap board sees directions with ``z > cap_z`` only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bayescal import model as _model
from bayescal.sim.sensor import ACCEL_LSB_PER_G, simulate


@dataclass
class Board:
    id: str
    readings: np.ndarray
    truth: dict
    coverage: str
    defective: bool


def lot_truth(rng, mean_offset, mean_log_scale, mean_mis, offset_sd, scale_sd, misalignment_sd, shift=0.0) -> dict:
    """One board's truth (triangular gauge) drawn from the lot."""
    b = mean_offset + rng.normal(0, offset_sd, 3)
    b[0] += shift
    k = ACCEL_LSB_PER_G * np.exp(mean_log_scale + rng.normal(0, scale_sd, 3))
    m = np.eye(3)
    m[1, 0], m[2, 0], m[2, 1] = mean_mis + rng.normal(0, misalignment_sd, 3)
    theta = _model.theta_from(b, m / k[None, :], "triangular")
    return {**{key: np.asarray(v) for key, v in _model.derived(theta, "triangular", np).items()},
            "theta": theta, "model": "triangular"}


def simulate_lot(full: int = 28, cap: int = 12, defective: int = 1, n: int = 500, noise: float = 0.005,
                 offset_sd: float = 60.0, scale_sd: float = 0.004, misalignment_sd: float = 0.003,
                 defect_sd: float = 12.0, cap_z: float = 0.3, seed: int = 0, first: int = 0) -> list[Board]:
    """``full`` fully turned boards, ``cap`` cap boards and ``defective`` (fully turned) defective ones, of
    the lot ``seed``. Board ``k`` (numbered from ``first``: ``first=100`` gives new boards of the same lot)
    has its own random stream, ``(seed, k)``."""
    rng = np.random.default_rng(seed)
    mean_offset = rng.uniform(-300, 300, 3)
    mean_log_scale = rng.normal(0, 0.01, 3)
    mean_mis = rng.normal(0, 0.005, 3)
    cap_deg = float(np.rad2deg(np.arccos(cap_z)))
    kinds = ["full"] * full + ["cap"] * cap + ["defective"] * defective
    boards = []
    for k, kind in enumerate(kinds, first):
        rng = np.random.default_rng([seed, k])
        shift = defect_sd * offset_sd * rng.choice([-1, 1]) if kind == "defective" else 0.0
        truth = lot_truth(rng, mean_offset, mean_log_scale, mean_mis, offset_sd, scale_sd, misalignment_sd, shift)
        coverage = "cap" if kind == "cap" else "full"
        opts = {"cap_deg": cap_deg} if coverage == "cap" else {}
        s = simulate("accel", n=n, noise=noise, coverage=coverage, seed=int(rng.integers(2**31)), truth=truth, **opts)
        boards.append(Board(f"b{k:03d}", s.readings, truth, coverage, kind == "defective"))
    return boards
