"""The gyro bias that follows the board's temperature: ``b(T) = b₀ + s (T − T₀) [+ q (T − T₀)²]``, with a test of
whether it does (``fit --sensor imu`` on a file with a temperature column; docs/temperature.md).

The bias is what the gyroscope reads at rest, so its slopes come from the static rows alone, one
point per static interval (the initial still period and every pause): the interval's mean rate
``m_k`` at its mean temperature ``T_k``, weighted by its ``n_k`` rows. ``T₀`` is the session's median
temperature, as for the accelerometer and the magnetometer (:mod:`bayescal.fitting.temperature`).

1. **Too small a range.** Under :data:`~bayescal.fitting.temperature.MIN_RANGE_C` between the 2nd and
   98th percentiles of the rows' temperatures, or fewer than :data:`MIN_INTERVALS` intervals, the
   slopes are *undetermined* and not fitted.
2. **Two weighted least-squares fits per axis** of the interval means: a constant bias (the null), and
   the bias with slopes. The noise is the scatter of the interval means about each fit, not the
   within-interval noise, so a bias that wanders for other reasons is not taken for a temperature
   drift. The slopes' standard errors are ``σ² (XᵀWX)⁻¹`` of the second fit.
3. **Significance** is a likelihood-ratio test of the same kind as the other sensors':
   ``ν Σ_axes log(SSR₀ / SSR₁)`` on 3 degrees of freedom (6 with the quadratic term), with ``ν = K − 1 − k``
   the residual degrees of freedom of the fit with slopes (``K`` intervals, ``k`` slope terms) in place of
   ``K``, which over-states the statistic for a few dozen intervals; ``significant`` is ``p < 0.01``.
4. **Applying them.** When the drift is significant, the caller moves the gyro rows to ``T₀``
   (:func:`bayescal.fitting.temperature.corrected`) before the bias, its drift test and the rotation
   fit: the calibration's offset is then ``b₀``, with ``applied: true``.
"""

from __future__ import annotations

import numpy as np

from bayescal.fitting.temperature import MIN_RANGE_C, MODELS, SIGNIFICANCE_P
from bayescal.posterior.checks import chi2_sf

MIN_INTERVALS = 6


def bias_slopes(gyro, temperature, intervals, model: str = "linear") -> dict:
    """The gyroscope's ``temperature`` section (see the module docstring); ``intervals`` the static ones
    [(start, stop)] in the rows of ``gyro`` and ``temperature`` (°C)."""
    if model not in MODELS:
        raise ValueError(f"unknown temperature model {model!r}")
    gyro = np.asarray(gyro, dtype=float)
    temp = np.asarray(temperature, dtype=float)
    finite = temp[np.isfinite(temp)]
    lo, hi = np.percentile(finite, [2, 98])
    t0 = float(np.median(finite))
    out = {"model": model, "reference_c": t0, "range_c": [float(finite.min()), float(finite.max())],
           "offset_slope": None, "uncertainty": {"offset_slope": None}, "significant": False, "applied": False,
           "undetermined": []}
    segs = [(a, b) for a, b in intervals if b - a >= 2 and np.any(np.isfinite(temp[a:b]))]
    k = 2 if model == "quadratic" else 1
    if hi - lo < MIN_RANGE_C:
        out["undetermined"].append(f"the temperature ranged over only {hi - lo:.1f} °C (2nd to 98th percentile): "
                                   f"the gyro bias slopes are undetermined (they need {MIN_RANGE_C:g} °C or more)")
        return out
    if len(segs) < max(MIN_INTERVALS, k + 3):
        out["undetermined"].append(f"{len(segs)} static intervals: the gyro bias slopes are undetermined (they need "
                                   f"{max(MIN_INTERVALS, k + 3)} or more)")
        return out
    n = np.array([b - a for a, b in segs], dtype=float)
    means = np.array([gyro[a:b].mean(axis=0) for a, b in segs])
    dT = np.array([np.nanmean(temp[a:b]) for a, b in segs]) - t0
    w = n / n.mean()
    x = np.column_stack([np.ones_like(dT)] + [dT ** (j + 1) for j in range(k)])
    sw = np.sqrt(w)[:, None]
    coef, *_ = np.linalg.lstsq(x * sw, means * sw, rcond=None)  # (1 + k, 3)
    ssr1 = np.sum(w[:, None] * (means - x @ coef) ** 2, axis=0)
    b0 = (w[:, None] * means).sum(axis=0) / w.sum()
    ssr0 = np.sum(w[:, None] * (means - b0) ** 2, axis=0)
    nu = len(segs) - 1 - k
    sigma2 = ssr1 / nu
    xtwx_inv = np.linalg.inv((x * w[:, None]).T @ x)
    sd = np.sqrt(np.outer(np.diag(xtwx_inv)[1:], sigma2))  # (k, 3)
    with np.errstate(divide="ignore"):
        stat = float(np.sum(nu * np.log(ssr0 / ssr1))) if np.all(ssr1 > 0) else np.inf
    pval = chi2_sf(max(stat, 0.0), 3 * k)
    out.update({"offset_slope": coef[1].tolist(), "uncertainty": {"offset_slope": sd[0].tolist()},
                "test": {"kind": "likelihood ratio against a constant bias, on the static intervals' means",
                         "statistic": stat, "dof": 3 * k, "p_value": pval, "intervals": len(segs),
                         "residual_dof": nu},
                "significant": bool(pval < SIGNIFICANCE_P), "decided_by": "likelihood ratio"})
    if k == 2:
        out["offset_curvature"] = coef[2].tolist()
        out["uncertainty"]["offset_curvature"] = sd[1].tolist()
    return out
