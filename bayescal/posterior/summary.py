"""What a posterior run becomes: derived draws (:class:`~bayescal.draws.Draws`, an ArviZ DataTree when read) and
their summaries (ArviZ's numbers, in numpy: :mod:`bayescal.posterior.diagnostics`), which parameters the prior
holds, the report's lines, and the chain on disk.

:func:`summarise` makes ``posterior`` of the calibration file (the layout of
:mod:`bayescal.posterior.sample`); :func:`sampler_summary`, :func:`summary_stats`, :func:`prior_sd`,
:func:`describe_prior`, :func:`chain_line` and :func:`convergence_warning` serve
the joint accelerometer + magnetometer posterior (:mod:`bayescal.pair.posterior`) too.
"""

from __future__ import annotations

import math
from functools import partial

import numpy as np

from bayescal import draws as _draws
from bayescal import model as _model
from bayescal.draws import Draws
from bayescal.errors import InputError
from bayescal.files import write_atomic_with
from bayescal.linalg import pinv_psd
from bayescal.posterior import diagnostics as _diagnostics
from bayescal.posterior import priors as _priors
from bayescal.posterior.likelihood import compiled
from bayescal.posterior.sampler import TAU_FACTOR, steps_needed
from bayescal.runtime import jax, jnp, to_device, traced_once
from bayescal.vocabulary import AXES

CI_PROB = 0.94
RHAT_MAX = 1.01
ESS_MIN = 400
PRIOR_DOMINATED = 0.5  # posterior sd above this fraction of the prior sd: "from the prior"
PRIOR_SHARE = 0.5  # ... or the prior carries more than this fraction of the posterior precision


def derived_draws(prob, phis):
    """:func:`derived_batch` of draws ``phis`` (..., p + 1) of ``prob`` (normalised coordinates), with ``sigma``."""
    out = derived_batch(prob.theta_of(phis), prob.gauge)
    out["sigma"] = prob.sigma_of(phis)
    return out


def derived_batch(theta, gauge) -> dict:
    """:func:`bayescal.model.derived` for an array of parameter vectors (..., p), in numpy."""
    t = np.asarray(theta, dtype=float)
    shape = t.shape[:-1]
    a = np.zeros(shape + (3, 3))
    if gauge == "symmetric":
        for (i, j), col in zip(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)), range(3, 9)):
            a[..., i, j] = a[..., j, i] = t[..., col]
    else:
        inv_k = 1.0 / t[..., 3:6]
        m = np.broadcast_to(np.eye(3), shape + (3, 3)).copy()
        if gauge == "triangular":
            m[..., 1, 0], m[..., 2, 0], m[..., 2, 1] = t[..., 6], t[..., 7], t[..., 8]
        a = m * inv_k[..., None, :]
    scale = 1.0 / np.diagonal(a, axis1=-2, axis2=-1)
    misalignment = a * scale[..., None, :]
    for i in range(3):
        misalignment[..., i, i] = 1.0  # exactly, not 1 ± 1e-16
    return {"offset": t[..., :3].copy(), "scale": scale, "misalignment": misalignment, "matrix": a}


def to_datatree(prob, run) -> Draws:
    """The draws (:class:`~bayescal.draws.Draws`; a DataTree when read as ``cal.draws``) with dims ``axis`` (and
    ``column``) = x, y, z."""
    post = derived_draws(prob, run.phis)
    dims = {"offset": ["axis"], "scale": ["axis"], "misalignment": ["axis", "column"], "matrix": ["axis", "column"]}
    return Draws(post, run.lp, dims)


def sampler_summary(run) -> dict:
    """The sampler's settings and diagnostics for ``posterior`` in the calibration file."""
    return {
        "sampler": "emcee",
        "moves": run.moves,
        "walkers": run.walkers,
        "steps": run.steps,
        "max_steps": run.max_steps,
        "ess_target": run.ess_target,
        "burn_in": run.burn,
        "thin": run.thin,
        "draws": int(run.phis.shape[0] * run.phis.shape[1]),
        "acceptance": run.acceptance,
        "autocorr_time": float(np.max(run.tau)),
        "autocorr_time_per_dim": run.tau.tolist(),
        "adaptation_steps": run.steps - run.kept_steps,
        "converged": bool(run.kept_steps >= TAU_FACTOR * np.max(run.tau)),
        "steps_needed": steps_needed(run),
        "ci_prob": CI_PROB,
    }


