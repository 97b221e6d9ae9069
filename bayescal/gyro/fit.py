"""The gyroscope's scale and misalignment from the rotations between static poses, as imu_tk estimates
them, with a Laplace covariance.

**Model.** ``ω = M diag(1/k) (r − b)``: ``r`` the raw rate, ``b`` the bias (from the static rows,
:mod:`bayescal.gyro.motions`), ``k`` the scales and ``M`` unit-diagonal and full, its six
off-diagonal terms the gyro axes relative to the accelerometer's calibrated frame.
``θ = (k_x, k_y, k_z, m_xy, m_xz, m_yx, m_yz, m_zx, m_zy)``.

**Integration.** From the last static row before a motion to the first one after it, at the data's
own time stamps ``t_i``: ``R ← R · exp([ω̄_i Δt_i]×)`` with ``ω̄_i = (ω_i + ω_{i+1}) / 2`` and
``Δt_i = t_{i+1} − t_i`` (the midpoint rule on each step, the exact exponential of its rotation
vector). ``R`` takes the board frame after the motion to the frame before it.

**Residual.** The accelerometer, calibrated first (:func:`bayescal.fit` on its static poses), gives
the gravity direction ``g`` at every pose. A motion predicts ``Rᵀ g_before``; the residual is its
difference from ``g_after`` (a 3-vector, two degrees of freedom), divided by the noise ``σ``. ``σ``
is estimated from the data, ``√(Σ|res|² / (2K − 9))``, by a first solve at a nominal 0.01.

**Prior.** Weak Gaussian terms keep an unexcited parameter finite: each scale ``1 ± 0.2``, each
misalignment ``0 ± 0.1`` rad. Where the prior supplies more than half of a parameter's precision
(``var_posterior / var_prior > 0.5``) the parameter is *held by the prior*.

**Solve.** optimistix's Levenberg–Marquardt on the stacked residuals, compiled once per shape (the
motions are padded to one length, and the count and the length to :func:`bayescal.runtime.bucket` sizes:
:func:`padded`). The Laplace covariance is ``(JᵀJ)⁻¹`` at the solution.

**Excitation.** The total turn about each calibrated axis, ``Σ_motions |∫ ω_a dt|``. An axis turned
by less than :data:`MIN_TURN_DEG` in all, or by less than a tenth of the most turned axis, names its
scale undetermined ("no rotation about z between poses: the z scale is undetermined").
"""

from __future__ import annotations

import numpy as np

from bayescal import model as _model
from bayescal.runtime import bucket, jax, jnp
from bayescal.vocabulary import AXES

PRIOR_SCALE_SD = 0.2
PRIOR_MIS_SD = 0.1
HELD_SHARE = 0.5
MIN_TURN_DEG = 90.0
OUTLIER_FACTOR = 5.0
OFF = [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]
UNIT_RAD = {"deg/s": np.pi / 180, "rad/s": 1.0}
LABELS = [f"{a}-scale" for a in AXES] + [f"misalignment {AXES[i]}{AXES[j]}" for i, j in OFF]


def matrix_of(theta, xp=np):
    """``(M, A = M diag(1/k))`` of ``θ``."""
    k = theta[:3]
    rows = [[1.0 if i == j else theta[3 + OFF.index((i, j))] for j in range(3)] for i in range(3)]
    m = xp.stack([xp.stack([xp.asarray(v, dtype=float) for v in r]) for r in rows])
    return m, m / k[None, :]


def _expm(w):
    th2 = jnp.sum(w * w, axis=-1)[..., None, None]
    small = th2 < 1e-12
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    z = jnp.zeros(w.shape[:-1])
    k = jnp.stack([jnp.stack([z, -w[..., 2], w[..., 1]], -1), jnp.stack([w[..., 2], z, -w[..., 0]], -1),
                   jnp.stack([-w[..., 1], w[..., 0], z], -1)], -2)
    return jnp.broadcast_to(jnp.eye(3), k.shape) + a * k + b * (k @ k)


def integrate(theta, rates, dt, bias, unit):
    """The rotation of every motion (K, 3, 3), frame after → frame before (module docstring)."""
    _, a = matrix_of(theta, jnp)
    w = ((rates - bias[None, None, :]) @ a.T) * unit
    steps = 0.5 * (w[:, :-1] + w[:, 1:]) * dt[:, :-1, None]  # (K, L-1, 3)

    def body(r, s):
        return r @ _expm(s), None

    r0 = jnp.broadcast_to(jnp.eye(3), (rates.shape[0], 3, 3))
    out, _ = jax.lax.scan(body, r0, jnp.swapaxes(steps, 0, 1))
    return out


def residuals(theta, args):
    """The stacked residuals: ``args = (rates, dt, bias, unit, g_before, g_after, sigma)``."""
    rates, dt, bias, unit, g0, g1, sigma = args
    r = integrate(theta, rates, dt, bias, unit)
    pred = jnp.einsum("kji,kj->ki", r, g0)  # Rᵀ g_before
    prior = jnp.concatenate([(theta[:3] - 1.0) / PRIOR_SCALE_SD, theta[3:] / PRIOR_MIS_SD])
    return jnp.concatenate([((pred - g1) / sigma).ravel(), prior])


