"""The Cramér–Rao bound for the 9 calibration parameters, each sample's true direction a nuisance.

Model of a session: ``r_i = b + A(θ)⁻¹ F v_i + ε_i`` with ``ε_i ~ N(0, σ² I₃)`` on the raw
readings, θ the 9 parameters (triangular gauge, gauge-invariant: see :mod:`benchmarks.common`)
and ``v_i`` the unknown unit direction of sample i, two nuisance angles each
(``v_i(α) = normalise(u_i + α₁ e₁ + α₂ e₂)`` around the true ``u_i``, with ``e₁, e₂`` a tangent
basis: no pole singularity). The Fisher information of the whole problem, 9 + 2n parameters, is
``JᵀJ / σ²`` with ``J`` the Jacobian of the 3n means. Each sample's mean depends on θ and on
its own α_i only, so the nuisance block is block-diagonal and the Schur complement that
removes it is a sum over samples:

    I_eff(θ) = Σ_i G_iᵀ (I₃ − H_i (H_iᵀ H_i)⁻¹ H_iᵀ) G_i / σ²,   G_i = ∂r_i/∂θ (3×9),  H_i = ∂r_i/∂α_i (3×2)

computed blockwise with JAX autodiff (``vmap`` of ``jacfwd`` over samples): memory O(n), so it
scales to n = 5000 and beyond. ``CRLB = I_eff⁻¹``; efficiency of an estimator
= ``trace(CRLB) / MSE`` in the dimensionless coordinates ``φ = (b/k̄, k/k̄, m)``.

The bound is for unbiased estimators. Where the data nearly fail to identify θ (a narrow cap
or band of directions) it is huge, and biased estimators (a fit that stops near its start,
a posterior with priors) can have an MSE below it: an efficiency above 1 there means "biased,
and the bound is loose", not "better than physics".
"""

from __future__ import annotations

from functools import partial

import numpy as np

from .common import Config, fmt, kbar_of, session, table