def summary_stats(draws, names) -> dict:
    """``{name: {mean, sd, hdi_low, hdi_high (94 %), ess_bulk, r_hat}}`` (arrays of the variable's shape) of
    ``draws`` (:class:`~bayescal.draws.Draws` or a DataTree), ArviZ's numbers computed in numpy
    (:mod:`bayescal.posterior.diagnostics`); ``ess_bulk`` and ``r_hat`` are NaN for entries that do not vary
    (fixed by the gauge)."""
    post = _draws.arrays(draws)
    out = {}
    for name in names:
        entry = _diagnostics.summary(post[name], CI_PROB)
        fixed = entry["sd"] == 0
        entry["ess_bulk"] = np.where(fixed, np.nan, entry["ess_bulk"])
        entry["r_hat"] = np.where(fixed, np.nan, entry["r_hat"])
        out[name] = {k: (float(v) if np.ndim(v) == 0 else v) for k, v in entry.items()}
    return out


def summarise(draws, prob, run, checks) -> dict:
    """``posterior`` for the calibration file (:mod:`bayescal.posterior.sample`)."""
    out = sampler_summary(run)
    out.update({
        "likelihood": {
            "kind": prob.kind,
            "nu": float(prob.prior.nu) if prob.kind == "student-t" else None,
            "weight": float(checks.get("weight", 1.0)),
            "n_eff": float(checks.get("weight", 1.0) * prob.n),
            "discrepancy_sd": float(checks.get("discrepancy_sd", 0.0)),
            "checks": {k: v for k, v in checks.items() if k not in ("weight", "discrepancy_sd")},
        },
        "prior": prob.prior.to_json(),
    })
    out.update(summary_stats(draws, ("offset", "scale", "misalignment", "matrix", "sigma")))

    # which parameters the prior, not the data, determines
    out["prior_sd"] = prior_sd(prob.prior, prob.gauge)
    out["prior_share"] = prior_share(prob, run.mode)
    out["from_prior"] = _from_prior(out, prob.gauge)
    return out


def prior_derived(draws, gauge) -> dict:
    """``offset``, ``scale`` and ``misalignment`` of parameter draws ``draws`` (..., p) (e.g. from the prior)."""
    d = derived_batch(draws, gauge)
    return {k: d[k] for k in ("offset", "scale", "misalignment")}


def prior_sd(prior, gauge) -> dict:
    """The prior sd of ``offset``, ``scale`` and ``misalignment`` under ``prior`` (resolved), from 4000 draws (seed 1)."""
    draws = _priors.sample_prior(prior, gauge, 4000, seed=1)
    return {k: np.std(v, axis=0) for k, v in prior_derived(draws, gauge).items()}


@partial(jax.jit, static_argnames=("gauge",))
def _derived_jacobian(theta, gauge: str):
    return jax.jacfwd(lambda t: _model.derived_flat(t, gauge, jnp))(theta)


_derived_jacobian_once = traced_once(_derived_jacobian, "derived_jacobian")


def derived_jacobian(theta, gauge: str):
    """``∂ derived_flat / ∂ theta`` (24 × p) at ``theta``: jitted once per gauge and process, and traced once per
    machine (:func:`~bayescal.runtime.traced_once`; tracing jax's ``jacfwd`` eagerly compiled some twenty small
    programs on every call, more than a point fit costs)."""
    return _derived_jacobian_once(theta, gauge=gauge)


