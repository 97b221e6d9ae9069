"""Nonlinear least squares for the radial residual, with optimistix, and its Laplace covariance.

The solve runs in normalised coordinates: readings centred by ``mu`` and divided
by their spread ``s``, the field scaled to 1. Offsets in counts and coupling
terms in radians differ by 10⁶ in size; after normalising every parameter is of
order one, so one tolerance serves them all. :func:`to_normalised` and
:func:`from_normalised` map parameter vectors between the two coordinates (an
affine map, diagonal in each entry), so covariances transform as ``D Σ' D``.

Importing this module imports jax (with float64 on); import it lazily.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from dataclasses import field as dc_field
from functools import partial

import lineax as lx
import numpy as np
import optimistix as optx

from bayescal import model
from bayescal.linalg import column_means, inverse_psd_many, row_squares
from bayescal.runtime import jax, jnp, to_device

RTOL = 1e-10
# LM stops when |Δθ'_j| < ATOL + RTOL·|θ'_j| (and likewise for each residual). Normalised offsets and
# couplings sit near 0, so ATOL is their tolerance: 1e-12 asked for more than rounding gives and cost
# 5–10 rejected steps after convergence; 1e-10 matches scipy's xtol. The answers agree with 1e-12 to
# 1e-8 relative, converged flags identical, on 642 fits of every coverage and gauge (benchmarks/speed.py).
ATOL = 1e-10
MAX_STEPS = 256
POLISH_STEPS = 3  # Gauss–Newton steps after a converged LM solve (see _polish)
POLISH_MAX_STEP = 1e-6
SOLVE_MIN_ROWS = 2048  # fewer readings are padded to this many (masked) for a solve: one compiled program serves
# every session up to it, where each size compiled its own (0.9 s for the radial solve, 1.3-2.5 s for the MAP one).
# Its cost, warm: the magnetometer fit of 100 readings 29.5 -> 33.9 ms (median of 12), of 400 33.7 -> 35.4 ms;
# 4096 cost twice that (38.8 ms at 100)


def padded_rows(rn, size: int | None = None) -> tuple:
    """``(readings, mask)`` on the device: normalised readings ``rn`` padded to ``size`` rows (by default
    :data:`SOLVE_MIN_ROWS`, for a solve, or ``len(rn)`` where there are more) by copies of the first, masked
    out (0)."""
    rn = np.asarray(rn, dtype=float)
    n = len(rn)
    size = max(n, SOLVE_MIN_ROWS) if size is None else size
    return (to_device(np.concatenate([rn, np.repeat(rn[:1], size - n, axis=0)])),
            to_device(np.concatenate([np.ones(n), np.zeros(size - n)])))


@dataclass(frozen=True)
class Normaliser:
    """``r' = (r − mu) / s`` and ``F' = 1``."""

    mu: np.ndarray
    s: float
    field: float
    _made: dict = dc_field(default_factory=dict, compare=False, repr=False)  # diag and shift, per gauge

    @classmethod
    def of(cls, readings, field: float) -> "Normaliser":
        return cls.of_many(np.asarray(readings, dtype=float)[None], field)[0]

    @classmethod
    def of_many(cls, readings, field: float) -> list["Normaliser"]:
        """:meth:`of` of each session of a stack (S, n, 3), each the same in any batch."""
        r = np.asarray(readings, dtype=float)
        mu = column_means(r)
        s = np.sqrt(np.mean(row_squares(r - mu[:, None, :]), axis=1))
        return [cls(m, float(x) if x > 0 else 1.0, float(field)) for m, x in zip(mu, s)]

    def readings(self, readings) -> np.ndarray:
        return (np.asarray(readings, dtype=float) - self.mu) / self.s

    def diag(self, gauge: str) -> np.ndarray:
        """``D`` with ``theta = shift + D · theta'`` (read-only: one array per gauge, made on first use)."""
        key = ("diag", gauge)
        if key not in self._made:
            d = np.ones(model.n_params(gauge))
            d[:3] = self.s
            if gauge == "symmetric":
                d[3:] = self.field / self.s
            else:
                d[3:6] = self.s / self.field
            d.flags.writeable = False
            self._made[key] = d
        return self._made[key]

    def shift(self, gauge: str) -> np.ndarray:
        """``theta`` at ``theta' = 0``'s offset part (read-only, like :meth:`diag`)."""
        key = ("shift", gauge)
        if key not in self._made:
            out = np.zeros(model.n_params(gauge))
            out[:3] = self.mu
            out.flags.writeable = False
            self._made[key] = out
        return self._made[key]

    def to_normalised(self, theta, gauge: str) -> np.ndarray:
        return (np.asarray(theta, dtype=float) - self.shift(gauge)) / self.diag(gauge)

    def from_normalised(self, theta_n, gauge: str) -> np.ndarray:
        return self.shift(gauge) + self.diag(gauge) * np.asarray(theta_n, dtype=float)