# the residuals and the rotations as one compiled program each (per shape), for the calls outside _solve: run
# op by op, each of their few dozen operations was compiled on its own (and, with the persistent cache on,
# written to it), minutes over a test's sessions
_residuals = jax.jit(residuals)
_integrate = jax.jit(integrate)


@jax.jit
def _solve(theta0, args):
    import optimistix as optx

    sol = optx.least_squares(residuals, optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12), theta0, args=args,
                             max_steps=200, throw=False)
    jac = jax.jacfwd(residuals)(sol.value, args)
    return sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"], jac


MOTIONS_LEAST, LENGTH_LEAST = 16, 64  # the smallest padded motion count and motion length


def padded(rates, dt, g0, g1):
    """The motions padded to :func:`~bayescal.runtime.bucket` sizes, so that sessions of similar size share one
    compiled program (the persistent cache keeps it for the next session). A padded row has no step (``dt`` 0) and a padded
    motion no rate and the same gravity before and after: its rotation is exactly the identity and its
    residual exactly 0 at every θ, so the fit, its Jacobian and its sums are the unpadded ones."""
    k, length = np.shape(dt)
    kp, lp = bucket(k, MOTIONS_LEAST), bucket(length, LENGTH_LEAST)
    rates_p = np.zeros((kp, lp, 3))
    rates_p[:k, :length] = rates
    dt_p = np.zeros((kp, lp))
    dt_p[:k, :length] = dt
    g = np.tile([0.0, 0.0, 1.0], (kp, 1))
    g0_p, g1_p = g.copy(), g.copy()
    g0_p[:k], g1_p[:k] = g0, g1
    return rates_p, dt_p, g0_p, g1_p


