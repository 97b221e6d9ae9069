"""A verdict on every calibration: ``good``, ``limited`` or ``redo``, with the reasons.

Each reason names the check, its number and its threshold. The rules (docs/verdict.md):

``redo`` (``bayescal fit`` writes no calibration and exits 1):

- the fit did not converge;
- the readings show no ellipsoid for their noise (a still or stuck board; checked before the fit,
  :func:`ellipsoid_structure`);
- the residual is far above the noise model: σ above :data:`RESIDUAL_MAX` of the field (between
  ArduPilot's accelerometer tolerance, 3.2 % of g, and its tolerance for internal compasses,
  32 mG of about 500 mG), or, on time-ordered readings, more than :data:`MOTION_RATIO` times the
  sample-to-sample noise (motion or interference dominates);
- the calibration's own uncertainty leaves the field off by more than :data:`FIELD_ERROR_REDO`
  RMS over the sphere (:func:`predicted_field_error`): the data cannot give a calibration.

``limited``: a parameter held by the prior (prior share above ½) or undetermined (sd above 5 % of
the field or scale), coverage below :data:`COVERAGE_MIN`, a predicted field error above
:data:`FIELD_ERROR_LIMITED`, a heading bound above :data:`HEADING_MAX_DEG`, or Laplace intervals that
failed their PSIS check where the bootstrap that should replace them could not be run
(:mod:`bayescal.fitting.bootstrap`).

``good`` otherwise.
"""

from __future__ import annotations

import math

import numpy as np

from bayescal import model as _model
from bayescal.linalg import GRAM_RCOND, column_means, row_norms
from bayescal.medians import median
from bayescal.posterior.summary import derived_batch

RESIDUAL_MAX = 0.05  # σ as a fraction of the field
MOTION_RATIO = 3.0  # σ over the sample-to-sample noise (time-ordered readings only)
TIME_ORDERED = 0.3  # consecutive readings closer than this fraction of the cloud's spread: time-ordered
STILL_MAX = 0.40  # ellipsoid_structure above this: no ellipsoid in the readings (noise around a point: 0.37 to 1.4)
FIELD_ERROR_REDO = 50.0  # percent of the field, RMS over the sphere (25 refused a usable real cap: docs/verdict.md)
FIELD_ERROR_LIMITED = 2.0
COVERAGE_MIN = 0.60
HEADING_MAX_DEG = 2.0
VERDICTS = ("good", "limited", "redo")


def ellipsoid_structure(readings) -> float:
    """How far the cloud is from any ellipsoid, relative to its own size (0 on an ellipsoid).

    The algebraic ellipsoid fit ``xᵀQx + lᵀx = 1`` (nine terms) of the centred, whitened cloud, its
    RMS residual. An ellipsoid (or a piece of one) with noise σ gives about ``2σ/R``; noise
    around a still board gives 0.5 (uniform in a cube) to 1.4 (one noisy axis), whatever its shape,
    because noise has no quadric structure. It does not depend on a fit or on the readings' order.
    """
    r = np.asarray(readings, dtype=float)
    x = r - column_means(r)
    w, v = np.linalg.eigh(x.T @ x / max(len(x) - 1, 1) + 1e-300 * np.eye(3))  # np.cov's, as one product
    if not w.max() > 0:
        return math.inf
    # whitened (every direction of unit variance), an axis a row, so that the design's columns are products of
    # contiguous rows; its least squares by the normal equations, whose residual is n − bᵀc at the solution c
    y = (v / np.sqrt(np.maximum(w, w.max() * 1e-12))).T @ x.T
    design = np.empty((9, len(r)))
    np.multiply(y, y, out=design[:3])
    for row, (i, j) in enumerate(((0, 1), (0, 2), (1, 2)), start=3):
        np.multiply(y[i], y[j], out=design[row])
        design[row] *= 2
    design[6:] = y
    gram, b = design @ design.T, design.sum(axis=1)
    scale = 1.0 / np.sqrt(np.maximum(np.diag(gram), 1e-300))
    eq = gram * scale[:, None] * scale[None, :]  # equilibrated, as lstsq_many judges it
    ev = np.linalg.eigvalsh(eq) if np.all(np.isfinite(eq)) else np.array([0.0, 1.0])
    if not ev[0] > GRAM_RCOND * ev[-1]:  # a degenerate cloud (a line, a plane, one point): the least-norm answer
        coef = np.linalg.lstsq(design.T, np.ones(len(r)), rcond=None)[0]
        res = coef @ design - 1.0
        return float(np.sqrt(np.mean(res * res)))
    coef = scale * np.linalg.solve(eq, scale * b)
    return float(np.sqrt(max(1.0 - float(b @ coef) / len(r), 0.0)))  # |1 − Dc|² = n − bᵀc


def sample_noise(readings) -> tuple[float, bool]:
    """``(noise, time_ordered)``: the sample-to-sample noise per axis (raw units, median over axes) from
    the median absolute first difference, and whether the readings look time-ordered (consecutive
    readings much closer than the cloud's spread), without which the figure means nothing."""
    r = np.asarray(readings, dtype=float)
    if len(r) < 20:
        return math.nan, False
    diff = np.ascontiguousarray(np.diff(r, axis=0).T)  # each axis's differences contiguous: the medians select in cache
    mad = median(np.abs(diff - median(diff, axis=1)[:, None]), axis=1) / 0.6745 / math.sqrt(2)
    noise = float(np.median(mad))
    c = r - column_means(r)
    spread = float(np.sqrt(np.einsum("ij,ij->", c, c) / r.size))  # RMS over the axes of their variances
    return noise, bool(spread > 0 and noise * math.sqrt(2) < TIME_ORDERED * spread)