def _residual_fn(gauge: str):
    def fn(theta, args):
        r, mask = args
        return masked_residuals(gauge, theta, r, mask)

    return fn


def residuals_and_jacobian(theta, readings, gauge: str):
    """``(e, ∂e/∂theta, ∂e/∂r)`` of ``e = |A(r − b)| − 1`` in closed form.

    With ``c = A (r − b)`` and ``u = c/|c|``: ``∂e/∂b = −uᵀA``, ``∂e/∂A_jk = u_j (r − b)_k``
    (chained through the 3×3×p derivative of ``A(theta)``, which does not depend on n),
    ``∂e/∂r = uᵀA``. One pass over the readings instead of p forward-mode passes.
    """
    a = model.matrix(theta, gauge, jnp)
    da = jax.jacfwd(lambda t: model.matrix(t, gauge, jnp))(theta)  # (3, 3, p)
    d = readings - theta[None, :3]
    c = d @ a.T
    rho = jnp.sqrt(jnp.sum(c * c, axis=-1))
    u = c / jnp.where(rho > 0, rho, 1.0)[:, None]
    ua = u @ a
    outer = (u[:, :, None] * d[:, None, :]).reshape(-1, 9)
    jac = (outer @ da.reshape(9, -1)).at[:, :3].add(-ua)
    return rho - 1.0, jac, ua


@partial(jax.custom_jvp, nondiff_argnums=(0,))
def masked_residuals(gauge: str, theta, readings, mask):
    """``mask · (|A(r − b)| − 1)`` with a closed-form derivative (see :func:`residuals_and_jacobian`).

    The analytic rule makes each Levenberg–Marquardt step one pass over the readings:
    about 25× cheaper than forward-mode autodiff through ``A(theta)`` at n = 10⁵.
    """
    return model.residuals(theta, readings, 1.0, gauge) * mask


def _masked_residuals_jvp(gauge, primals, tangents):
    from jax.custom_derivatives import SymbolicZero

    theta, readings, mask = primals
    t_theta, t_r, t_mask = tangents
    e, jac, ua = residuals_and_jacobian(theta, readings, gauge)
    out = e * mask
    # the mask goes into the (primal) Jacobian once, so that the linear part that
    # optimistix applies to each of the p basis vectors is one matrix product
    dout = jnp.zeros_like(out)
    if type(t_theta) is not SymbolicZero:
        dout = (jac * mask[:, None]) @ t_theta
    if type(t_r) is not SymbolicZero:
        dout = dout + jnp.sum((ua * mask[:, None]) * t_r, axis=-1)
    if type(t_mask) is not SymbolicZero:
        dout = dout + e * t_mask
    return out, dout


masked_residuals.defjvp(_masked_residuals_jvp, symbolic_zeros=True)


@partial(jax.jit, static_argnames=("gauge", "max_steps"))
def solve_normalised(theta0, readings, mask, gauge: str, max_steps: int = MAX_STEPS):
    """Levenberg–Marquardt from ``theta0`` on normalised ``readings`` (rows with ``mask`` 0 ignored).

    Returns ``(theta, converged, steps, cost)`` with ``cost = Σ mask·e²``; never
    the optimistix ``Solution`` itself (it cannot leave ``jit``/``vmap``).
    Works under ``jax.vmap`` over sensors (``throw=False``).
    """
    fn = _residual_fn(gauge)
    # Damped normal equations (JᵀJ + λI) δ = Jᵀe by Cholesky: p = 9 columns, so forming
    # JᵀJ is one pass over n rows, far cheaper than a QR of the (n+p)×p damped system;
    # results agree with QR to 1e-8 relative (benchmarks/speed.py, tests/test_benchmarks.py).
    solver = optx.LevenbergMarquardt(rtol=RTOL, atol=ATOL, linear_solver=lx.Normal(lx.Cholesky()))
    sol = optx.least_squares(fn, solver, theta0, args=(readings, mask), max_steps=max_steps, throw=False)
    ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
    theta = _polish(fn, sol.value, (readings, mask), ok)
    e = fn(theta, (readings, mask))
    return theta, ok, sol.stats["num_steps"], jnp.sum(e * e)


