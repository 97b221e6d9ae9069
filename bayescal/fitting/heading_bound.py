"""The compass heading error that a magnetometer calibration's own parameter uncertainty causes.

``heading_error_deg(theta, cov, gauge)`` is a 95 % bound, in degrees, on the
heading error of a level compass calibrated with ``theta`` when the only error is
the uncertainty of ``theta`` itself (covariance ``cov``): the board is held level
and turned through ``headings`` equally spaced headings at the local dip
(default 60°), the parameter covariance is propagated to each heading by the
delta method, and the bound is ``1.96 ×`` the largest standard deviation.

Convention (NED body frame: x forward, y right, z down; heading ψ clockwise from
magnetic north seen from above):

- the true field in the body frame at heading ψ is
  ``h(ψ) = F · (cos I cos ψ, −cos I sin ψ, sin I)`` (``I`` = dip, positive down);
- the raw reading there, taking the estimated calibration as the truth, is
  ``r(ψ) = b̂ + Â⁻¹ h(ψ)``;
- the heading a calibration ``θ`` gives for it is ``atan2(−c_y, c_x)`` of
  ``c = A(θ) (r(ψ) − b(θ))`` (level board: no tilt compensation). At ``θ = θ̂``
  this is ψ itself.

``ψ(θ)`` is linearised at ``θ̂`` (``g(ψ) = ∂ψ/∂θ``, by :func:`jax.jacfwd`) and
``sd(ψ) = sqrt(g(ψ)ᵀ Σ g(ψ))``. The gauge (``symmetric``, ``triangular``,
``diagonal``, see :mod:`bayescal.model`) fixes the frame rotation that the data
cannot see, so the heading error is that of the calibration as applied.
A parameter with infinite variance makes the bound infinite unless no heading
depends on it (in ``diagonal``, for instance, the z offset and scale do not
enter a level heading).

:func:`heading_error_from_draws` gives the same bound from posterior draws: the
95th percentile over draws of ``|heading error|`` at the worst heading (for a
Gaussian posterior the 95th percentile of ``|error|`` is ``1.96 σ``).

The jitted kernels compile once per gauge and shape (and, with the persistent cache on, are
traced once per machine: :func:`bayescal.runtime.traced_once`).
"""

from __future__ import annotations

import numpy as np

from bayescal import model as _model
from bayescal.runtime import jax, jnp, traced_once

_KERNELS: dict = {}


def _kernels():
    """The jitted kernels, built on first use (imports jax with float64 on)."""
    if _KERNELS:
        return _KERNELS


    def raw_at(theta_hat, field, dip, psi, gauge):
        """``r(ψ) = b̂ + Â⁻¹ h(ψ)`` for every ψ (H×3)."""
        ci, si = jnp.cos(dip), jnp.sin(dip)
        h = field * jnp.stack([ci * jnp.cos(psi), -ci * jnp.sin(psi), si * jnp.ones_like(psi)], axis=1)
        a_hat = _model.matrix(theta_hat, gauge, jnp)
        return theta_hat[None, :3] + jnp.linalg.solve(a_hat, h.T).T

    def heading_of(theta, r, gauge):
        """Level heading (radians) of raw readings ``r`` (H×3) under calibration ``theta``."""
        a = _model.matrix(theta, gauge, jnp)
        c = (r - theta[None, :3]) @ a.T
        return jnp.arctan2(-c[:, 1], c[:, 0])

    def jacobian(theta_hat, field, dip, psi, gauge):
        r = raw_at(theta_hat, field, dip, psi, gauge)
        return jax.jacfwd(lambda t: heading_of(t, r, gauge))(theta_hat)  # H × p

    def draw_errors(thetas, theta_hat, field, dip, psi, gauge):
        r = raw_at(theta_hat, field, dip, psi, gauge)
        psi_hat = heading_of(theta_hat, r, gauge)  # = ψ up to rounding
        err = jax.vmap(lambda t: heading_of(t, r, gauge))(thetas) - psi_hat[None, :]
        return jnp.mod(err + jnp.pi, 2 * jnp.pi) - jnp.pi  # S × H, wrapped to [−π, π)

    # traced once per machine where the persistent cache is on (the CLI), as the fit's own programs
    _KERNELS["jacobian"] = traced_once(jax.jit(jacobian, static_argnames="gauge"), "heading_jacobian")
    _KERNELS["draw_errors"] = traced_once(jax.jit(draw_errors, static_argnames="gauge"), "heading_draw_errors")
    return _KERNELS


