"""Closed-form starts: the paper's OLS (eqs. 2–4), a general algebraic ellipsoid fit, a sphere fit.

All three are linear least squares, fast and deterministic. They serve as
starting points for the nonlinear fit in :mod:`bayescal.fitting.nlls`.
"""

from __future__ import annotations

import numpy as np

from bayescal.model import theta_from
from bayescal.readings.sphere_coverage import sphere_fit


def paper_ols(readings, field: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The paper's calibration, exactly as written: returns ``(offset, A)``, ``A`` diagonal.

    1. Centre the cloud by its mean (eq. 2): ``b = mean(r)``, ``X = r − b``.
    2. Least squares for the semi-axes (eqs. 3–4): with rows ``(x², y², z²)`` and
       ``Y = 1``, ``g = (XᵀX)⁻¹ XᵀY = (1/a², 1/b², 1/c²)``.
    3. ``A = F · diag(1/a, 1/b, 1/c)``, so a reading on the ellipsoid maps to ``|c| = F``.

    Assumptions, stated because they decide when this is good:

    - the ellipsoid's axes are the sensor axes (no misalignment, no rotated soft iron);
    - the points cover the ellipsoid evenly, so that their mean is its centre.
      Under partial coverage (a cap, a band of headings) the mean is pulled
      toward the covered side and every parameter is biased;
    - the noise is small against the semi-axes.

    Raises ``ValueError`` when a solved ``1/a²`` is not positive (the cloud is not
    an axis-aligned ellipsoid around its mean).
    """
    r = np.asarray(readings, dtype=float)
    b = r.mean(axis=0)
    return _paper(r - b, b, field)


def _paper(x, b, field):
    """:func:`paper_ols` of the readings ``x + b`` centred by their mean ``b``."""
    g, *_ = np.linalg.lstsq(x * x, np.ones(len(x)), rcond=None)
    if not np.all(g > 0):
        raise ValueError("the paper's OLS found a non-positive 1/a²: the cloud is not an axis-aligned ellipsoid around its mean")
    return b, field * np.diag(np.sqrt(g))


def algebraic_fit(readings, field: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """General 9-term quadric ``xᵀQx + 2vᵀx = 1``, solved by least squares: returns ``(offset, A)``.

    The centre is ``−Q⁻¹v`` and ``AᵀA = F² Q / (1 + x₀ᵀQx₀)``; ``A`` is returned as
    the symmetric square root. The fit runs on data centred and scaled by its
    spread, for conditioning. Raises ``ValueError`` when the quadric is not an
    ellipsoid (Q not positive definite), as with very partial coverage.
    """
    r = np.asarray(readings, dtype=float)
    mu = r.mean(axis=0)
    x = r - mu
    s = float(np.sqrt(np.mean(np.sum(x * x, axis=1)))) or 1.0
    return _algebraic(x / s, mu, s, field)


def _algebraic(scaled, mu, s, field):
    """:func:`algebraic_fit` of the readings ``mu + s · scaled`` (centred by their mean, scaled by their spread)."""
    x, y, z = scaled.T
    design = np.empty((len(scaled), 9))
    design[:, 0], design[:, 1], design[:, 2] = x * x, y * y, z * z
    design[:, 3], design[:, 4], design[:, 5] = 2 * y * z, 2 * x * z, 2 * x * y
    design[:, 6:] = 2 * scaled
    p, *_ = np.linalg.lstsq(design, np.ones(len(scaled)), rcond=None)
    q = np.array([[p[0], p[5], p[4]], [p[5], p[1], p[3]], [p[4], p[3], p[2]]])
    v = p[6:9]
    try:
        x0 = -np.linalg.solve(q, v)
    except np.linalg.LinAlgError as e:
        raise ValueError("the algebraic fit is singular") from e
    gain = 1.0 + x0 @ q @ x0
    w, vec = np.linalg.eigh(q / gain)
    if not np.all(w > 0) or not np.isfinite(gain):
        raise ValueError("the algebraic fit is not an ellipsoid (the data may cover too little of the sphere)")
    root = (vec * np.sqrt(w)) @ vec.T
    return mu + s * x0, field * root / s


def sphere_residual_percent(readings, sphere=None) -> float:
    """The raw cloud's spread about its best sphere, ``100 · std(|r − c| − R) / R`` (``sphere``: its
    ``(centre, radius)`` from :func:`bayescal.readings.sphere_coverage.sphere_fit`, when already fitted)."""
    centre, radius = sphere_fit(readings) if sphere is None else sphere
    d = np.linalg.norm(np.asarray(readings, dtype=float) - centre, axis=1)
    return float(100.0 * np.std(d - radius) / radius) if radius > 0 else float("nan")


def closed_form_starts(r, field, gauge, sphere=None, norm=None):
    """``(name, theta)`` starting points in the order tried: the paper's OLS, the algebraic fit, a sphere
    (each in the parameters of ``gauge``); a start that cannot be computed is left out. ``sphere``: the
    ``(centre, radius)`` of :func:`bayescal.readings.sphere_coverage.sphere_fit` when already fitted;
    ``norm``: the readings' :class:`bayescal.fitting.nlls.Normaliser` (mean and spread) when already
    computed. The fits share one centring: each start is what :func:`paper_ols` and
    :func:`algebraic_fit` return, to the bit."""

    r = np.asarray(r, dtype=float)
    mu = r.mean(axis=0) if norm is None else norm.mu
    x = r - mu
    try:
        b, a = _paper(x, mu, field)
        yield "paper", theta_from(b, a, gauge)
    except (ValueError, np.linalg.LinAlgError):
        pass
    try:
        s = (float(np.sqrt(np.mean(np.sum(x * x, axis=1)))) or 1.0) if norm is None else norm.s
        b, a = _algebraic(x / s, mu, s, field)
        yield "algebraic", theta_from(b, a, gauge)
    except (ValueError, np.linalg.LinAlgError):
        pass
    try:
        c, radius = sphere_fit(r) if sphere is None else sphere
    except (ValueError, np.linalg.LinAlgError):
        return
    yield "sphere", theta_from(c, np.eye(3) * field / max(radius, 1e-300), gauge)
