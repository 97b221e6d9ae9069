"""The default point fit: the posterior mode (MAP) of the geometric residual, and an uncertainty that holds.

:func:`fit_map` is what :func:`bayescal.fit` runs unless ``residual="radial"``:

1. **Starts.** The closed-form starts (the paper's OLS, the algebraic ellipsoid, a sphere;
   :func:`bayescal.fitting.ols.closed_form_starts`).
2. **MAP by Levenberg–Marquardt.** From the start of highest posterior density (each at the σ of its
   own distances), optimistix LM on the geometric residual plus the prior's standardised coordinates
   at the noise σ of the start, then once more at the σ of that solution
   (:func:`bayescal.fitting.geometric.solve_map`). Only when that solve does not converge, or Newton
   (step 3) finds no mode from it, are the other starts solved too, and the one whose result has the
   highest posterior density kept (on 374 simulated sessions of both sensors, full, band and 30–90°
   cap coverage, 40–20 000 readings: the same fit as solving every start in 373, to 1e-6 standard
   errors; in the last, a 30° cap, it converged where solving every start did not). Above
   :data:`START_ROWS` readings the starts race on an evenly spaced subsample of that size, its
   likelihood weighted to stand for every reading, and the winner's LM answer there (its mode there, step 3
   on the subsample, only when that LM did not converge) is where Newton starts on every reading, its first
   steps with the subsample's Hessian at that point (:func:`chord`): a few gradients on 10⁵ readings cost less
   than one LM round on them, and Newton to the subsample's own mode first took two more Hessians on it for
   no fewer steps on every row.
3. **The exact mode.** Damped Newton steps on the log posterior of :mod:`bayescal.posterior.likelihood` (σ
   free, the prior's log-Jacobian included) from there: the same density ``fit --samples``
   samples, so the two agree by construction, and under partial coverage the prior holds the
   directions the data leave weak instead of letting the fit run off.
4. **Real-data model checks** (as for the posterior): the spherical-harmonic discrepancy term and
   the Ljung–Box-triggered weight for time-correlated residuals. If either applies, the covariance
   is the Laplace approximation at the mode of the checked likelihood, while the estimate stays
   the mode of the i.i.d. one: tempering the likelihood by the weight ``w`` (as small as 0.003 on
   a hand-held recording) is right for the width, but moving the estimate towards the prior by it
   cost up to 2.8× in field error on real caps (8.2 % against 2.9 % on the ckexplorer z cap).
5. **Laplace, checked.** The covariance is the inverse Hessian at the mode. Pareto-smoothed
   importance sampling from a multivariate t (5 degrees of freedom) on it gives k̂ (above
   :data:`PSIS_ROWS` readings on an evenly spaced subsample of that size, its likelihood weighted to
   stand for the whole: :func:`laplace_check`); above :data:`PARETO_K_MAX` the Laplace intervals are not reported as they are: a parametric bootstrap
   (:mod:`bayescal.fitting.bootstrap`, 100 refits of simulated sessions) widens them.
6. **Prior share.** Each parameter's share of the posterior precision that comes from the prior;
   above one half the parameter is *held by the prior*, and is named.

``converged`` means the Newton steps reached a point where the gradient vanishes (in the
metric of the Hessian) and the Hessian is positive definite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bayescal.errors import NotConverged
from bayescal.fitting import bootstrap, geometric, nlls, ols
from bayescal.linalg import positive_definite_inverse
from bayescal.model import derived_labels
from bayescal.posterior import likelihood, problem, psis, summary
from bayescal.posterior import priors as _priors
from bayescal.posterior.sampler import DECREMENT_TOL
from bayescal.runtime import to_device, traced_once

_solve_map = traced_once(geometric.solve_map, "solve_map")
PARETO_K_MAX = 0.7  # PSIS: above this the importance weights (and the Laplace approximation) are not reliable
PSIS_DRAWS = 1000
PSIS_CHUNK = 250  # draws per compiled call
PSIS_DF = 5.0
GRADIENT_TOL = 1e-6  # gᵀ H⁻¹ g at a converged mode (half the squared Newton decrement)
START_SLOTS = 4  # closed-form starts + the sampler's sphere start, padded to one compiled shape
CHORD_STEPS = 8  # at most, on every reading from the subsample's answer (see chord)
CHORD_NOISE = 1e-8  # the decrement under which chord judges a step by the decrement, not by the value
START_ROWS = 16384  # above this many readings the starts race on an evenly spaced subsample of this size
PSIS_ROWS = 4096  # above this many readings the PSIS check runs on a weighted subsample of this size (laplace_check)
PRIOR_HELD = 0.5  # prior share of the precision above which a parameter is "held by the prior"


@dataclass
class MapFit:
    """What :func:`fit_map` found, in sensor units."""

    theta: np.ndarray
    cov: np.ndarray  # p×p, θ in sensor units (Laplace, or widened by the bootstrap)
    sigma: float  # field units
    converged: bool
    steps: int
    start: str
    starts: dict
    checks: dict
    pareto_k: float
    pareto_rows: int  # the readings the PSIS check ran on
    escalated: dict | None
    prior: dict
    prior_share: dict
    held: list
    sphere: tuple | None = None  # the readings' best sphere (Problem.sphere), for the quality report


def fit_map(r, field: float, gauge: str, sensor: str, prior=None, seed: int = 0, on_mode=None, ready=None,
            beside=None) -> MapFit:
    """The MAP point fit of cleaned readings ``r`` (see the module docstring). ``on_mode(theta, sphere)``, where
    given, is called once the estimate is known (the mode, before its covariance, checks and PSIS): what depends on
    the estimate alone can start then (:func:`bayescal.fitting.sensor.fit` computes its quality figures beside).
    ``ready()``, where given, is called before the first solve (what it raises ends the fit); ``beside``, an executor,
    computes the sphere start on every reading there while the starts race on their subsample."""

    pr = _priors.resolve(_priors.prior_for(sensor, prior), r, field)
    prob = problem.Problem.build(r, field, gauge, pr, "gaussian")
    norm, a = prob.norm, prob.args
    prior_arr = geometric.prior_arrays(_priors.params(pr, gauge))
    # (only where the starts race on a subsample: otherwise they read prob.sphere themselves, on this thread)
    sphere = beside.submit(prob.starts, None) if beside is not None and prob.n > START_ROWS else None
    phi, start, steps, tried = _mode(prob, prior_arr, pr, screen=True, ready=ready, sphere=sphere)
    cov_phi = checked_laplace(prob, phi)  # the i.i.d. mode: the estimate
    if cov_phi is None and any(not t.get("solved", True) for t in tried.values()):
        # no mode from the best start: every start solved, as when none is screened out
        phi, start, steps, tried = _mode(prob, prior_arr, pr, screen=False, sphere=sphere)
        cov_phi = checked_laplace(prob, phi)
    if on_mode is not None:  # phi is the estimate from here on
        on_mode(prob.theta_of(phi), prob.sphere)
    checks = prob.check_dependence(phi)  # (changes the likelihood when a check applies)
    if checks.get("applied") and cov_phi is not None:
        phi_cov = prob.find_mode([phi])  # the covariance: Laplace at the mode of the checked likelihood
        cov_phi = checked_laplace(prob, phi_cov)
    else:
        phi_cov = phi
    converged = cov_phi is not None
    p = prob.p
    d = norm.diag(gauge)
    theta = prob.theta_of(phi)
    sigma = float(prob.sigma_of(phi))
    cov = cov_phi[:p, :p] * np.outer(d, d) if converged else np.full((p, p), np.inf)
    cov_phi = cov_phi if converged else None
    pareto_k, pareto_rows, escalated = float("nan"), prob.n, None
    if converged:
        pareto_k, pareto_rows = laplace_check(prob, phi_cov, cov_phi, seed, bool(checks.get("applied")))
        if not pareto_k <= PARETO_K_MAX:
            th_b, ok = bootstrap.replicates(phi[:p], float(np.exp(phi[p])), a["r"], a["mask"], a["shift"], a["diag"],
                                            prior_arr, gauge, seed=seed)
            escalated = {"method": "parametric bootstrap", "replicates": bootstrap.REPLICATES, "converged": ok}
            if ok >= bootstrap.MIN_OK * bootstrap.REPLICATES:
                cov = bootstrap.widened(cov, prob.theta_of(th_b))
            else:
                escalated["used"] = False  # too few refits converged: the Laplace covariance stays, flagged
    share = summary.prior_share(prob, phi) if converged else {}
    held = [label for key, idx, label in derived_labels(gauge) if share and share[key][idx] > PRIOR_HELD]
    return MapFit(theta=theta, cov=cov, sigma=sigma, converged=converged, steps=steps, start=start, starts=tried,
                  checks=checks, pareto_k=pareto_k, pareto_rows=pareto_rows, escalated=escalated, prior=pr.to_json(),
                  prior_share={k: np.asarray(v) for k, v in share.items() if k in ("offset", "scale", "misalignment")},
                  held=held, sphere=prob.sphere)


def _mode(prob, prior_arr, pr, screen: bool, ready=None, sphere=None):
    """``(φ, start, LM steps, tried)``: the starts solved (:func:`_solved_starts`, on a subsample of
    :data:`START_ROWS` readings when there are more, chosen there by the subsample's density, Newton then starting
    on every row from the winner's answer there), the best of them by posterior density, and Newton's steps from
    it to the mode (steps 2 and 3 of the module docstring). ``ready`` (:func:`fit_map`) is called before the
    starts are solved; ``sphere``, a future of ``prob.starts(None)``, stands for it."""
    r, field, gauge = prob.r, prob.field, prob.gauge
    sub = evenly_spaced(len(r), START_ROWS)
    # above START_ROWS the starts race on a subsample, weighted to stand for every row and in the coordinates of prob
    # (the LM rounds do not see the weight: the mode is found by Newton on every row, from their answer)
    prob_s = None if sub is None else problem.Problem.build(r[sub], field, gauge, pr, "gaussian", w=prob.n / len(sub),
                                                            norm=prob.norm, discrepancy=False)
    if ready is not None:
        ready()
    if sub is None:
        candidates, tried = _solved_starts(prob, prior_arr, screen)
    else:
        cands, tried = _solved_starts(prob_s, prior_arr, screen)
        phi_s, name, steps, ok = cands[_best(prob_s, cands, tried)]
        if not ok:  # a solve that did not converge: the subsample's mode first, Newton from it on every row
            phi_s = prob_s.find_mode([phi_s])
        candidates = [(phi_s, name, steps, ok)]
    fallback = prob.starts(None) if sphere is None else sphere.result()
    candidates += [(phi0, "sphere", 0, False) for phi0 in fallback]  # the sampler's own start, a fallback
    best = _best(prob if sub is None else prob_s, candidates, tried)  # the subsample's density stands for the whole
    phi, start, steps, _ = candidates[best]
    if sub is not None:
        # the winner's first steps with the subsample's Hessian there (find_mode's last, where it ran); the sphere's
        # with its own
        phi, finite = chord(prob, phi, prob_s.neg_log_post(phi)[2] if best == 0 else None)
        if not finite:  # not finite on every row where it was on the subsample: choose on every row
            phi, start, steps, _ = candidates[_best(prob, candidates)]
    return prob.find_mode([phi]), start, steps, tried


def chord(prob, phi, h=None, max_steps: int = CHORD_STEPS):
    """``(φ, finite)``: Newton steps with one Hessian kept (the chord method): ``h``, or the one at ``phi``, the
    value and gradient alone on every reading each step; ``finite`` is False (and ``φ`` the start) where the
    value or gradient at the start is not finite. They stop when a step would not lower the value (below a decrement of
    :data:`CHORD_NOISE`, where the value's rounding exceeds its fall: when it would not lower the decrement tenfold), or
    when the decrement ``gᵀH⁻¹g`` is below a tenth of :data:`~bayescal.posterior.sampler.DECREMENT_TOL`;
    :meth:`~bayescal.posterior.problem.Problem.find_mode` then confirms the mode with the exact Hessian (no step
    when it is there). From the LM answer on 16 384 readings weighted to stand for 10⁵, with the Hessian there:
    five steps (full coverage, accelerometer), six (magnetometer), two on a 60° cap of 6·10⁴ readings (then
    Newton)."""
    if h is None:
        f, g, h = prob.neg_log_post(phi)
    else:
        f, g = prob.neg_log_post_grad(phi)
    if not (np.isfinite(f) and np.all(np.isfinite(g))):
        return phi, False
    if not np.all(np.isfinite(h)):
        return phi, True
    try:
        step = -np.linalg.solve(h, g)
    except np.linalg.LinAlgError:
        return phi, True
    for _ in range(max_steps):
        dec = -g @ step
        if not dec >= 0 or dec < 0.1 * DECREMENT_TOL:  # not a descent direction, or there already
            break
        f_new, g_new = prob.neg_log_post_grad(phi + step)
        if not (np.isfinite(f_new) and np.all(np.isfinite(g_new))):
            break
        step_new = -np.linalg.solve(h, g_new)
        # the value falls; or, within CHORD_NOISE of the mode in decrement, where the value's rounding (10⁻¹¹ of
        # 10⁵ readings' sum) exceeds the fall, the decrement does, tenfold
        if not (f_new <= f or (dec < CHORD_NOISE and 0 <= -g_new @ step_new < 0.1 * dec)):
            break
        phi, f, g, step = phi + step, f_new, g_new, step_new
    return phi, True


def evenly_spaced(n: int, rows: int):
    """Indices of ``rows`` evenly spaced readings of ``n`` (None when ``n <= rows``: use them all)."""
    return None if n <= rows else np.linspace(0, n - 1, rows).round().astype(int)


def _lm_rounds(prob, th_n, prior_arr, rounds: int = 2):
    """Levenberg–Marquardt on the MAP at fixed σ: σ of the start, then (``rounds=2``) σ of that solution.
    Returns ``(θ', converged, steps)``."""
    a = prob.args
    r, mask = lm_rows(prob)
    steps, ok = 0, False
    for _ in range(rounds):
        d = likelihood.distances(np.asarray(th_n), prob.rn, prob.gauge, np)
        sigma = float(np.sqrt(np.sum(d * d) / max(prob.n, 1)))
        if not math.isfinite(sigma) or sigma <= 0:
            break
        # numpy arguments (jit moves them in C++: a call with three small arrays 23 µs, 217 µs through device_put);
        # never the last round's answer as it came back, committed to the device, which jit keys apart (compiled twice)
        th_n, ok, k, _ = _solve_map(np.asarray(th_n, dtype=float), r, mask, a["shift"], a["diag"], prior_arr,
                                    sigma, gauge=prob.gauge)
        steps += int(k)
    return np.asarray(th_n), bool(ok), steps


def lm_rows(prob) -> tuple:
    """``(readings, mask)`` of ``prob`` on the device for the LM solve: its own padded arrays, or, under
    :data:`~bayescal.fitting.nlls.SOLVE_MIN_ROWS` padded readings, the readings padded to that many
    (:func:`~bayescal.fitting.nlls.padded_rows`): one compiled solve serves every session up to it, where each
    padded size compiled its own (1.3–2.5 s; a live view passes through 10 of them up to 2 048 readings)."""
    r, mask = prob.args["r"], prob.args["mask"]
    return (r, mask) if int(mask.shape[0]) >= nlls.SOLVE_MIN_ROWS else nlls.padded_rows(prob.rn)


def _with_sigma(prob, th):
    """``(θ', log σ')`` with σ' the RMS geometric distance at ``θ'``."""
    d = likelihood.distances(np.asarray(th), prob.rn, prob.gauge, np)
    return np.concatenate([th, [math.log(max(float(np.sqrt(np.sum(d * d) / prob.n)), 1e-12))]])


def _solved_starts(prob, prior_arr, screen: bool = True):
    """The closed-form starts solved by :func:`_lm_rounds` on ``prob``: ``(candidates, tried)``.

    Screened (``screen``): the start of highest log posterior (each at the σ of its own distances, one
    compiled call for all) is solved first, and the others only when that solve does not converge. Each
    start's ``tried`` entry has its ``start_cost`` (minus that log posterior) and whether it was ``solved``."""
    starts = [(name, prob.norm.to_normalised(theta0, prob.gauge))
              for name, theta0 in ols.closed_form_starts(prob.r, prob.field, prob.gauge, sphere=prob.sphere)]
    if not starts:
        return [], {}
    at_start = _log_posts(prob, [_with_sigma(prob, th) for _, th in starts])
    cost = {name: -float(lp) if math.isfinite(lp) else None for (name, _), lp in zip(starts, at_start)}
    order = nlls.screened([np.inf if c is None else c for c in cost.values()]) if screen else list(range(len(starts)))
    tried, candidates = {}, []
    for pos, k in enumerate(order):
        name, th0 = starts[k]
        th, ok, steps = _lm_rounds(prob, np.asarray(th0, dtype=float), prior_arr)
        if not np.all(np.isfinite(th)):
            tried[name] = {"converged": False, "cost": None, "steps": steps, "start_cost": cost[name], "solved": True}
            continue
        tried[name] = {"start_cost": cost[name], "solved": True}  # converged, cost and steps: by _best
        candidates.append((_with_sigma(prob, th), name, steps, ok))  # (θ', log σ')
        if screen and pos == 0 and ok:  # converged from the best start: the others are not solved
            for j in order[1:]:
                tried[starts[j][0]] = {"converged": None, "cost": None, "steps": 0,
                                       "start_cost": cost[starts[j][0]], "solved": False}
            break
    return candidates, tried


def _log_posts(prob, phis) -> np.ndarray:
    """The log posterior at each of (at most :data:`START_SLOTS`) points ``(θ', log σ')``: one compiled call."""
    z = np.stack(list(phis) + [phis[0]] * (START_SLOTS - len(phis)))[:START_SLOTS]
    return np.asarray(prob.log_post_whitened(z, np.zeros(z.shape[1]), np.eye(z.shape[1])))[:len(phis)]


def _best(prob, candidates, tried=None) -> int:
    """Index of the candidate with the highest log posterior (one compiled call for all); records each one's cost
    in ``tried``. Raises :class:`~bayescal.errors.NotConverged` when there is no candidate, or none is finite."""
    if not candidates:
        raise NotConverged("no start could be computed from the readings; check the columns and units")
    lp = _log_posts(prob, [c[0] for c in candidates])
    if tried is not None:
        for (_, name, steps, ok), value in zip(candidates, lp):
            if "cost" not in tried.get(name, {}):  # the first candidate of each name (the sphere fallback: not)
                tried[name] = {"converged": ok, "cost": float(-value) if math.isfinite(value) else None,
                               "steps": steps, **tried.get(name, {})}
    if not np.any(np.isfinite(lp)):
        raise NotConverged("the posterior has no finite value at any start; check the columns and units")
    return int(np.argmax(np.where(np.isfinite(lp), lp, -np.inf)))


def checked_laplace(prob, phi):
    """The Laplace covariance ``H⁻¹`` at ``phi`` when it is a mode (finite, ``H`` positive definite, the
    gradient vanishing: ``gᵀH⁻¹g`` below :data:`GRADIENT_TOL`), else None."""
    f, g, h = prob.neg_log_post(phi)
    h = 0.5 * (h + h.T)
    if not (np.isfinite(f) and np.all(np.isfinite(h)) and np.all(np.isfinite(g))):
        return None
    cov = positive_definite_inverse(h)
    return cov if cov is not None and float(g @ cov @ g) < GRADIENT_TOL else None


def laplace_check(prob, phi, cov_phi, seed: int, applied: bool) -> tuple[float, int]:
    """``(k̂, rows)``: :func:`laplace_pareto_k` at the mode ``phi``, on every reading, or, above :data:`PSIS_ROWS`
    readings and where no real-data check changed the likelihood, on an evenly spaced subsample of that many
    whose likelihood is raised to the power ``n / PSIS_ROWS`` (its own mode and Laplace approximation).

    Each reading of the subsample stands for ``n / PSIS_ROWS`` of the session's, so its posterior has the
    session's width and shape, to the subsample's noise. A subsample at its own weight (the check before
    this one) has a wider posterior, and under partial coverage a wider posterior is nearer a Gaussian, not
    further: of 31 simulated band and cap sessions of 2·10⁴ and 6·10⁴ readings whose full check failed,
    16 384 unweighted readings passed 5 and 4 096 passed 10. Weighted, 4 096 readings give the full check's
    k̂ to a median 0.008 at the same draws (174 sessions, 6 000–60 000 readings, three seeds), where two
    seeds of the full check differ by a median 0.114; pass or fail agrees with the full check at another
    seed in 85 % of pairs, as the full check does with itself (84 %) (docs/verdict.md,
    ``python -m benchmarks.psis_subsample``).
    """
    if prob.n > PSIS_ROWS and not applied:
        k = subsample_pareto_k(prob, phi, PSIS_ROWS, seed)
        if k is not None:
            return k, PSIS_ROWS
    return laplace_pareto_k(prob, phi, cov_phi, seed), prob.n


def subsample_pareto_k(prob, phi, rows: int, seed: int = 0, weighted: bool = True):
    """:func:`laplace_pareto_k` on ``rows`` evenly spaced readings of ``prob`` (fewer than it has), at that
    subsample's own mode (Newton from ``phi``) and Laplace approximation, its likelihood raised to
    ``n / rows`` when ``weighted``; None where the subsample's mode has no Laplace approximation."""
    sub = evenly_spaced(prob.n, rows)
    prob_s = problem.Problem.build(prob.r[sub], prob.field, prob.gauge, prob.prior, prob.kind,
                                   w=prob.n / rows if weighted else 1.0, discrepancy=False)
    phi_s = prob_s.find_mode([prob_s.to_phi(prob.theta_of(phi), float(prob.sigma_of(phi)))])
    cov_s = checked_laplace(prob_s, phi_s)
    return None if cov_s is None else laplace_pareto_k(prob_s, phi_s, cov_s, seed)


def laplace_pareto_k(prob, phi, cov_phi, seed: int = 0) -> float:
    """k̂ of Pareto-smoothed importance sampling from a multivariate t on the Laplace approximation.

    Below about 0.7 the Laplace Gaussian is close enough to the posterior for its intervals (and
    importance sampling from it) to be trusted; above, it is not (Vehtari et al., "Pareto smoothed
    importance sampling", 2024).
    """
    ndim = len(phi)
    rng = np.random.default_rng(seed + 7)
    chol = np.linalg.cholesky(0.5 * (cov_phi + cov_phi.T))
    z = rng.normal(size=(PSIS_DRAWS, ndim)) / np.sqrt(rng.chisquare(PSIS_DF, size=(PSIS_DRAWS, 1)) / PSIS_DF)
    log_q = -0.5 * (PSIS_DF + ndim) * np.log1p(np.sum(z * z, axis=1) / PSIS_DF)
    lp = np.concatenate([prob.log_post_whitened(z[i:i + PSIS_CHUNK], phi, chol) for i in range(0, PSIS_DRAWS, PSIS_CHUNK)])
    log_ratio = lp - log_q
    finite = np.isfinite(log_ratio)
    if not finite.any():
        return float("inf")
    log_ratio = np.where(finite, log_ratio, np.min(log_ratio[finite]) - 700.0) - np.max(log_ratio[finite])
    return psis.pareto_k(log_ratio)