def _polish(fn, theta, args, converged):
    """:data:`POLISH_STEPS` Gauss–Newton steps from a converged Levenberg–Marquardt point.

    LM accepts or rejects its last steps on the difference of two nearly equal
    costs, which is rounding noise: where it stops inside its tolerance (about
    1e-9 relative) depends on the order of summation, so a batched solve, another
    BLAS or another start stop at different points. A Gauss–Newton step solves
    for the minimum directly, with no cost comparison, so after a few of them
    every such run agrees to about 1e-13 (the fleet fit relies on this to match
    :func:`bayescal.fit`). A step larger than :data:`POLISH_MAX_STEP` (relative)
    is not polishing and is not taken; nor is anything from an unconverged point.
    """

    def step(t, _):
        e = fn(t, args)
        jac = jax.jacfwd(lambda u: fn(u, args))(t)
        return gauss_newton_step(t, jac.T @ jac, jac.T @ e), None

    polished = jax.lax.scan(step, theta, None, length=POLISH_STEPS)[0]
    small = jnp.max(jnp.abs(polished - theta)) <= POLISH_MAX_STEP * (1.0 + jnp.max(jnp.abs(theta)))
    return jnp.where(converged & small & jnp.all(jnp.isfinite(polished)), polished, theta)


def gauss_newton_step(theta, jtj, jte):
    """``theta − (JᵀJ)⁻¹Jᵀe``, or NaN where ``JᵀJ`` or ``Jᵀe`` is not finite (a solve that ran off).

    LAPACK is never handed a NaN or an infinity: on such a matrix OpenBLAS's pivot search is undefined, and
    some of its kernels return a pivot outside the matrix (OpenBLAS issues 671, 723), which the LU then
    follows out of bounds. The identity stands in, and the NaN result fails the polish's own checks."""
    ok = jnp.all(jnp.isfinite(jtj)) & jnp.all(jnp.isfinite(jte))
    a = jnp.where(ok, jtj, jnp.eye(jtj.shape[-1], dtype=jtj.dtype))
    step = jnp.linalg.solve(a, jnp.where(ok, jte, 0.0))
    return jnp.where(ok, theta - step, jnp.nan)


def normal_equations(theta, readings, mask, gauge: str):
    """``(JᵀJ, Σe²)`` of the masked radial residual at ``theta`` (normalised), ``J = ∂e/∂theta'``, ``Σe²`` inf where
    it is not finite (as :func:`start_costs`): what the Laplace covariance needs (:func:`laplace`; the fleet's,
    vmapped), without the n × p Jacobian leaving the device (at 1 000 sessions of 512 padded rows that is 37 MB,
    copied and multiplied on the host)."""
    e, jac, _ = residuals_and_jacobian(theta, readings, gauge)
    e, jac = e * mask, jac * mask[:, None]
    sum_e2 = e @ e
    return jac.T @ jac, jnp.where(jnp.isfinite(sum_e2), sum_e2, jnp.inf)


_normal_equations = jax.jit(normal_equations, static_argnames=("gauge",))


@dataclass
class Solve:
    """One nonlinear fit: ``theta`` in sensor units and what came with it."""

    theta: np.ndarray
    converged: bool
    steps: int
    cost: float  # Σ e² in normalised units (field = 1)
    start: str


def solve(readings, field: float, gauge: str, theta0, start: str = "", norm: Normaliser | None = None) -> Solve:
    """Fit ``theta`` (sensor units) from ``theta0`` (sensor units)."""
    norm = norm or Normaliser.of(readings, field)
    r, mask = padded_rows(norm.readings(readings))
    th0 = jnp.asarray(norm.to_normalised(theta0, gauge))
    th, ok, steps, cost = solve_normalised(th0, r, mask, gauge)
    return Solve(norm.from_normalised(np.asarray(th), gauge), bool(ok), int(steps), float(cost), start)


def start_costs(readings_n, thetas_n, gauge: str) -> np.ndarray:
    """``Σe²`` of the radial residual at each start (inf where it is not finite): ``readings_n`` (S, n, 3)
    normalised readings of S sessions, ``thetas_n`` (S, k, p) k normalised starts of each → (S, k). Each
    number is the same in any batch (the fleet fit computes all its sessions' starts at once)."""
    r = np.asarray(readings_n, dtype=float)
    th = np.asarray(thetas_n, dtype=float)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):  # a start may be far off: inf, not a warning
        c = (r[:, None] - th[:, :, None, :3]) @ np.swapaxes(model.matrices(th, gauge), -1, -2)
        e = np.sqrt(np.einsum("skni,skni->skn", c, c)) - 1.0
        cost = np.einsum("skn,skn->sk", e, e)
    return np.where(np.isfinite(cost), cost, np.inf)