def prior_share(prob, phi) -> dict:
    """Per derived entry, the fraction of the posterior precision that comes from the prior (Laplace at ``phi``).

    ``1 − var_post / var_lik``, with ``var_lik`` from the likelihood's Hessian alone (infinite where the
    data carry no information): 0 when the data decide, 1 when only the prior does.
    """
    p = prob.p
    th_n = np.asarray(phi[:p])
    a = prob.args
    h_post = prob.neg_log_post(phi)[2]
    h_pri = np.asarray(compiled("prior_hess")(to_device(th_n), a["shift"], a["diag"], a["prior"], gauge=prob.gauge))
    h_post_t = h_post[:p, :p] - np.outer(h_post[:p, p], h_post[p, :p]) / h_post[p, p]  # σ profiled out
    h_lik_t = h_post_t - h_pri
    shift, diag = np.asarray(a["shift"]), np.asarray(a["diag"])
    g = np.asarray(derived_jacobian(to_device(shift + diag * th_n), prob.gauge)) * diag[None, :]
    var_post = np.einsum("ja,ab,jb->j", g, pinv_psd(h_post_t), g)
    w, v = np.linalg.eigh(0.5 * (h_lik_t + h_lik_t.T))
    tiny = max(float(np.max(np.abs(w))), 1e-300) * 1e-10
    proj = g @ v  # derived entries on the eigenvectors of the likelihood's information
    var_lik = np.where(np.any((np.abs(proj) > 1e-12 * np.abs(proj).max()) & (w <= tiny)[None, :], axis=1), np.inf,
                       np.sum(proj ** 2 / np.where(w > tiny, w, np.inf), axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(var_post > 0, 1.0 - var_post / var_lik, 0.0)
    return _model.unflatten_derived(np.clip(np.nan_to_num(share, nan=0.0), 0.0, 1.0))


def _from_prior(post, gauge):
    """Parameters whose uncertainty comes from the prior: the prior carries more than half the precision,
    or the posterior sd is above half the prior sd."""
    names = []
    for key, idx, label in _model.derived_labels(gauge):
        sd, prior_sd = post[key]["sd"][idx], post["prior_sd"][key][idx]
        share = post["prior_share"][key][idx]
        if share > PRIOR_SHARE or (prior_sd > 0 and sd > PRIOR_DOMINATED * prior_sd):
            names.append(label)
    return names


def report_lines(cal, post, sig) -> list[str]:
    """The posterior's part of ``cal.summary()``: sampler, likelihood and prior, the table, warnings and the
    significance sentences of ``sig``."""
    lk = post["likelihood"]
    lines = ["", f"  posterior: emcee, {chain_line(post)}"]
    like = "Student-t (nu %g)" % lk["nu"] if lk["kind"] == "student-t" else "Gaussian"
    extra = []
    if lk["discrepancy_sd"] > 0:
        extra.append(f"model discrepancy (degree-3 harmonics) sd {lk['discrepancy_sd']:.3g} x field per term")
    if lk["weight"] < 1:
        extra.append(f"residuals correlated in time: likelihood weight {lk['weight']:.3g} "
                     f"(effective readings {lk['n_eff']:.0f} of {cal.n})")
    lines.append(f"  likelihood: {like} on the distance to the ellipsoid, (|A(r-b)|-F) / |A^T c_hat|"
                 + ("; " + "; ".join(extra) if extra else ""))
    lines.append("  " + describe_prior(post["prior"]))
    if not post["converged"]:
        lines.append(convergence_warning(post))
    lines.append("")
    lines.append(f"  {'parameter':<18}{'mean':>13}{'sd':>11}   {'94% HDI':^25}{'ess_bulk':>9}{'r_hat':>7}")
    bad_rhat, bad_ess = [], []
    rows = [("offset", (i,), f"offset b_{ax}") for i, ax in enumerate(AXES)]
    rows += [("scale", (i,), f"scale  k_{ax}") for i, ax in enumerate(AXES)]
    rows += [(key, idx, f"misalign M_{label.split()[1]}") for key, idx, label in _model.derived_labels(cal.model)
             if key == "misalignment"]
    for key, idx, label in rows + [("sigma", (), "noise sigma")]:
        st = post[key]
        get = (lambda k: st[k][idx]) if idx else (lambda k: st[k])
        ess, rh = get("ess_bulk"), get("r_hat")
        lines.append(f"  {label:<18}{get('mean'):>13.6g}{get('sd'):>11.3g}   "
                     f"[{get('hdi_low'):>11.6g}, {get('hdi_high'):>11.6g}]{ess:>9.0f}{rh:>7.3f}")
        if np.isfinite(rh) and rh > RHAT_MAX:
            bad_rhat.append(f"{label.split()[-1]} ({rh:.3f})")
        if np.isfinite(ess) and ess < ESS_MIN:
            bad_ess.append((label.split()[-1], ess))
    if bad_rhat:
        lines.append(f"  WARNING: r_hat above {RHAT_MAX} for {', '.join(bad_rhat)}: the walkers disagree; run longer")
    if bad_ess:
        more = int(math.ceil(post["steps"] * ESS_MIN / max(1.0, min(e for _, e in bad_ess))))
        lines.append(f"  WARNING: ess_bulk below {ESS_MIN} for {', '.join(f'{n} ({e:.0f})' for n, e in bad_ess)}: "
                     f"too few effective draws; run --samples {more} or more")
    if post["from_prior"]:
        lines.append(f"  NOTE: the uncertainty of {', '.join(post['from_prior'])} comes from the prior, not the data "
                     f"(posterior sd above {PRIOR_DOMINATED:g} x prior sd): record more orientations")
    lines.append("")
    for s in sig.get("sentences", []):
        lines.append(f"  significance: {s}")
    return lines


def chain_line(post) -> str:
    """The chain in a line: walkers, steps, burn-in, thinning, draws and the autocorrelation time."""
    return (f"{post['walkers']} walkers x {post['steps']} steps, burn-in {post['burn_in']}, thin {post['thin']} -> "
            f"{post['draws']} draws; autocorrelation time {post['autocorr_time']:.1f} steps")


def convergence_warning(post) -> str:
    """The report's warning for a chain shorter than :data:`~bayescal.posterior.sampler.TAU_FACTOR`
    autocorrelation times (``post["converged"]`` false), with the ``--samples`` that would suffice."""
    return (f"  WARNING: the chain ({post['steps'] - post['adaptation_steps']} steps after {post['adaptation_steps']} "
            f"of adaptation) is shorter than {TAU_FACTOR} autocorrelation times ({TAU_FACTOR} x "
            f"{post['autocorr_time']:.1f}): the intervals are not reliable; run --samples {post['steps_needed']} or more")


def describe_prior(p) -> str:
    """The priors of ``p`` (:meth:`bayescal.posterior.priors.Prior.to_json`) in a line of the report."""
    if p.get("population"):
        pop = p["population"]
        return (f"prior: the population of {pop.get('boards')} boards in {pop.get('source') or 'a tray'} "
                f"(multivariate normal over offset, log scale and coupling); flat in log sigma")
    if p.get("nominal_scale") is not None:
        scale = f"log scale ~ N(log nominal, {p['scale_sd']:g})"
    else:
        centre = p["scale_centre"][0] if p.get("scale_centre") else float("nan")
        scale = (f"scale ratios sd {p['scale_sd']:g} (log), overall gain log-normal sd {p['gain_sd']:g} "
                 f"about {centre:.4g} ({p['gain_source']})")
    return (f"priors: offset ~ N(0, {p['offset_sd']:g} x field) in field units; {scale}; "
            f"coupling ~ N(0, {p['coupling_sd']:g}); flat in log sigma")


def netcdf_engine(path) -> str:
    """The xarray engine to write netCDF with (h5netcdf, else netCDF4), or :class:`~bayescal.errors.InputError`."""
    import importlib.util

    for module, engine in (("h5netcdf", "h5netcdf"), ("netCDF4", "netcdf4")):
        if importlib.util.find_spec(module) is not None:
            return engine
    raise InputError("saving the chain needs the h5netcdf package", path=path, hint="pip install h5netcdf")


def save_chain(draws, path) -> None:
    """Write the draws (:class:`~bayescal.draws.Draws` or a DataTree) to netCDF (needs h5netcdf or netCDF4)."""
    from pathlib import Path

    path = Path(path)
    if not (path.parent if str(path.parent) else Path(".")).is_dir():
        raise InputError("the folder for --chain does not exist", path=path)
    engine = netcdf_engine(path)
    tree = _draws.as_tree(draws)
    write_atomic_with(path, lambda tmp: tree.to_netcdf(tmp, engine=engine))  # a reader never sees half a file