def _tangent_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to each row of ``u`` and to each other."""
    helper = np.where(np.abs(u[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(u, e1)
    return e1, e2


def _mean_reading(theta, alpha, u, e1, e2, field):
    """``b + A(θ)⁻¹ F v(α)`` for one sample (JAX)."""
    import jax.numpy as jnp

    from bayescal import model

    v = u + alpha[0] * e1 + alpha[1] * e2
    v = v / jnp.sqrt(jnp.sum(v * v))
    a = model.matrix(theta, "triangular", jnp)
    return theta[:3] + jnp.linalg.solve(a, field * v)


def _jitted_information():
    import jax
    import jax.numpy as jnp

    from bayescal.fitting import nlls  # noqa: F401  (float64 on)

    @partial(jax.jit, static_argnames=())
    def info(theta, u, e1, e2, field):
        def blocks(ui, e1i, e2i):
            a0 = jnp.zeros(2)
            g = jax.jacfwd(_mean_reading, argnums=0)(theta, a0, ui, e1i, e2i, field)  # 3×9
            h = jax.jacfwd(_mean_reading, argnums=1)(theta, a0, ui, e1i, e2i, field)  # 3×2
            proj = jnp.eye(3) - h @ jnp.linalg.solve(h.T @ h, h.T)
            return g.T @ proj @ g

        return jnp.sum(jax.vmap(blocks)(u, e1, e2), axis=0)

    return info


_INFO = None


def information(theta, directions, field: float, sigma: float) -> np.ndarray:
    """``I_eff`` (9×9) for θ in sensor units (triangular gauge), true unit ``directions`` (n×3), raw sd ``sigma``."""
    global _INFO
    import jax.numpy as jnp

    if _INFO is None:
        _INFO = _jitted_information()
    u = np.asarray(directions, dtype=float)
    e1, e2 = _tangent_basis(u)
    h = _INFO(jnp.asarray(theta, dtype=float), jnp.asarray(u), jnp.asarray(e1), jnp.asarray(e2), float(field))
    return np.asarray(h) / sigma**2


def phi_scaling(kbar: float) -> np.ndarray:
    """``D`` with ``θ = D φ`` (offsets and scales in counts per field unit, couplings as they are)."""
    d = np.ones(9)
    d[:6] = kbar
    return d


def crlb_phi(truth: dict, directions, field: float, noise: float) -> np.ndarray:
    """The CRLB (9×9) of ``φ = (b/k̄, k/k̄, m)`` for a session simulated with raw noise sd ``noise·F·k̄``.

    A direction the data do not determine gives infinite variance (and inf in its row and column).
    """
    from bayescal import model

    kbar = kbar_of(truth)
    theta = model.theta_from(truth["offset"], truth["matrix"], "triangular")
    sigma = noise * field * kbar
    d = phi_scaling(kbar)
    info_phi = information(theta, directions, field, sigma) * np.outer(d, d)
    return inverse(info_phi)


def inverse(h: np.ndarray, rcond: float = 1e-13) -> np.ndarray:
    """Inverse of a symmetric PSD information matrix; unidentified directions get infinite variance."""
    w, v = np.linalg.eigh(0.5 * (h + h.T))
    ok = w > rcond * max(w.max(), 1e-300)
    out = (v[:, ok] / w[ok]) @ v[:, ok].T
    if not ok.all():
        touched = np.any(np.abs(v[:, ~ok]) > 1e-8, axis=1)
        out[touched, :] = np.inf
        out[:, touched] = np.inf
    return out


# ----------------------------------------------------------------------------- finite-difference check


def dense_information_fd(theta, directions, field: float, sigma: float, step: float = 1e-6) -> np.ndarray:
    """The same ``I_eff`` the slow way: the full (3n)×(9+2n) Jacobian by central differences, then a
    dense Schur complement. For tests (small n only)."""
    u = np.asarray(directions, dtype=float)
    n = len(u)
    e1, e2 = _tangent_basis(u)
    theta = np.asarray(theta, dtype=float)

    def means(params):
        th, al = params[:9], params[9:].reshape(n, 2)
        from bayescal import model

        v = u + al[:, :1] * e1 + al[:, 1:] * e2
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        a = model.matrix(th, "triangular", np)
        return (th[:3] + field * np.linalg.solve(a, v.T).T).ravel()

    x0 = np.concatenate([theta, np.zeros(2 * n)])
    scale = np.maximum(np.abs(x0), 1.0)
    jac = np.empty((3 * n, len(x0)))
    for j in range(len(x0)):
        dx = np.zeros_like(x0)
        dx[j] = step * scale[j]
        jac[:, j] = (means(x0 + dx) - means(x0 - dx)) / (2 * dx[j])
    f = jac.T @ jac / sigma**2
    a, b, c = f[:9, :9], f[:9, 9:], f[9:, 9:]
    return a - b @ np.linalg.solve(c, b.T)


# ----------------------------------------------------------------------------- empirical check (the test's and the report's)


def empirical_check(config: Config, distortion: str = "misaligned", noise: float = 0.01, seed: int = 3) -> dict:
    """Least squares on ``config.crlb_seeds`` noise draws of ONE session (fixed truth and directions,
    full coverage): the empirical covariance of φ̂ beside the CRLB. Batched: ``vmap`` of
    :func:`bayescal.fitting.nlls.solve_normalised` from the truth (the LS minimum does not depend on the start)."""
    import jax
    import jax.numpy as jnp

    from bayescal import model
    from bayescal.fitting import nlls
    from bayescal.sim import sensor as simulate

    n, seeds, field = config.crlb_n, config.crlb_seeds, 1.0
    base = session(distortion, "full", noise, n, seed)
    truth, u = base.truth, base.directions
    kbar = kbar_of(truth)
    clean = simulate.distort(field * u, truth)
    rng = np.random.default_rng(seed + 1000)
    sigma = noise * field * kbar
    readings = clean[None] + rng.normal(0, sigma, (seeds,) + clean.shape)
    norm = nlls.Normaliser.of(clean, field)  # one fixed affine reparametrisation for every draw
    th_true = model.theta_from(truth["offset"], truth["matrix"], "triangular")
    th0 = jnp.asarray(np.tile(norm.to_normalised(th_true, "triangular"), (seeds, 1)))
    r = jnp.asarray((readings - norm.mu) / norm.s)
    solve = jax.vmap(lambda t, x: nlls.solve_normalised(t, x, jnp.ones(n), "triangular"))
    th_n, ok, _, _ = solve(th0, r)
    th = norm.shift("triangular") + norm.diag("triangular") * np.asarray(th_n)
    d = phi_scaling(kbar)
    phi_hat = th / d
    phi_true = th_true / d
    err = phi_hat - phi_true
    emp = np.cov(err.T)
    bound = crlb_phi(truth, u, field, noise)
    return {
        "distortion": distortion, "noise": noise, "n": n, "seeds": seeds, "converged": int(np.sum(ok)),
        "crlb_var": np.diag(bound).tolist(), "emp_var": np.diag(emp).tolist(),
        "mse": float(np.mean(np.sum(err**2, axis=1))), "trace_crlb": float(np.trace(bound)),
        "trace_emp": float(np.trace(emp)), "bias": np.mean(err, axis=0).tolist(),
    }


# ----------------------------------------------------------------------------- benchmark section


def run(config: Config) -> dict:
    """The empirical check (the per-cell bounds are computed beside the estimates, in :mod:`benchmarks.accuracy`)."""
    return {"check": empirical_check(config)}


def markdown(result: dict) -> str:
    chk = result["check"]
    names = ["b_x", "b_y", "b_z", "k_x", "k_y", "k_z", "m_yx", "m_zx", "m_zy"]
    rows = [[nm, fmt(np.sqrt(c)), fmt(np.sqrt(e)), fmt(e / c)] for nm, c, e in zip(names, chk["crlb_var"], chk["emp_var"])]
    return "\n".join([
        "Fisher information of all 9 + 2n parameters (each sample's direction two nuisance angles), "
        "nuisances removed by a blockwise Schur complement, JAX autodiff; noise isotropic Gaussian on the "
        "raw readings. Parameters compared in the gauge-invariant triangular gauge, dimensionless: "
        "offset b/k̄ (field units), scale k/k̄, coupling m (rad).",
        "",
        f"**Check against least squares** ({chk['distortion']} accelerometer, full coverage, noise "
        f"{100 * chk['noise']:g} % of F, n = {chk['n']}, one fixed session, {chk['seeds']} noise draws, "
        f"{chk['converged']} converged; batched vmap of `nlls.solve_normalised`): "
        f"trace(CRLB) / trace(empirical cov) = {fmt(chk['trace_crlb'] / chk['trace_emp'])}, "
        f"efficiency trace(CRLB)/MSE = {fmt(chk['trace_crlb'] / chk['mse'])}.",
        "",
        table(["parameter", "√CRLB", "empirical sd", "var ratio emp/CRLB"], rows),
    ])
