"""The sensor model ``c = A (r - b)``, ``A = M · diag(1/k)``, and its three gauges.

The norm ``|A (r - b)|`` fixes only ``AᵀA`` (6 numbers) and ``b`` (3), so ``M``
needs a gauge. Every gauge is a flat parameter vector ``theta`` whose first three
entries are the offset ``b``:

==============  =====================================================  ======
gauge           theta                                                  size
==============  =====================================================  ======
``triangular``  ``b (3), k (3), m_yx, m_zx, m_zy``; M unit lower-tri.   9
``symmetric``   ``b (3), A_xx, A_xy, A_xz, A_yy, A_yz, A_zz``           9
``diagonal``    ``b (3), k (3)``; M = I                                 6
==============  =====================================================  ======

Whatever the gauge, :func:`derived` reports the same four quantities: ``offset``
``b``, ``scale`` ``k``, ``misalignment`` ``M`` (unit diagonal, so that
``A = M · diag(1/k)`` with ``k_i = 1/A_ii``) and ``matrix`` ``A``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from bayescal.vocabulary import AXES

GAUGES = ("triangular", "symmetric", "diagonal")

PARAM_NAMES = {
    "triangular": ["b_x", "b_y", "b_z", "k_x", "k_y", "k_z", "m_yx", "m_zx", "m_zy"],
    "symmetric": ["b_x", "b_y", "b_z", "A_xx", "A_xy", "A_xz", "A_yy", "A_yz", "A_zz"],
    "diagonal": ["b_x", "b_y", "b_z", "k_x", "k_y", "k_z"],
}


# Entries of M that are free (not fixed to 0 or 1 by the gauge), as (row, col).
FREE_MISALIGNMENT = {
    "triangular": [(1, 0), (2, 0), (2, 1)],
    "symmetric": [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)],
    "diagonal": [],
}

_SYM_INDEX = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]


def check_gauge(gauge: str) -> str:
    if gauge not in GAUGES:
        raise ValueError(f"unknown model {gauge!r}: choose one of {', '.join(GAUGES)}")
    return gauge


def n_params(gauge: str) -> int:
    return len(PARAM_NAMES[check_gauge(gauge)])


def matrix(theta, gauge: str, xp=None):
    """``A(theta)`` as a 3×3 array (``xp`` = numpy or jax.numpy; inferred)."""
    xp = xp or _xp(theta)
    if xp is np and np.ndim(theta) == 1:  # one θ in numpy: the same entries, without the stacks (fleet: per sensor)
        return _matrix_np(np.asarray(theta), gauge)
    if gauge == "symmetric":
        a = theta[3:9]
        return xp.stack(
            [
                xp.stack([a[0], a[1], a[2]]),
                xp.stack([a[1], a[3], a[4]]),
                xp.stack([a[2], a[4], a[5]]),
            ]
        )
    inv_k = 1.0 / theta[3:6]
    if gauge == "diagonal":
        return xp.diag(inv_k)
    if gauge == "triangular":
        one, zero = xp.ones_like(theta[0]), xp.zeros_like(theta[0])
        m = xp.stack(
            [
                xp.stack([one, zero, zero]),
                xp.stack([theta[6], one, zero]),
                xp.stack([theta[7], theta[8], one]),
            ]
        )
        return m * inv_k[None, :]
    raise ValueError(f"unknown model {gauge!r}: choose one of {', '.join(GAUGES)}")


def _matrix_np(t, gauge: str):
    if gauge == "symmetric":
        return np.array([[t[3], t[4], t[5]], [t[4], t[6], t[7]], [t[5], t[7], t[8]]])
    inv_k = 1.0 / t[3:6]
    if gauge == "diagonal":
        return np.diag(inv_k)
    if gauge == "triangular":
        one, zero = np.ones_like(t[0]), np.zeros_like(t[0])
        return np.array([[one, zero, zero], [t[6], one, zero], [t[7], t[8], one]]) * inv_k[None, :]
    raise ValueError(f"unknown model {gauge!r}: choose one of {', '.join(GAUGES)}")


def matrices(thetas, gauge: str) -> np.ndarray:
    """``A(θ)`` of each row of ``thetas`` (…, p) in numpy, as one array (…, 3, 3): the same entries as
    :func:`matrix` row by row."""
    t = np.asarray(thetas, dtype=float)
    out = np.zeros(t.shape[:-1] + (3, 3))
    if gauge == "symmetric":
        for col, (i, j) in enumerate(_SYM_INDEX, start=3):
            out[..., i, j] = out[..., j, i] = t[..., col]
        return out
    check_gauge(gauge)
    inv_k = 1.0 / t[..., 3:6]
    for j in range(3):
        out[..., j, j] = inv_k[..., j]
    if gauge == "triangular":
        for col, (i, j) in zip(range(6, 9), ((1, 0), (2, 0), (2, 1))):
            out[..., i, j] = t[..., col] * inv_k[..., j]
    return out


def matrix_derivative(theta, gauge: str) -> np.ndarray:
    """``∂A/∂θ`` (3×3×p) in closed form, numpy: ``A`` is linear in θ (symmetric), or ``M · diag(1/k)``."""
    t = np.asarray(theta, dtype=float)
    p = n_params(gauge)
    out = np.zeros((3, 3, p))
    if gauge == "symmetric":
        for col, (i, j) in enumerate(_SYM_INDEX, start=3):
            out[i, j, col] = out[j, i, col] = 1.0
        return out
    a = matrix(t, gauge, np)
    for j in range(3):  # ∂A[:, j]/∂k_j = −A[:, j] / k_j
        out[:, j, 3 + j] = -a[:, j] / t[3 + j]
    if gauge == "triangular":
        for col, (i, j) in zip(range(6, 9), ((1, 0), (2, 0), (2, 1))):
            out[i, j, col] = 1.0 / t[3 + j]
    return out


def residuals(theta, readings, field, gauge: str, xp=None):
    """Radial residuals ``|A (r_i - b)| - F`` for every reading."""
    xp = xp or _xp(theta)
    a = matrix(theta, gauge, xp)
    c = (readings - theta[None, :3]) @ a.T
    return xp.sqrt(xp.sum(c * c, axis=-1)) - field


def derived(theta, gauge: str, xp=None) -> dict:
    """``offset``, ``scale``, ``misalignment`` and ``matrix`` from ``theta``."""
    xp = xp or _xp(theta)
    a = matrix(theta, gauge, xp)
    diag = xp.diagonal(a)
    scale = 1.0 / diag
    misalignment = a * scale[None, :]
    return {"offset": theta[:3], "scale": scale, "misalignment": misalignment, "matrix": a}


def derived_many(thetas, gauge: str) -> dict:
    """:func:`derived` of each row of ``thetas`` (S, p) in numpy, as stacked arrays (the same numbers)."""
    t = np.asarray(thetas, dtype=float)
    a = matrices(t, gauge)
    scale = 1.0 / np.diagonal(a, axis1=1, axis2=2)
    return {"offset": t[:, :3], "scale": scale, "misalignment": a * scale[:, None, :], "matrix": a}


def derived_flat(theta, gauge: str, xp=None):
    """:func:`derived` as one flat vector (3 + 3 + 9 + 9 = 24), for the delta method."""
    xp = xp or _xp(theta)
    d = derived(theta, gauge, xp)
    return xp.concatenate([d["offset"], d["scale"], d["misalignment"].ravel(), d["matrix"].ravel()])


def unflatten_derived(flat) -> dict:
    flat = np.asarray(flat)
    return {
        "offset": flat[0:3],
        "scale": flat[3:6],
        "misalignment": flat[6:15].reshape(3, 3),
        "matrix": flat[15:24].reshape(3, 3),
    }


def theta_from(offset, a, gauge: str) -> np.ndarray:
    """The parameter vector of ``gauge`` whose ``AᵀA`` equals that of ``a``.

    ``a`` may be any invertible 3×3 matrix (for instance from an algebraic
    ellipsoid fit); only ``AᵀA`` is kept, which is all the data determines.
    For ``diagonal`` the off-diagonal part of ``AᵀA`` is dropped. Raises ``numpy.linalg.LinAlgError``
    for a singular ``a`` in the triangular gauge.
    """
    theta = theta_from_many(np.asarray(offset, dtype=float).reshape(1, 3), np.asarray(a, dtype=float)[None], gauge)[0]
    if theta is None:
        raise np.linalg.LinAlgError("the matrix is singular: AᵀA has no Cholesky factor")
    return theta


def theta_from_many(offsets, matrices, gauge: str) -> list:
    """:func:`theta_from` of each ``(offsets[k], matrices[k])`` (B×3 and B×3×3), computed as one batch
    (a session's numbers are the same in any batch): a list of parameter vectors, None where
    ``matrices[k]`` is singular in the triangular gauge."""
    check_gauge(gauge)
    b = np.asarray(offsets, dtype=float).reshape(-1, 3)
    a = np.asarray(matrices, dtype=float).reshape(-1, 3, 3)
    if not len(b):
        return []
    s = np.swapaxes(a, 1, 2) @ a
    s = 0.5 * (s + np.swapaxes(s, 1, 2))
    if gauge == "diagonal":
        return list(np.concatenate([b, 1.0 / np.sqrt(np.diagonal(s, axis1=1, axis2=2))], axis=1))
    if gauge == "symmetric":
        w, v = np.linalg.eigh(s)
        root = (v * np.sqrt(np.clip(w, 1e-300, None))[:, None, :]) @ np.swapaxes(v, 1, 2)
        rows, cols = zip(*_SYM_INDEX)
        return list(np.concatenate([b, root[:, rows, cols]], axis=1))
    # triangular: S = LᵀL with L lower triangular, via a Cholesky of the reversed matrix.
    p = np.eye(3)[::-1]
    try:
        upper = np.swapaxes(np.linalg.cholesky(p @ s @ p), 1, 2)
    except np.linalg.LinAlgError:  # one is singular: each alone (a batch of one: the same numbers)
        if len(b) == 1:
            return [None]
        return [t for k in range(len(b)) for t in theta_from_many(b[k:k + 1], a[k:k + 1], gauge)]
    low = p @ upper @ p
    k = 1.0 / np.diagonal(low, axis1=1, axis2=2)
    m = low * k[:, None, :]
    return list(np.concatenate([b, k, m[:, [1, 2, 2], [0, 0, 1]]], axis=1))


def apply(readings, offset, a) -> np.ndarray:
    """Calibrated readings ``c_i = A (r_i - b)``, row by row."""
    return (np.asarray(readings, dtype=float) - np.asarray(offset, dtype=float)) @ np.asarray(a, dtype=float).T


def at_reference_temperature(readings, temperature, t: dict) -> np.ndarray:
    """Readings moved to the reference temperature ``T₀`` by the offset slopes of a calibration's
    ``temperature`` section ``t``: ``r − s (T − T₀) [− q (T − T₀)²]`` (:mod:`bayescal.fitting.temperature`)."""
    d = np.asarray(temperature, dtype=float) - t["reference_c"]
    out = np.asarray(readings, dtype=float) - d[:, None] * np.asarray(t["offset_slope"])[None, :]
    if t.get("offset_curvature") is not None:
        out = out - (d * d)[:, None] * np.asarray(t["offset_curvature"])[None, :]
    return out


def _xp(x):
    if isinstance(x, np.ndarray) or np.isscalar(x):
        return np
    import jax.numpy as jnp

    return jnp


def derived_label(key: str, index) -> str:
    """The name of one derived entry in reports, files and limits: ``x-offset``, ``y-scale``,
    ``misalignment zx``."""
    if key == "misalignment":
        i, j = index
        return f"misalignment {AXES[i]}{AXES[j]}"
    i = index[0] if isinstance(index, tuple) else index
    return f"{AXES[i]}-{key}"


@lru_cache(maxsize=None)
def derived_labels(gauge: str) -> tuple[tuple[str, tuple, str], ...]:
    """``(key, index, label)`` of every free derived parameter in the report's order: offsets, scales,
    then the free misalignment entries (a symmetric gauge's couplings once, as the lower entry). Made once a
    gauge (the fleet asks once a session)."""
    out = [("offset", (i,), derived_label("offset", i)) for i in range(3)]
    out += [("scale", (i,), derived_label("scale", i)) for i in range(3)]
    for i, j in FREE_MISALIGNMENT[gauge]:
        if gauge == "symmetric" and i < j:
            continue
        out.append(("misalignment", (i, j), derived_label("misalignment", (i, j))))
    return tuple(out)
