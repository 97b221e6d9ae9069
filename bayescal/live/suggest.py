"""Which way to turn the board next: the direction whose readings would most reduce the worst remaining
relative standard error, from a calibration's Laplace covariance.

For a fitted sensor (``theta``, its covariance ``Σ`` and the noise ``σ``, in field units) and a unit
direction ``u`` in the calibrated frame, a reading there is ``r(u) = b + A⁻¹ (F u)``. Its radial
residual ``ρ = |A (r − b)| − F`` has gradient ``g(u) = ∂ρ/∂θ`` (central differences of
:func:`bayescal.model.residuals`). ``m`` more readings at ``u`` add ``m g gᵀ / σ²`` to the
information, so by the Sherman–Morrison formula the covariance becomes
``Σ' = Σ − Σ g gᵀ Σ / (σ²/m + gᵀ Σ g)``. For every candidate direction (:data:`CANDIDATES` points
of a Fibonacci sphere) the module computes, from ``Σ'``, the standard errors of the offsets as a
fraction of the field radius ``k̄ F`` and of the scales as a fraction of each scale (the quantities
``record --until-sd`` stops on). It picks the direction where the largest of those six is smallest
after the update. Entries of ``Σ`` that are infinite (a parameter the data do not determine) are
replaced by a variance of ``(10 k̄)²`` first, so such a parameter is what the suggestion goes after.

The direction is that of the calibrated reading: for an accelerometer at rest it is the board axis
that points up (the face ``−u`` points down); for a magnetometer it is the direction of the
Earth's field in the board's frame. :func:`describe` says it in words.
"""

from __future__ import annotations

import numpy as np

from bayescal import model as _model
from bayescal.vocabulary import AXES

CANDIDATES = 400
BATCH = 50  # readings a suggestion is judged by (half a second at 100 Hz), at least n / 10
STEP = 1e-6  # relative step of the central differences


def fibonacci_sphere(n: int = CANDIDATES) -> np.ndarray:
    """``n`` nearly evenly spread unit vectors."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5 ** 0.5) * i
    s = np.sqrt(1 - z * z)
    return np.column_stack([s * np.cos(phi), s * np.sin(phi), z])


def _finite_cov(cov, k_mean: float) -> np.ndarray:
    c = np.array(cov, dtype=float)
    bad = ~np.isfinite(np.diag(c))
    c[~np.isfinite(c)] = 0.0
    c[bad, :] = 0.0
    c[:, bad] = 0.0
    c[bad, bad] = (10 * k_mean) ** 2
    return c


def _jacobian(f, theta) -> np.ndarray:
    """Central differences of ``f(theta)`` (a vector) over ``theta``: shape (len f, p)."""
    theta = np.asarray(theta, dtype=float)
    cols = []
    for j in range(len(theta)):
        h = STEP * max(1.0, abs(theta[j]))
        up, dn = theta.copy(), theta.copy()
        up[j] += h
        dn[j] -= h
        cols.append((f(up) - f(dn)) / (2 * h))
    return np.stack(cols, axis=-1)


def _offset_scale_jacobian(theta, gauge: str) -> np.ndarray:
    """∂(offset, scale)/∂θ: shape (6, p)."""
    return _jacobian(lambda t: np.concatenate([t[:3], np.asarray(_model.derived(t, gauge, np)["scale"])]), theta)


def next_orientation(theta, cov, gauge: str, field: float, sigma: float, n: int,
                     candidates: np.ndarray | None = None) -> dict:
    """The direction to record next (see the module docstring).

    Returns ``direction`` (unit 3-vector, calibrated frame), ``worst_now`` and ``worst_after`` (the
    largest relative standard error now and after :data:`BATCH` readings there), ``parameter``
    (the label of that largest one now) and ``gain`` (worst_now / worst_after).
    """
    theta = np.asarray(theta, dtype=float)
    u = fibonacci_sphere() if candidates is None else np.asarray(candidates, dtype=float)
    d = _model.derived(theta, gauge, np)
    k = np.abs(np.asarray(d["scale"], dtype=float))
    a = np.asarray(d["matrix"], dtype=float)
    raw = theta[:3] + (field * u) @ np.linalg.inv(a).T
    g = _jacobian(lambda t: _model.residuals(t, raw, field, gauge, np), theta)  # (candidates, p)
    h = _offset_scale_jacobian(theta, gauge)
    norm = np.concatenate([np.full(3, k.mean() * field), k])
    s = _finite_cov(cov, float(k.mean()))
    var0 = np.einsum("ja,ab,jb->j", h, s, h)
    sg = g @ s  # (candidates, p): Σ g
    denom = (max(sigma, 1e-9 * field) ** 2) / max(BATCH, n // 10) + np.einsum("ca,ca->c", sg, g)
    hs = sg @ h.T  # (candidates, 6): H Σ g
    var = np.clip(var0[None, :] - hs * hs / denom[:, None], 0, None)
    rel_now = np.sqrt(np.clip(var0, 0, None)) / norm
    rel_after = np.sqrt(var) / norm[None, :]
    worst = rel_after.max(axis=1)
    best = int(np.argmin(worst))
    labels = [_model.derived_label("offset", i) for i in range(3)] + [_model.derived_label("scale", i) for i in range(3)]
    return {"direction": u[best].tolist(), "worst_now": float(rel_now.max()), "worst_after": float(worst[best]),
            "parameter": labels[int(np.argmax(rel_now))], "gain": float(rel_now.max() / max(worst[best], 1e-300))}


def _face(i: int, sign: float) -> str:
    return f"{'+' if sign > 0 else '−'}{AXES[i].upper()}"


def _lean(v: np.ndarray) -> tuple[str, str, float]:
    """``(main face, face it leans towards, angle°)`` of the unit vector ``v`` in the board frame."""
    i = int(np.argmax(np.abs(v)))
    angle = float(np.degrees(np.arccos(min(1.0, abs(v[i])))))
    rest = v.copy()
    rest[i] = 0.0
    j = int(np.argmax(np.abs(rest)))
    return _face(i, v[i]), _face(j, v[j]), angle


def describe(sensor: str, direction) -> str:
    """The suggestion in words: "tilt the board so that its −Z face points down" (accelerometer: the
    face ``−u`` points down) or "turn the board so that its +X axis points along the Earth's field"
    (magnetometer), with the lean towards a second face when it is more than 15°."""
    u = np.asarray(direction, dtype=float)
    u = u / np.linalg.norm(u)
    if sensor == "accel":
        main, towards, angle = _lean(-u)
        text = f"tilt the board so that its {main} face points down"
        return text + (f", tipped about {angle:.0f}° towards its {towards} face" if angle > 15 else "")
    main, towards, angle = _lean(u)
    text = f"turn the board so that its {main} axis points along the Earth's field (north and down)"
    return text + (f", leaning about {angle:.0f}° towards its {towards} axis" if angle > 15 else "")
