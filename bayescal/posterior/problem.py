"""One sensor's posterior problem: :class:`Problem` holds the readings, gauge, prior and likelihood settings
in normalised coordinates, and finds the mode, its Laplace approximation, the model checks and the chain.

The density is that of :mod:`bayescal.posterior.likelihood`; the sampler :mod:`bayescal.posterior.sampler`;
the checks :mod:`bayescal.posterior.checks`. :func:`bayescal.posterior.sample.sample` runs the whole
posterior; :mod:`bayescal.fitting.pointfit` uses the same problem for the point fit (the mode).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from dataclasses import field as dc_field
from functools import cached_property, lru_cache

import numpy as np

from bayescal import model as _model
from bayescal.errors import InputError
from bayescal.fitting import nlls
from bayescal.posterior import priors as _priors
from bayescal.posterior.checks import (
    ALPHA,
    BLOCKS,
    DISCREPANCY_TERMS,
    LJUNG_BOX_LAGS,
    LR_CRIT,
    batch_means_ratio,
    discrepancy_ml,
    harmonics3_rows,
    ljung_box,
)
from bayescal.posterior.likelihood import compiled, distances_and_directions
from bayescal.posterior.sampler import Run, laplace_covariance, newton, padded_size, run_ensemble
from bayescal.readings.sphere_coverage import sphere_fit
from bayescal.runtime import to_device


@lru_cache(maxsize=8)
def _no_discrepancy(size: int, terms: int = DISCREPANCY_TERMS) -> tuple:
    """``(Φ V, g[, s²])`` of no discrepancy term for ``size`` padded readings: zeros on the device, made once a size
    and shared (jax arrays cannot be changed), not copied from the host each problem (6.4 MB at 10⁵ readings), of the
    harmonics' width (``terms``) for a problem that may get one (one compiled program with and without), or of no
    columns (with its ``s² = 0``) for one that never will. Eight kept: a fit's problem and the sizes of its subsamples
    (at most 13 MB each, at 2·10⁵ rows)."""
    if terms == 0:
        return to_device(np.zeros((size, 0))), to_device(np.zeros(0)), to_device(0.0)
    return to_device(np.zeros((size, terms))), to_device(np.zeros(terms))


@dataclass
class Problem:
    """Data, gauge, prior and likelihood settings of one posterior, in normalised coordinates."""

    r: np.ndarray
    field: float
    gauge: str
    prior: object
    kind: str
    norm: object
    args: dict
    n: int
    p: int
    checks: dict = dc_field(default_factory=dict)
    _last: tuple | None = dc_field(default=None, repr=False)

    @classmethod
    def build(cls, readings, field, gauge, prior, kind, w=1.0, basis=None, s2d=0.0, norm=None,
              discrepancy: bool = True):
        """The problem of ``readings`` (sensor units) under ``prior`` (resolved) with likelihood ``kind``;
        ``w`` the likelihood weight, ``basis`` and ``s2d`` the discrepancy term (none by default); ``norm``
        the normalisation (by default the readings' own: :class:`~bayescal.fitting.nlls.Normaliser`), another
        problem's for a subsample in its coordinates. ``discrepancy=False``: a problem that will never have the term
        (a fit's subsamples), its basis of no columns, so its programs carry no Woodbury terms and its Hessian
        takes the separable chain rule (:func:`~bayescal.posterior.likelihood.likelihood_rows`)."""
        norm = norm or nlls.Normaliser.of(readings, field)
        rn = norm.readings(readings)
        n = len(rn)
        p = _model.n_params(gauge)
        r, mask = nlls.padded_rows(rn, padded_size(n))
        a = {
            "r": r,
            "mask": mask,
            "n": to_device(float(n)),
            "shift": to_device(norm.shift(gauge)),
            "diag": to_device(norm.diag(gauge)),
            "prior": {k: to_device(v) for k, v in _priors.params(prior, gauge).items()},
            "w": to_device(float(w)),
            "nu": to_device(float(prior.nu)),
        }
        prob = cls(np.asarray(readings, dtype=float), float(field), gauge, prior, kind, norm, a, n, p)
        if discrepancy:
            prob.set_discrepancy(basis, s2d)
        elif basis is not None:
            raise ValueError("a problem made without a discrepancy term cannot have a basis")
        else:
            a["phi_v"], a["g_eig"], a["s2d"] = _no_discrepancy(int(r.shape[0]), 0)
        return prob

    def set_discrepancy(self, basis, s2d):
        """The discrepancy term ``s² Φ Φᵀ`` of the likelihood (``basis`` Φ, n × k; none when ``s2d`` is 0)."""
        narrow = "phi_v" in self.args and int(self.args["phi_v"].shape[1]) == 0  # made without: stays without
        if basis is not None and s2d > 0 and narrow:
            raise ValueError("this problem was made without a discrepancy term (Problem.build(discrepancy=False))")
        if narrow:
            return
        size = int(self.args["mask"].shape[0])
        if basis is None or s2d <= 0:  # zeros of the harmonics' width: one compiled program with and without
            self.args["phi_v"], self.args["g_eig"] = _no_discrepancy(size)
            self.args["s2d"] = to_device(0.0)
            return
        g, v = np.linalg.eigh(basis.T @ basis)
        self.args["phi_v"] = to_device(np.concatenate([basis @ v, np.zeros((size - self.n, basis.shape[1]))]))  # Φ V: columns orthogonal, squared norms g
        self.args["g_eig"] = to_device(np.clip(g, 0, None))
        self.args["s2d"] = to_device(float(s2d))

    @cached_property
    def sphere(self) -> tuple | None:
        """``(centre, radius)`` of the readings' best sphere (:func:`sphere_fit`), once a problem; None where there
        is none. The sphere start and the quality report's raw residual both use it."""
        try:
            return sphere_fit(self.r)
        except (ValueError, np.linalg.LinAlgError):
            return None

    @cached_property
    def rn(self) -> np.ndarray:
        """The normalised readings (n × 3, numpy, unpadded)."""
        return self.norm.readings(self.r)

    # -- coordinates ---------------------------------------------------------
    def to_phi(self, theta, sigma):
        """``(θ', log σ')``: σ' is the noise in normalised reading units, σ (field units) divided by the gain."""
        th_n = self.norm.to_normalised(theta, self.gauge)
        return np.concatenate([th_n, [math.log(max(sigma, 1e-300) / self.field) - np.log(self._gain(th_n))]])

    def _gain(self, th_n):
        """``|det A'|^{1/3}``: calibrated units per normalised reading unit, on average over directions."""
        t = np.asarray(th_n, dtype=float)
        if self.gauge == "symmetric":
            a0, a1, a2, a3, a4, a5 = (t[..., 3 + i] for i in range(6))
            det = a0 * (a3 * a5 - a4 * a4) - a1 * (a1 * a5 - a4 * a2) + a2 * (a1 * a4 - a3 * a2)
        else:
            det = 1.0 / np.prod(t[..., 3:6], axis=-1)
        return np.cbrt(np.abs(det))

    def theta_of(self, phis):
        phis = np.asarray(phis)
        return np.asarray(self.norm.shift(self.gauge)) + np.asarray(self.norm.diag(self.gauge)) * phis[..., :self.p]

    def sigma_of(self, phis):
        """σ in field units: the noise per reading in calibrated units."""
        phis = np.asarray(phis)
        return self.field * np.exp(phis[..., self.p]) * self._gain(phis[..., :self.p])

    # -- mode and Laplace ----------------------------------------------------
    def starts(self, theta_ls):
        """Starting points for the mode: the least-squares optimum, and a sphere fit (in case that one ran off)."""
        out = []
        thetas = []
        if theta_ls is not None and np.all(np.isfinite(theta_ls)):
            thetas.append(np.asarray(theta_ls, dtype=float))
        if self.sphere is not None:
            c, radius = self.sphere
            try:
                thetas.append(_model.theta_from(c, np.eye(3) * self.field / max(radius, 1e-300), self.gauge))
            except (ValueError, np.linalg.LinAlgError):
                pass
        for th in thetas:
            e = _model.residuals(th, self.r, self.field, self.gauge, np)
            sigma = float(np.sqrt(np.mean(e * e))) if np.all(np.isfinite(e)) else self.field
            out.append(self.to_phi(th, max(sigma, 1e-6 * self.field)))
        return out

    def log_post_whitened(self, z, mean, chol) -> np.ndarray:
        """The log posterior at ``phi = mean + chol z`` for each row of ``z`` (one compiled call per shape)."""
        # the per-call arrays as numpy: jit moves them in C++ (a call with three small arrays 23 µs, through
        # jax.device_put first 217 µs; the programs are the same)
        z, mean, chol = (np.asarray(x, dtype=float) for x in (z, mean, chol))
        return np.asarray(compiled("batch")(z, mean, chol, self.args, settings=(self.gauge, self.kind)))

    def neg_log_post(self, phi):
        """``(−log p, gradient, Hessian)`` at ``phi``; the last point is remembered (the mode's Hessian
        serves the Laplace covariance, the prior share and the checks)."""
        key = (np.asarray(phi, dtype=float).tobytes(), float(self.args["w"]), float(self.args["s2d"]),
               id(self.args["phi_v"]))
        if self._last is None or self._last[0] != key:
            f, g, h = compiled("vgh")(np.asarray(phi, dtype=float), self.args, settings=(self.gauge, self.kind))
            self._last = (key, (float(f), np.asarray(g), np.asarray(h)))
        return self._last[1]

    def neg_log_post_grad(self, phi):
        """``(−log p, gradient)`` at ``phi``, without the Hessian (a quarter of :meth:`neg_log_post`'s time at 10⁵
        readings)."""
        f, g = compiled("vg")(np.asarray(phi, dtype=float), self.args, settings=(self.gauge, self.kind))
        return float(f), np.asarray(g)

    def find_mode(self, starts, max_iter: int = 200):
        """Damped Newton on the log posterior from each start; the best mode."""
        best = None
        for phi0 in starts:
            phi, f = newton(self.neg_log_post, np.asarray(phi0, dtype=float), max_iter)
            if np.isfinite(f) and (best is None or f < best[1]):
                best = (phi, f)
        if best is None:
            raise InputError("the posterior has no finite mode from any start",
                             hint="check the readings, or widen the prior (--prior)")
        return best[0]

    def laplace(self, phi):
        """The Laplace covariance at the mode ``phi`` (:func:`~bayescal.posterior.sampler.laplace_covariance`)."""
        return laplace_covariance(self.neg_log_post(phi)[2])

    # -- model checks (bayescal.posterior.checks, "Honest on real data") -----
    def check_dependence(self, phi):
        """Discrepancy and time-correlation checks at the i.i.d. mode; updates the likelihood settings."""
        th_n, log_s = phi[:self.p], phi[self.p]
        # the distances and the calibrated directions from one pass (at 10⁵ readings 3.5–4 ms less than the distances,
        # then the calibrated readings and their directions, each apart)
        e, u = distances_and_directions(np.asarray(th_n, dtype=float), self.rn, self.gauge)
        out = {"applied": False, "discrepancy_sd": 0.0, "weight": 1.0}
        basis, s2d = None, 0.0
        if self.kind == "gaussian":
            basis = harmonics3_rows(*u).T  # n×7, its columns contiguous
            s2d, lr = discrepancy_ml(e, basis)
            out["discrepancy_lr"] = lr
            if lr > LR_CRIT:
                out["discrepancy_sd"] = math.sqrt(s2d)
                out["applied"] = True
                self.set_discrepancy(basis, s2d)
            else:
                s2d = 0.0
        # residuals with the discrepancy's conditional mean removed
        if s2d > 0:
            s2 = math.exp(2 * log_s)
            coef = np.linalg.solve(s2 / s2d * np.eye(basis.shape[1]) + basis.T @ basis, basis.T @ e)
            e_rest = e - basis @ coef
        else:
            e_rest = e
        q, pval = ljung_box(e_rest, LJUNG_BOX_LAGS)
        out["ljung_box_q"], out["ljung_box_p"] = q, pval
        if pval < ALPHA:
            th_h, log_s_h = np.asarray(th_n, dtype=float), np.asarray(log_s, dtype=float)
            g = np.asarray(compiled("scores")(th_h, log_s_h, self.args,
                                              gauge=self.gauge, kind=self.kind))
            a = self.args
            h_pri = np.asarray(compiled("prior_hess")(th_h, a["shift"], a["diag"], a["prior"], gauge=self.gauge))
            h_lik = self.neg_log_post(phi)[2][:self.p, :self.p] - h_pri  # the weight is still 1 here
            ratio = batch_means_ratio(g[:self.n], h_lik, h_pri, BLOCKS)
            out["variance_ratio"] = ratio.tolist()
            r_max = float(np.max(ratio))
            if r_max > 1:
                out["weight"] = 1.0 / r_max
                out["applied"] = True
                self.args["w"] = to_device(out["weight"])
        out["n_eff"] = out["weight"] * self.n
        self.checks = out
        return out

    # -- sampling ------------------------------------------------------------
    def run_emcee(self, phi, steps, walkers, seed, progress, ess: float | None = None) -> Run:
        """emcee from the Laplace approximation at the mode ``phi`` (:func:`run_ensemble`)."""
        batch = compiled("batch")
        args, settings = self.args, (self.gauge, self.kind)

        def log_prob_half(z, mean_j, chol_j):
            return batch(z, mean_j, chol_j, args, settings=settings)

        return run_ensemble(log_prob_half, phi, self.laplace(phi), steps, walkers, seed, progress, ess)

    def pointwise(self, phis, chunk: int = 64):
        """Per-reading log-likelihood for draws ``phis`` (k, p + 1) -> (k, n), in chunks of one compiled size."""
        phis = np.asarray(phis)
        out = []
        for start in range(0, len(phis), chunk):
            part = phis[start:start + chunk]
            padded = np.concatenate([part, np.repeat(part[:1], chunk - len(part), axis=0)])
            ll = np.asarray(compiled("pointwise")(to_device(padded), self.args, gauge=self.gauge, kind=self.kind))
            out.append(ll[:len(part), :self.n])
        return np.concatenate(out)