def _check(theta, gauge: str, field: float, dip_deg: float, headings: int):
    _model.check_gauge(gauge)
    theta = np.asarray(theta, dtype=float).reshape(-1)
    p = _model.n_params(gauge)
    if theta.shape != (p,):
        raise ValueError(f"theta has {theta.size} entries; gauge {gauge!r} has {p}")
    if not np.all(np.isfinite(theta)):
        raise ValueError("theta must be finite")
    if not (np.isfinite(field) and field > 0):
        raise ValueError(f"field must be a positive number, got {field!r}")
    if not (np.isfinite(dip_deg) and abs(dip_deg) < 90.0):
        raise ValueError(f"dip_deg must lie strictly between -90 and 90 (a vertical field has no heading), got {dip_deg!r}")
    if int(headings) != headings or headings < 1:
        raise ValueError(f"headings must be a positive whole number, got {headings!r}")
    psi = 2.0 * np.pi * np.arange(int(headings)) / int(headings)
    return theta, psi


def heading_jacobian(theta, gauge: str, field: float = 1.0, dip_deg: float = 60.0, headings: int = 72):
    """``g = ∂ψ/∂θ`` (radians per parameter unit) at ``θ̂ = theta`` for the level headings
    ``ψ_k = 360° k / headings``: returns ``(psi_deg, g)`` with ``g`` of shape ``headings × p``."""
    theta, psi = _check(theta, gauge, field, dip_deg, headings)
    g = _kernels()["jacobian"](theta, float(field), np.deg2rad(float(dip_deg)), psi, gauge=gauge)
    return np.rad2deg(psi), np.asarray(g)


def heading_error_deg(theta, cov, gauge: str, field: float = 1.0, dip_deg: float = 60.0,
                      headings: int = 72) -> float:
    """95 % bound (degrees) on the level compass heading error caused by the uncertainty ``cov``
    (p×p, sensor units, may hold inf) of the calibration ``theta`` in ``gauge``: ``1.96 ×`` the
    largest delta-method sd over ``headings`` headings at dip ``dip_deg``. See the module docstring."""
    _, g = heading_jacobian(theta, gauge, field, dip_deg, headings)
    p = g.shape[1]
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (p, p):
        raise ValueError(f"cov must be {p}×{p} for gauge {gauge!r}, got shape {cov.shape}")
    bad = ~np.isfinite(np.diag(cov)) | np.any(~np.isfinite(cov), axis=1)
    scale = np.max(np.abs(g), axis=0, initial=0.0)
    if np.any(bad & (scale > 1e-12 * max(float(np.max(scale, initial=0.0)), 1e-300))):
        return float("inf")
    finite = np.where(bad[:, None] | bad[None, :], 0.0, cov)
    var = np.einsum("ha,ab,hb->h", g, finite, g)
    sd = np.sqrt(np.clip(var, 0.0, None))
    return float(1.96 * np.rad2deg(np.max(sd)))


def heading_errors_of_draws(thetas, theta, gauge: str, field: float = 1.0, dip_deg: float = 60.0,
                            headings: int = 72):
    """Signed heading errors (degrees, wrapped to [−180, 180)) of each draw in ``thetas`` (S×p) against
    ``theta`` at the level headings: ``(psi_deg, errors)`` with ``errors`` of shape ``S × headings``."""
    theta, psi = _check(theta, gauge, field, dip_deg, headings)
    thetas = np.asarray(thetas, dtype=float)
    if thetas.ndim != 2 or thetas.shape[1] != theta.size or len(thetas) == 0:
        raise ValueError(f"thetas must be (S, {theta.size}) with S ≥ 1, got shape {thetas.shape}")
    err = _kernels()["draw_errors"](thetas, theta, float(field), np.deg2rad(float(dip_deg)), psi, gauge=gauge)
    return np.rad2deg(psi), np.rad2deg(np.asarray(err))


def heading_error_from_draws(thetas, theta, gauge: str, field: float = 1.0, dip_deg: float = 60.0,
                             headings: int = 72) -> float:
    """The bound of :func:`heading_error_deg` from posterior draws ``thetas`` (S×p): the 95th percentile
    over draws of ``|heading error|`` against ``theta`` at the worst heading, in degrees. Draws that are
    not finite (or a non-finite error) give inf."""
    thetas = np.asarray(thetas, dtype=float)
    if not np.all(np.isfinite(thetas)):
        return float("inf")
    _, err = heading_errors_of_draws(thetas, theta, gauge, field, dip_deg, headings)
    if not np.all(np.isfinite(err)):
        return float("inf")
    return float(np.max(np.percentile(np.abs(err), 95.0, axis=0)))
