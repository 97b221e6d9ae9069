"""Closed-form starts: the paper's OLS (eqs. 2–4), a general algebraic ellipsoid fit, a sphere fit.

All three are linear least squares, fast and deterministic. They serve as
starting points for the nonlinear fit in :mod:`bayescal.fitting.nlls`. Each is computed for a
batch of sessions at once (:func:`closed_form_starts_many`, sessions of one length stacked, the least
squares by :func:`bayescal.linalg.lstsq_many`); one session is a batch of one, so a session's starts
are the same to the bit alone as in a tray.
"""

from __future__ import annotations

import numpy as np

from bayescal.linalg import column_means, lstsq_many, row_norms, row_squares
from bayescal.model import theta_from_many
from bayescal.readings.sphere_coverage import sphere_fit, sphere_fit_many

STARTS = ("paper", "algebraic", "sphere")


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
    b = column_means(r)
    (b, a), = _paper((r - b)[None], b[None], field)
    if a is None:
        raise ValueError("the paper's OLS found a non-positive 1/a²: the cloud is not an axis-aligned ellipsoid around its mean")
    return b, a


def _paper(x, b, field):
    """``[(offset, A) or (offset, None)]``: :func:`paper_ols` of each session ``x[k] + b[k]`` (``x`` B×n×3,
    centred by the means ``b``); None where a solved ``1/a²`` is not positive."""
    g = lstsq_many(x * x, np.ones(x.shape[:2]))
    ok = np.all(g > 0, axis=1)
    return [(bk, field * np.diag(np.sqrt(gk)) if good else None) for bk, gk, good in zip(b, g, ok)]