def screened(costs) -> list[int]:
    """The order the starts are solved in: least start cost first (ties in the order given). Only the first
    is solved when it converges (:func:`enough`); the others only when it does not."""
    c = [float(x) for x in costs]  # a few numbers (one a start): Python's stable sort, NaN last as numpy puts it
    return sorted(range(len(c)), key=lambda k: (math.isnan(c[k]), 0.0 if math.isnan(c[k]) else c[k]))


def enough(first: Solve) -> bool:
    """Whether the solve from the least-cost start ends the multi-start search: it converged to a finite
    point. Measured on 648 simulated sessions (both sensors; full, band and 30–90° cap coverage; noise 0.3–6 %;
    40–1000 readings): wherever that solve converged, no other start converged to a lower cost (the
    others converged to the same point, to 1e-9 in cost, or ran off)."""
    return bool(first.converged and np.isfinite(first.theta).all())


def solve_starts(readings, field: float, gauge: str, starts, norm: Normaliser | None = None):
    """``(tried, start costs)``: the solves from ``starts`` (``[(name, theta0)]``, sensor units) that the
    screening asks for (:func:`screened`), in the order of ``starts``, and each start's cost by name."""
    norm = norm or Normaliser.of(readings, field)
    if not starts:
        return [], {}
    rn = norm.readings(readings)
    thetas = np.stack([norm.to_normalised(t, gauge) for _, t in starts])
    costs = start_costs(rn[None], thetas[None], gauge)[0]
    order = screened(costs)
    solved = {order[0]: solve(readings, field, gauge, starts[order[0]][1], start=starts[order[0]][0], norm=norm)}
    if not enough(solved[order[0]]):
        for k in order[1:]:
            solved[k] = solve(readings, field, gauge, starts[k][1], start=starts[k][0], norm=norm)
    return [solved[k] for k in sorted(solved)], {name: float(c) for (name, _), c in zip(starts, costs)}


def laplace(theta, readings, field: float, gauge: str, norm: Normaliser | None = None):
    """``(cov, sigma)``: ``σ̂² (JᵀJ)⁻¹`` in sensor units and σ̂ in field units.

    σ̂² = Σe² / (n − p). An undetermined direction gives a huge or infinite
    variance rather than an error; the caller reads it as "undetermined".
    """
    norm = norm or Normaliser.of(readings, field)
    rn = norm.readings(readings)
    th_n = norm.to_normalised(theta, gauge)
    r, mask = padded_rows(rn)
    jtj, sum_e2 = _normal_equations(to_device(th_n), r, mask, gauge=gauge)
    return covariance_from(np.asarray(jtj), float(sum_e2), len(rn), field, gauge, norm)


def covariance_from(jtj, sum_e2: float, n: int, field: float, gauge: str, norm: Normaliser):
    """``(cov, sigma)`` of :func:`laplace` from ``JᵀJ`` and ``Σe²`` in normalised coordinates over ``n`` readings
    (:func:`covariances_from` of one)."""
    cov, sigma = covariances_from(np.asarray(jtj)[None], [sum_e2], [n], [field], gauge, [norm.diag(gauge)])
    return cov[0], float(sigma[0])


def covariances_from(jtj, sum_e2, n, field, gauge: str, diag):
    """``(cov (S, p, p), sigma (S,))`` of S sensors at once: ``jtj`` (S, p, p), ``sum_e2``, ``n`` and ``field``
    (S,) each, ``diag`` (S, p) their normalisers' ``diag``. Shared by :func:`laplace` and the batched fleet fit
    (:mod:`bayescal.fleet.tray`), each sensor's numbers the same in any batch."""
    p = model.n_params(gauge)
    sigma2 = np.asarray(sum_e2, dtype=float) / np.maximum(np.asarray(n) - p, 1)
    cov_n = sigma2[:, None, None] * inverse_psd_many(np.asarray(jtj, dtype=float))
    d = np.asarray(diag, dtype=float)
    return cov_n * (d[:, :, None] * d[:, None, :]), np.sqrt(sigma2) * np.asarray(field, dtype=float)