def _fibonacci(m: int = 200) -> np.ndarray:
    i = np.arange(m) + 0.5
    z = 1 - 2 * i / m
    ph = math.pi * (1 + 5 ** 0.5) * i
    s = np.sqrt(1 - z * z)
    return np.column_stack([s * np.cos(ph), s * np.sin(ph), z])


_SPHERE = _fibonacci()


def predicted_field_error(theta, cov, gauge: str, field: float = 1.0, draws=None) -> float:
    """The calibration's own uncertainty as a field error: RMS over the whole sphere of the sd of ``|c|``, in
    percent of the field (from ``cov`` by the delta method, or from ``draws`` of θ when given).

    Gauge-free (it is the norm that is compared), and it counts the directions the data did not cover:
    the number a user needs before applying the calibration to orientations they did not record.
    """
    theta = np.asarray(theta, dtype=float)
    a = _model.matrix(theta, gauge, np)
    raw = theta[:3] + field * _SPHERE @ np.linalg.inv(a).T
    if draws is not None:
        t = np.asarray(draws, dtype=float)

        mats = derived_batch(t, gauge)["matrix"]
        c = (raw[None, :, :] - t[:, None, :3]) @ np.swapaxes(mats, 1, 2)
        norms = row_norms(c)
        return float(100 * math.sqrt(np.mean(np.var(norms, axis=0))) / field)
    cov = np.asarray(cov, dtype=float)
    if not np.all(np.isfinite(cov)):
        return math.inf
    x = raw - theta[:3]
    c = x @ a.T
    u = c / np.linalg.norm(c, axis=1, keepdims=True)
    # ∂|c|/∂b = −uᵀA, ∂|c|/∂A_jk = u_j x_k, chained through ∂A/∂θ
    da = _model.matrix_derivative(theta, gauge)
    g = np.einsum("nj,nk,jkp->np", u, x, da)
    g[:, :3] -= u @ a
    var = np.einsum("np,pq,nq->n", g, cov, g)
    return float(100 * math.sqrt(max(float(np.mean(var)), 0.0)) / field)


def judge(*, converged: bool, sigma_fraction: float, noise_fraction: float | None, field_error: float,
          held: list, undetermined: list, coverage: float | None, heading_deg: float | None = None,
          laplace: dict | None = None) -> tuple[str, list]:
    """``(verdict, reasons)`` from the checks' numbers (module docstring)."""
    redo, limited = [], []
    if not converged:
        redo.append("fit did not converge: no mode of the posterior was found")
    if math.isfinite(sigma_fraction) and sigma_fraction > RESIDUAL_MAX:
        redo.append(f"residual {100 * sigma_fraction:.2f} % of the field > {100 * RESIDUAL_MAX:.0f} %: "
                    "the readings are far from any ellipsoid (motion, interference or a wrong sensor)")
    if noise_fraction and math.isfinite(noise_fraction) and noise_fraction > 0:
        ratio = sigma_fraction / noise_fraction
        if ratio > MOTION_RATIO:
            redo.append(f"residual {100 * sigma_fraction:.2f} % is {ratio:.1f}x the sample-to-sample noise "
                        f"{100 * noise_fraction:.2f} % (> {MOTION_RATIO:g}x): motion or interference dominates")
    if converged and not field_error <= FIELD_ERROR_REDO:
        redo.append(f"field error {_pct(field_error)} > {FIELD_ERROR_REDO:g} % over the sphere from the calibration's "
                    "own uncertainty: the data cannot give a calibration")
    if held:
        limited.append(f"{', '.join(held)} held by the prior (prior share > 50 %)")
    rest = [u for u in undetermined if u not in held]
    if rest:
        limited.append(f"{', '.join(rest)} undetermined (sd > 5 % of the field or scale)")
    if coverage is not None and coverage < COVERAGE_MIN:
        limited.append(f"coverage {100 * coverage:.0f} % < {100 * COVERAGE_MIN:.0f} %")
    if converged and field_error <= FIELD_ERROR_REDO and field_error > FIELD_ERROR_LIMITED:
        limited.append(f"field error {_pct(field_error)} > {FIELD_ERROR_LIMITED:g} % over the sphere "
                       "(in directions the readings did not cover)")
    if heading_deg is not None and not heading_deg <= HEADING_MAX_DEG:
        limited.append(f"heading bound {heading_deg:.2f} deg > {HEADING_MAX_DEG:g} deg")
    esc = (laplace or {}).get("escalated") or {}
    if esc.get("used") is False:
        limited.append(f"Laplace check: Pareto k {laplace['pareto_k']:.2f} > {laplace['threshold']:g} and only "
                       f"{esc['converged']} of {esc['replicates']} bootstrap refits converged: the standard errors "
                       "may be too small; run --samples N")
    if redo:
        return "redo", redo + limited
    return ("limited", limited) if limited else ("good", [])


def _pct(x: float) -> str:
    return "undetermined" if not math.isfinite(x) else f"{x:.2f} %"