def algebraic_fit(readings, field: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """General 9-term quadric ``xᵀQx + 2vᵀx = 1``, solved by least squares: returns ``(offset, A)``.

    The centre is ``−Q⁻¹v`` and ``AᵀA = F² Q / (1 + x₀ᵀQx₀)``; ``A`` is returned as
    the symmetric square root. The fit runs on data centred and scaled by its
    spread, for conditioning. Raises ``ValueError`` when the quadric is not an
    ellipsoid (Q not positive definite), as with very partial coverage.
    """
    r = np.asarray(readings, dtype=float)
    mu = column_means(r)
    x = r - mu
    s = float(np.sqrt(np.mean(row_squares(x)))) or 1.0
    ((b, a),), _ = _algebraic((x / s)[None], mu[None], np.array([s]), field)
    if a is None:
        raise ValueError("the algebraic fit is not an ellipsoid (the data may cover too little of the sphere)")
    return b, a


def _algebraic(scaled, mu, s, field):
    """``([(offset, A) or (None, None)], rms)``: :func:`algebraic_fit` of each session ``mu[k] + s[k] · scaled[k]``
    (``scaled`` B×n×3, centred by the means and scaled by the spreads), None where it is no ellipsoid; ``rms`` (B,)
    the RMS residual of each quadric's equation, :func:`bayescal.fitting.verdict.ellipsoid_structure` to rounding
    (the same least squares: its design spans the same columns, whitened there and scaled here)."""
    x, y, z = scaled[..., 0], scaled[..., 1], scaled[..., 2]
    design = np.empty(scaled.shape[:2] + (9,))
    design[..., 0], design[..., 1], design[..., 2] = x * x, y * y, z * z
    design[..., 3], design[..., 4], design[..., 5] = 2 * y * z, 2 * x * z, 2 * x * y
    design[..., 6:] = 2 * scaled
    p = lstsq_many(design, np.ones(scaled.shape[:2]))
    res = (design @ p[:, :, None])[..., 0] - 1.0
    rms = np.sqrt(np.mean(res * res, axis=1))
    q = p[:, [[0, 5, 4], [5, 1, 3], [4, 3, 2]]]
    v = p[:, 6:9]
    finite = np.all(np.isfinite(p), axis=1) & (np.abs(np.linalg.det(np.where(np.isfinite(q), q, 0.0))) > 0)
    q_ok = np.where(finite[:, None, None], q, np.eye(3))
    x0 = -np.linalg.solve(q_ok, np.where(finite[:, None], v, 0.0)[..., None])[..., 0]
    gain = 1.0 + np.einsum("bi,bij,bj->b", x0, q_ok, x0)
    finite &= np.isfinite(gain) & (gain != 0)  # a near-singular q can send the centre off to infinity
    scaled_q = q_ok / np.where(finite, gain, 1.0)[:, None, None]
    w, vec = np.linalg.eigh(np.where(finite[:, None, None], scaled_q, np.eye(3)))
    good = finite & np.all(w > 0, axis=1)
    root = (vec * np.sqrt(np.where(good[:, None], w, 1.0))[:, None, :]) @ np.swapaxes(vec, 1, 2)
    return [(mu[k] + s[k] * x0[k], field * root[k] / s[k]) if good[k] else (None, None) for k in range(len(good))], rms


def sphere_residual_percent(readings, sphere=None) -> float:
    """The raw cloud's spread about its best sphere, ``100 · std(|r − c| − R) / R`` (``sphere``: its
    ``(centre, radius)`` from :func:`bayescal.readings.sphere_coverage.sphere_fit`, when already fitted)."""
    centre, radius = sphere_fit(readings) if sphere is None else sphere
    d = row_norms(np.asarray(readings, dtype=float) - centre)
    return float(100.0 * np.std(d - radius) / radius) if radius > 0 else float("nan")


def closed_form_starts(r, field, gauge, sphere=None, norm=None) -> list:
    """``[(name, theta)]``, the starting points in the order tried: the paper's OLS, the algebraic fit, a
    sphere (each in the parameters of ``gauge``); a start that cannot be computed is left out. ``sphere``:
    the ``(centre, radius)`` of :func:`bayescal.readings.sphere_coverage.sphere_fit` when already fitted;
    ``norm``: the readings' :class:`bayescal.fitting.nlls.Normaliser` (mean and spread) when already
    computed. One session of :func:`closed_form_starts_many`; each start is what :func:`paper_ols`,
    :func:`algebraic_fit` and ``sphere_fit`` return, to the bit."""
    return closed_form_starts_many([r], field, gauge, [sphere], [norm])[0]


def closed_form_starts_many(rs, field, gauge, spheres=None, norms=None, structure: bool = False):
    """:func:`closed_form_starts` of each session of ``rs`` (``spheres`` and ``norms`` one per session or
    None), sessions of one length solved as one batch. With ``structure``, ``(starts, structures)``: each session's
    :func:`bayescal.fitting.verdict.ellipsoid_structure` too, to rounding, from the algebraic start's least squares
    (the fleet's still-board check, at no cost: computed again, batched, it took 44–83 ms for 1 000 sessions × 500
    rows)."""
    rs = [np.asarray(r, dtype=float) for r in rs]
    spheres = [None] * len(rs) if spheres is None else list(spheres)
    norms = [None] * len(rs) if norms is None else list(norms)
    out = [None] * len(rs)
    structures = np.full(len(rs), np.nan)
    groups: dict = {}
    for k, r in enumerate(rs):
        groups.setdefault(r.shape, []).append(k)
    for idx in groups.values():
        mu = np.stack([column_means(rs[k]) if norms[k] is None else norms[k].mu for k in idx])
        x = np.stack([rs[k] for k in idx]) - mu[:, None, :]
        s = np.array([(float(np.sqrt(np.mean(row_squares(xk)))) or 1.0) if norms[k] is None else norms[k].s
                      for k, xk in zip(idx, x)])
        paper = _paper(x, mu, field)
        algebraic, structures[idx] = _algebraic(x / s[:, None, None], mu, s, field)
        need = [k for k in idx if spheres[k] is None]
        fitted = dict(zip(need, sphere_fit_many([rs[k] for k in need])))
        sphere = [spheres[k] if spheres[k] is not None else fitted[k] for k in idx]
        eye = np.eye(3)
        sphere = [(c, field * eye / max(radius, 1e-300)) if c is not None else (None, None) for c, radius in sphere]
        found = [(name, pos, b, a) for pos in range(len(idx))
                 for name, (b, a) in zip(STARTS, (paper[pos], algebraic[pos], sphere[pos])) if a is not None]
        thetas = theta_from_many(np.array([f[2] for f in found]).reshape(-1, 3),
                                 np.array([f[3] for f in found]).reshape(-1, 3, 3), gauge)
        for k in idx:
            out[k] = []
        for (name, pos, _, _), theta in zip(found, thetas):
            if theta is not None:  # its matrix has no Cholesky factor in this gauge: left out, like any failed start
                out[idx[pos]].append((name, theta))
    return (out, structures) if structure else out