def gravity_miss_deg(theta, rates, dt, bias, unit, g0, g1) -> np.ndarray:
    """The angle (°) between the predicted and the measured gravity after each motion."""
    k = len(g0)
    rates, dt, _, _ = padded(rates, dt, g0, g1)
    r = np.asarray(_integrate(jnp.asarray(theta), jnp.asarray(rates), jnp.asarray(dt), jnp.asarray(bias, dtype=float),
                              float(unit)))[:k]
    pred = np.einsum("kji,kj->ki", r, g0)
    cos = np.sum(pred * g1, axis=1) / (np.linalg.norm(pred, axis=1) * np.linalg.norm(g1, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def fit_rotations(rates, dt, bias, unit: float, g0, g1) -> dict:
    """The gyro's ``θ``, its covariance, the noise and the quality (module docstring).

    A motion whose gravity miss after a first solve is over :data:`OUTLIER_FACTOR` times the median
    miss (and over 1°) is left out and named in ``left_out``: a knock, a slip or a gap the time
    stamps do not show would otherwise set the noise of every motion."""
    g0 = g0 / np.linalg.norm(g0, axis=1, keepdims=True)
    g1 = g1 / np.linalg.norm(g1, axis=1, keepdims=True)
    first = _solve_once(rates, dt, bias, unit, g0, g1)
    miss = gravity_miss_deg(first["theta"], rates, dt, bias, unit, g0, g1)
    out = (miss > OUTLIER_FACTOR * np.median(miss)) & (miss > 1.0)
    if out.any():
        keep = ~out
        fit = _solve_once(rates[keep], dt[keep], bias, unit, g0[keep], g1[keep])
    else:
        keep, fit = np.ones(len(g0), bool), first
    fit["left_out"] = [{"motion": int(i), "miss_deg": float(miss[i])} for i in np.flatnonzero(out)]
    fit["kept"] = keep
    raw = gravity_miss_deg(np.concatenate([np.ones(3), np.zeros(6)]), rates[keep], dt[keep], np.zeros(3), unit,
                           g0[keep], g1[keep])
    bias_only = gravity_miss_deg(np.concatenate([np.ones(3), np.zeros(6)]), rates[keep], dt[keep], bias, unit,
                                 g0[keep], g1[keep])
    after = gravity_miss_deg(fit["theta"], rates[keep], dt[keep], bias, unit, g0[keep], g1[keep])
    fit["miss_deg"] = {"raw": _rms(raw), "bias_only": _rms(bias_only), "calibrated": _rms(after)}
    fit["turn_deg"] = excitation_deg(fit["theta"], rates[keep], dt[keep], bias, unit)
    return fit


def _solve_once(rates, dt, bias, unit, g0, g1) -> dict:
    k = len(g0)
    rates, dt, g0, g1 = padded(rates, dt, g0, g1)
    base = (jnp.asarray(rates), jnp.asarray(dt), jnp.asarray(bias, dtype=float), float(unit),
            jnp.asarray(g0), jnp.asarray(g1))
    theta = np.concatenate([np.ones(3), np.zeros(6)])
    sigma = 0.01
    steps = 0
    for _ in range(2):  # the second solve at the noise the first one found
        th, ok, n, jac = _solve(jnp.asarray(theta), (*base, jnp.asarray(sigma)))
        theta, steps = np.asarray(th), steps + int(n)
        data = np.asarray(_residuals(th, (*base, 1.0)))[: 3 * k]
        sigma = float(max(np.sqrt(np.sum(data ** 2) / max(2 * k - 9, 1)), 1e-7))
    jac = np.asarray(jac)
    info = jac.T @ jac
    cov = np.linalg.pinv(info)
    prior_var = np.concatenate([np.full(3, PRIOR_SCALE_SD ** 2), np.full(6, PRIOR_MIS_SD ** 2)])
    share = np.diag(cov) / prior_var
    return {"theta": theta, "cov": cov, "sigma": sigma, "args": (*base, jnp.asarray(sigma)), "jac": jac,
            "converged": bool(ok), "steps": steps, "prior_share": share,
            "held": [LABELS[i] for i in range(9) if share[i] > HELD_SHARE]}


def with_accel_uncertainty(fit: dict, accel_cal, before_raw, after_raw) -> np.ndarray:
    """The gyro covariance with the accelerometer calibration's own uncertainty carried in.

    The gravity directions come from the accelerometer's fit, whose error is shared by every motion,
    so the Laplace covariance of the second step alone is too narrow (the two-step estimator of
    Murphy and Topel, 1985). With ``J_g = ∂res/∂θ_g`` and ``J_a = ∂res/∂θ_a`` (central differences over
    the accelerometer's parameters), ``θ_g`` moves by ``S = −(J_gᵀJ_g)⁻¹ J_gᵀ J_a`` per unit of ``θ_a``,
    and ``cov_g + S cov_a Sᵀ`` is the covariance of both steps."""
    args = fit["args"]
    theta_a = np.asarray(accel_cal.theta, dtype=float)
    cov_a = np.asarray(accel_cal.cov, dtype=float)
    if not np.all(np.isfinite(cov_a)):
        return fit["cov"]
    th = jnp.asarray(fit["theta"])

    def res(ta):
        off, a = ta[:3], _model.matrix(ta, accel_cal.model, np)
        g0, g1 = (np.asarray(before_raw) - off) @ a.T, (np.asarray(after_raw) - off) @ a.T
        g0, g1 = (g / np.linalg.norm(g, axis=1, keepdims=True) for g in (g0, g1))
        _, _, g0, g1 = padded(np.zeros((len(g0), 1, 3)), np.zeros((len(g0), 1)), g0, g1)  # as fit["args"] are
        return np.asarray(_residuals(th, (*args[:4], jnp.asarray(g0), jnp.asarray(g1), args[6])))

    cols = []
    for j in range(len(theta_a)):
        h = 1e-6 * max(1.0, abs(theta_a[j]))
        up, dn = theta_a.copy(), theta_a.copy()
        up[j] += h
        dn[j] -= h
        cols.append((res(up) - res(dn)) / (2 * h))
    ja = np.stack(cols, axis=1)
    jg = np.asarray(fit["jac"])
    s = -fit["cov"] @ jg.T @ ja
    return fit["cov"] + s @ cov_a @ s.T


def excitation_deg(theta, rates, dt, bias, unit) -> np.ndarray:
    """The total turn (°) about each calibrated axis over every motion."""
    _, a = matrix_of(np.asarray(theta))
    w = ((np.asarray(rates) - bias) @ a.T) * unit
    steps = 0.5 * (w[:, :-1] + w[:, 1:]) * np.asarray(dt)[:, :-1, None]
    return np.degrees(np.abs(steps.sum(axis=1)).sum(axis=0))


def undetermined(turn_deg) -> list[str]:
    """The axes whose scale the motions leave undetermined, with the reason (module docstring)."""
    turn = np.asarray(turn_deg, dtype=float)
    out = []
    for i, a in enumerate(AXES):
        if turn[i] < MIN_TURN_DEG or turn[i] < 0.1 * turn.max():
            out.append(f"no rotation about {a} between poses: the {a} scale is undetermined "
                       f"({turn[i]:.0f}° turned about {a} in all)")
    return out


def derived_uncertainty(theta, cov) -> dict:
    """Standard errors of ``scale``, ``misalignment`` and ``matrix`` by the delta method (central differences)."""
    theta = np.asarray(theta, dtype=float)

    def flat(t):
        m, a = matrix_of(t)
        return np.concatenate([t[:3], m.ravel(), a.ravel()])

    cols = []
    for j in range(9):
        h = 1e-6
        up, dn = theta.copy(), theta.copy()
        up[j] += h
        dn[j] -= h
        cols.append((flat(up) - flat(dn)) / (2 * h))
    g = np.stack(cols, axis=1)
    sd = np.sqrt(np.clip(np.einsum("ia,ab,ib->i", g, cov, g), 0, None))
    return {"scale": sd[:3], "misalignment": sd[3:12].reshape(3, 3), "matrix": sd[12:].reshape(3, 3)}


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))
