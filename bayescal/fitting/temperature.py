"""Offsets that follow the board's temperature: ``b(T) = b₀ + s (T − T₀) [+ q (T − T₀)²]``, with a test of
whether they do.

``T₀`` is the session's median temperature, so ``b₀`` is the offset there. For a sensor's readings ``r``
(n×3, the accelerometer's static pose means when it has them) and temperatures ``T``:

1. **Too small a range.** Under :data:`MIN_RANGE_C` between the 2nd and 98th percentiles, the slopes
   are *undetermined* and not fitted: a session that barely warmed cannot tell a drift from noise.
2. **Two least-squares fits of the radial residual** ``|A (r − b(T))| − F`` on the same rows (at most
   :data:`MAX_ROWS`, evenly spaced): without slopes (the null) and with them. Both are solved by
   optimistix's Levenberg–Marquardt in parameters scaled by the point fit's standard errors, starting
   from the point fit.
3. **The slopes' covariance** is the Laplace one of the second fit, ``σ² (JᵀJ)⁻¹ / w``, ``w`` the point fit's
   likelihood weight (below), as the point fit's own covariance is tempered by it.
4. **Significance** is a likelihood-ratio test:
   - the statistic is ``w · n · log(SSR₀ / SSR₁)``, on 3 degrees of freedom (6 with the quadratic term);
   - ``w`` is the point fit's likelihood weight (``quality.likelihood.weight``: below 1 when the residuals are correlated in time), so a correlated session is not over-trusted;
   - ``significant`` is ``p < 0.01``.
5. **Collinear with the orientation.** When the slopes' standard error over the range is more than
   :data:`COLLINEAR` of the field, they are *undetermined*: the temperature followed the orientation
   sequence, and slopes and offsets trade off.

With ``--samples`` the slopes also get a posterior (:mod:`bayescal.fitting.temperature_posterior`).
:func:`bayescal.fitting.entry.fit_with_temperature` runs the steps: when the slopes are significant, it
refits the sensor on ``r − s (T − T₀) [− q (T − T₀)²]`` (:func:`corrected`), so the calibration's offset
is ``b₀``; otherwise the slopes are recorded with ``applied: false`` and the readings are used as they are.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from bayescal import model as _model
from bayescal.posterior.checks import chi2_sf
from bayescal.runtime import jax, jnp

MIN_RANGE_C = 3.0
MAX_ROWS = 20000
COLLINEAR = 0.02  # slope sd × range, as a fraction of the field
SIGNIFICANCE_P = 0.01
MODELS = ("linear", "quadratic")


corrected = _model.at_reference_temperature


@dataclass
class SlopeFit:
    """What the fit with slopes left for the posterior (:mod:`bayescal.fitting.temperature_posterior`): the
    solution ``phi`` in scaled coordinates (θ then the slopes), its Laplace covariance ``cov_phi``, the
    arrays :func:`residuals` takes, the number ``k`` of slope terms, the gauge and the likelihood weight."""

    phi: np.ndarray
    cov_phi: np.ndarray
    arrays: tuple
    k: int
    gauge: str
    weight: float
    n: int


def residuals(phi, arrays, k: int, gauge: str):
    """Radial residuals ``|A (r − b(T))| − F`` at the scaled coordinates ``phi`` (θ = θ₀ + φ·scale, then ``k``
    slope terms); ``arrays`` is ``(r, T − T₀, F, θ₀, scale)``."""
    r, dT, field, theta0, scale = arrays
    p = theta0.shape[0]
    theta = theta0 + phi[:p] * scale[:p]
    slopes = (phi[p:] * scale[p:]).reshape(k, 3)
    shift = sum(slopes[j][None, :] * (dT ** (j + 1))[:, None] for j in range(k)) if k else 0.0
    return _model.residuals(theta, r - shift, field, gauge, jnp)


@partial(jax.jit, static_argnames=("k", "gauge"))
def _solve(phi0, arrays, k: int, gauge: str):
    import optimistix as optx

    fn = lambda phi, a: residuals(phi, a, k, gauge)  # noqa: E731
    sol = optx.least_squares(fn, optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12), phi0, args=arrays,
                             max_steps=200, throw=False)
    res = fn(sol.value, arrays)
    return sol.value, res, jax.jacfwd(fn)(sol.value, arrays)


def fit_slopes(r, temperature, cal, model: str = "linear") -> dict:
    """The ``temperature`` section for the calibration file (see the module docstring); ``cal`` is the
    point fit of ``r`` without slopes (its ``theta``, ``cov``, ``field``, ``model``)."""
    return solve_slopes(r, temperature, cal, model)[0]


def solve_slopes(r, temperature, cal, model: str = "linear") -> tuple[dict, SlopeFit | None]:
    """``(section, fit)``: :func:`fit_slopes`'s section and the :class:`SlopeFit` behind it (None where the
    range was too small to fit the slopes)."""
    if model not in MODELS:
        raise ValueError(f"unknown temperature model {model!r}")
    r = np.asarray(r, dtype=float)
    temp = np.asarray(temperature, dtype=float)
    keep = np.isfinite(temp) & np.all(np.isfinite(r), axis=1)
    r, temp = r[keep], temp[keep]
    lo, hi = np.percentile(temp, [2, 98])
    t0 = float(np.median(temp))
    out = {"model": model, "reference_c": t0, "range_c": [float(temp.min()), float(temp.max())],
           "offset_slope": None, "uncertainty": {"offset_slope": None}, "significant": False, "applied": False,
           "undetermined": []}
    if hi - lo < MIN_RANGE_C:
        out["undetermined"].append(f"the temperature ranged over only {hi - lo:.1f} °C (2nd to 98th percentile): "
                                   f"the offset slopes are undetermined (they need {MIN_RANGE_C:g} °C or more)")
        return out, None
    if len(r) > MAX_ROWS:
        idx = np.linspace(0, len(r) - 1, MAX_ROWS).round().astype(int)
        r, temp = r[idx], temp[idx]
    k = 2 if model == "quadratic" else 1
    theta0 = np.asarray(cal.theta, dtype=float)
    sd = np.sqrt(np.clip(np.diag(np.asarray(cal.cov, dtype=float)), 0, None))
    sd = np.where(np.isfinite(sd) & (sd > 0), sd, 1e-3 * np.maximum(np.abs(theta0), 1.0))
    radius = float(np.mean(np.abs(cal.scale)) * cal.field)
    span = hi - lo
    scale = np.concatenate([sd, np.full(3, 0.01 * radius / span)] + ([np.full(3, 0.01 * radius / span ** 2)] if k == 2 else []))
    dT = temp - t0
    p = len(theta0)
    base = (jnp.asarray(r), jnp.asarray(dT), jnp.asarray(float(cal.field)), jnp.asarray(theta0))
    phi0, res0, _ = _solve(jnp.zeros(p), (*base, jnp.asarray(scale[:p])), 0, cal.model)
    ssr0 = float(np.sum(np.asarray(res0) ** 2))
    phi1, res1, jac = _solve(jnp.concatenate([phi0, jnp.zeros(3 * k)]), (*base, jnp.asarray(scale)), k, cal.model)
    ssr1 = float(np.sum(np.asarray(res1) ** 2))
    n = len(r)
    weight = float(((cal.quality or {}).get("likelihood") or {}).get("weight", 1.0))
    sigma2 = ssr1 / max(n - p - 3 * k, 1)
    jac = np.asarray(jac)
    cov_phi = sigma2 * np.linalg.pinv(jac.T @ jac) / max(weight, 1e-12)  # tempered, as the point fit's covariance is
    cov = cov_phi * np.outer(scale, scale)
    slopes = (np.asarray(phi1)[p:] * scale[p:]).reshape(k, 3)
    slope_sd = np.sqrt(np.clip(np.diag(cov)[p:], 0, None)).reshape(k, 3)
    stat = max(0.0, weight * n * np.log(ssr0 / ssr1)) if ssr1 > 0 else np.inf
    dof = 3 * k
    pval = chi2_sf(stat, dof)
    out.update({"offset_slope": slopes[0].tolist(), "uncertainty": {"offset_slope": slope_sd[0].tolist()},
                "test": {"kind": "likelihood ratio against the model without slopes", "statistic": float(stat),
                         "dof": dof, "p_value": pval, "weight": weight, "rows": n},
                "significant": bool(pval < SIGNIFICANCE_P), "decided_by": "likelihood ratio"})
    if k == 2:
        out["offset_curvature"] = slopes[1].tolist()
        out["uncertainty"]["offset_curvature"] = slope_sd[1].tolist()
    if np.max(slope_sd[0]) * span > COLLINEAR * radius:
        out["undetermined"].append("the temperature followed the orientation sequence: the offset slopes are "
                                   f"undetermined (their sd over the range is {100 * np.max(slope_sd[0]) * span / radius:.1f} "
                                   f"% of the field, above {100 * COLLINEAR:g} %)")
        out["significant"] = False
    arrays = (*base, jnp.asarray(scale))
    return out, SlopeFit(np.asarray(phi1), cov_phi, arrays, k, cal.model, weight, n)
