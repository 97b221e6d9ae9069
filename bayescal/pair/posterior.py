"""The posterior of the joint accelerometer + magnetometer fit (``fit --sensor both --samples N``).

:func:`sample_pair` fills a :class:`~bayescal.calibration.PairCalibration` from
:func:`bayescal.pair.joint.fit_pair` in place (``fit_pair(..., samples=N)`` calls it). The
calibration's own values stay the least-squares ones; the posterior goes beside them:

- ``pair.posterior`` (written to the file): the sampler settings and
  diagnostics (the keys of :func:`bayescal.posterior.summary.sampler_summary`), the
  likelihood and priors actually used, and for each quantity ``mean``, ``sd``,
  ``hdi_low``, ``hdi_high`` (94 %), ``ess_bulk``, ``r_hat`` (arrays of the
  quantity's shape):

  - the magnetometer's ``offset``, ``scale``, ``misalignment``, ``matrix`` and
    ``sigma`` at the top level (the layout of a single-sensor posterior), the
    accelerometer's under ``"accel"``; each sensor's part is also its own
    calibration's ``posterior`` (with ``"joint": true``);
  - ``rotation_vector_deg`` (``log R`` in degrees, about the accelerometer x, y,
    z axes), ``rotation_perturbation_deg`` (the left perturbation ``δ`` of
    ``R = exp([δ]×) R_LS``: what the Laplace ``rotation_sd_deg`` is the sd of),
    ``rotation`` (3×3), ``dip_deg``, ``mag_matrix_in_accel_frame`` (``R·A_m``)
    and ``invariant_sigma``;
  - ``laplace``: the joint least-squares sds, for comparison; ``cov``: the
    posterior covariance of ``(δ_x, δ_y, δ_z, I)`` in radians (4×4); and
    ``undetermined``: the rotation directions / dip whose *posterior* sd exceeds
    :data:`bayescal.pair.align.MAX_SD_DEG` / :data:`~bayescal.pair.align.MAX_DIP_SD_DEG`;
- ``pair.draws``: the ArviZ ``xarray.DataTree``, built when first read (memory only; ``chain=``
  writes it as netCDF);
- with a location, ``pair.reference["dip_minus_model_sd_deg"]`` becomes the
  posterior one (the Laplace one stays as ``dip_minus_model_laplace_sd_deg``).

Model
-----
The joint least-squares problem of :mod:`bayescal.pair.joint` made a posterior over
``(θ_a, θ_m, δ, I, log σ_a, log σ_m, log σ_i)`` — both sensors' parameters
(normalised, :mod:`bayescal.fitting.nlls`), the rotation correction ``δ`` (radians,
``R = exp([δ]×) R_LS``), the dip ``I`` and **three noise scales**, sampled like
the single sensor's ``log σ``:

- each sensor: the likelihood of :mod:`bayescal.posterior.likelihood` (the distance to the
  ellipsoid, Gaussian or Student-t, with the model checks of :mod:`bayescal.posterior.checks`: the
  degree-3 discrepancy term and the time-correlation weight, each applied only
  when the data fail it), its prior from :mod:`bayescal.posterior.priors` (accelerometer
  and magnetometer defaults, or ``prior``);
- the invariant ``ĉ_a·(R ĉ_m) + sin I`` on the static pairs, Gaussian with sd
  ``σ_i`` (Student-t with ``robust`` only when the pairs are rows, not averaged
  static poses: poses carry no motion outliers, and on a few of them a Student-t
  invariant can be fitted exactly, ``σ_i → 0``); when its residuals are correlated in time
  (Ljung–Box, 10 lags, 1 %) the invariant's likelihood is raised to the power
  ``1 / max r_j`` of the batch-means variance ratios of ``(δ, I)``, as the
  single-sensor posterior does;
- **flat priors** on ``δ`` (a rotation vector about the least-squares ``R``) and
  on ``I`` over ``(−90°, 90°)``, flat in each ``log σ``.

Sampling
--------
The walkers start at the joint least-squares optimum, moved to the posterior
mode by damped Newton steps, and sample in coordinates whitened by the Laplace
covariance of the joint posterior there (the joint least-squares covariance
with the three noise scales added: the inverse Hessian of the log posterior).
Everything after that is :func:`bayescal.posterior.sampler.run_ensemble`: the
t-independence + differential-evolution moves, a fifth of the steps adapting,
burn-in of two autocorrelation times, thinning by half of one, a chain shorter
than 50 autocorrelation times reported with the ``--samples`` that would
suffice. The walker count defaults to ``2 × 25 + 4 = 54`` (25 dimensions with
the default gauges). The log posterior is jitted once per shape (readings and
pairs padded as in :func:`bayescal.posterior.sampler.padded_size`), vmapped over half the ensemble,
float64.

Undetermined alignment
----------------------
When a sensor's fit ran off (``alignment["method"] == "none"``: a board kept
level), the alignment is undetermined and stays so: :func:`sample_pair`
**refuses** with :class:`~bayescal.errors.NotConverged` (exit code 1 from the
command line, which prints the least-squares report and names what is
undetermined); no posterior is sampled. Sample each sensor alone with
``bayescal fit FILE --sensor accel|mag --samples N`` to see what the prior holds.

A degenerate posterior is refused the same way: when the mode puts a noise scale
below 1/:data:`COLLAPSE` of its least-squares residual sd, the likelihood fits
the data exactly there (too few poses for the parameters) and every walker would
sit on that point, reporting sds of 1e-8 as if the data determined everything.
"""

from __future__ import annotations

import math

import numpy as np
from jax.scipy.special import gammaln

from bayescal import model as _model
from bayescal.draws import Draws
from bayescal.errors import InputError, NotConverged
from bayescal.fitting import nlls
from bayescal.pair.align import (
    MAX_DIP_SD_DEG,
    alignment_undetermined,
    rotation_from_vector,
    rotation_from_vector_jax,
    rotation_vectors,
)
from bayescal.posterior import priors as _priors
from bayescal.posterior.checks import ALPHA, BLOCKS, LJUNG_BOX_LAGS, batch_means_ratio, ljung_box
from bayescal.posterior.likelihood import FunctionCache, density_functions, log_likelihood
from bayescal.posterior.problem import Problem
from bayescal.posterior.sampler import (
    check_ess,
    laplace_covariance,
    newton,
    padded_size,
    run_ensemble,
    sampling_options,
)
from bayescal.posterior.summary import (
    ESS_MIN,
    PRIOR_DOMINATED,
    RHAT_MAX,
    chain_line,
    convergence_warning,
    derived_draws,
    describe_prior,
    prior_sd,
    sampler_summary,
    save_chain,
    summary_stats,
)
from bayescal.runtime import jnp
from bayescal.vocabulary import AXES, ESS_DEFAULT

COLLAPSE = 100.0  # a mode noise scale this many times below the least-squares one: degenerate (check_not_degenerate)
ALIGN_PRIOR = "flat in the rotation correction delta (rotation vector about the least-squares R) and in the dip on (-90, 90) deg"
SENSOR_KEYS = ("offset", "scale", "misalignment", "matrix", "sigma")
ALIGN_KEYS = ("rotation_vector_deg", "rotation_perturbation_deg", "rotation", "dip_deg", "mag_matrix_in_accel_frame",
              "invariant_sigma")


# ---------------------------------------------------------------------------
# priors
# ---------------------------------------------------------------------------

def pair_priors(prior=None):
    """``(accel prior, mag prior)`` (:class:`bayescal.posterior.priors.Prior`, unresolved) from ``prior``.

    ``prior``: None (each sensor's defaults); a dict or TOML/JSON file of settings (applied to both
    sensors, on top of each one's defaults); or one with ``accel`` and/or ``mag`` tables (each applied
    to its own sensor), e.g. ``[accel]\\nnominal_scale = 16384\\n[mag]\\ncoupling_sd = 0.2``.
    """
    where = None
    if isinstance(prior, _priors.Prior):
        return prior, prior
    if isinstance(prior, str) or hasattr(prior, "__fspath__"):
        where = prior
        prior = _priors.load_prior_file(prior)
    if prior and isinstance(prior, dict) and set(prior) & {"accel", "mag"}:
        other = sorted(set(prior) - {"accel", "mag"})
        if other:
            raise InputError(f"a prior with accel/mag tables cannot also hold {', '.join(map(repr, other))} at the top",
                             path=where, hint="put every setting inside [accel] or [mag]")
        for k in ("accel", "mag"):
            if k in prior and not isinstance(prior[k], dict):
                raise InputError(f"the prior's {k} entry must be a table of settings", path=where)
        try:
            return _priors.prior_for("accel", prior.get("accel")), _priors.prior_for("mag", prior.get("mag"))
        except InputError as e:
            raise InputError(e.what, path=where, hint=e.hint) from None
    try:
        return _priors.prior_for("accel", prior), _priors.prior_for("mag", prior)
    except InputError as e:
        raise InputError(e.what, path=where or e.path, hint=e.hint) from None


# ---------------------------------------------------------------------------
# the log posterior (jax)
# ---------------------------------------------------------------------------

def _split(phi, pa, pm):
    return (phi[:pa], phi[pa:pa + pm], phi[pa + pm:pa + pm + 3], phi[pa + pm + 3], phi[pa + pm + 4],
            phi[pa + pm + 5], phi[pa + pm + 6])


def _invariant(th_a, th_m, d, inc, a, ga, gm, xp):
    """``ĉ_a·(exp([δ]×) R₀ ĉ_m) + sin I`` on the (padded) pairs, times the mask."""
    def unit(x):
        return x / xp.sqrt(xp.sum(x * x, axis=1, keepdims=True))

    ca = unit((a["qa"] - th_a[None, :3]) @ _model.matrix(th_a, ga, xp).T)
    cm = unit((a["qm"] - th_m[None, :3]) @ _model.matrix(th_m, gm, xp).T)
    rot = rotation_from_vector_jax(d) @ a["r0"]
    return (xp.sum(ca * (cm @ rot.T), axis=1) + xp.sin(inc)) * a["qmask"]


def _log_lik_invariant(e, log_s, a, kind):
    n = a["qn"]
    s2 = jnp.exp(2 * log_s)
    if kind == "gaussian":
        return -0.5 * jnp.sum(e * e) / s2 - n * log_s
    nu = a["nu"]
    c = gammaln((nu + 1) / 2) - gammaln(nu / 2) - 0.5 * jnp.log(nu * jnp.pi)
    return n * c - n * log_s - 0.5 * (nu + 1) * jnp.sum(a["qmask"] * jnp.log1p(e * e / (nu * s2)))


def _log_post(phi, a, ga, gm, kind, kind_i):
    """``log p(θ_a, θ_m, δ, I, log σ_a, log σ_m, log σ_i | data)`` (module docstring)."""
    pa, pm = _model.n_params(ga), _model.n_params(gm)
    th_a, th_m, d, inc, ls_a, ls_m, ls_i = _split(phi, pa, pm)
    acc, mag = a["acc"], a["mag"]
    lp = (_priors.log_density(acc["shift"] + acc["diag"] * th_a, ga, acc["prior"])
          + _priors.log_density(mag["shift"] + mag["diag"] * th_m, gm, mag["prior"]))
    ll = acc["w"] * log_likelihood(th_a, ls_a, acc, ga, kind) + mag["w"] * log_likelihood(th_m, ls_m, mag, gm, kind)
    e = _invariant(th_a, th_m, d, inc, a, ga, gm, jnp)
    out = lp + ll + a["wi"] * _log_lik_invariant(e, ls_i, a, kind_i)
    out = jnp.where(jnp.abs(inc) < 0.5 * jnp.pi, out, -jnp.inf)  # flat prior on (-90°, 90°)
    return jnp.where(jnp.isfinite(out), out, -jnp.inf)


# the jitted batch and value/gradient/Hessian of _log_post, settings (ga, gm, kind, kind_i), built on first use
_fn = FunctionCache(lambda: dict(zip(("batch", "vgh"), density_functions(_log_post))))


# ---------------------------------------------------------------------------
# the problem
# ---------------------------------------------------------------------------

class PairProblem:
    """Both sensors' :class:`bayescal.posterior.problem.Problem` (data, prior, likelihood settings) and the pairs."""

    def __init__(self, cal, prior, kind):
        acc, al = cal.accel, cal.alignment
        rows, pairs = cal.fit_rows, cal.pairs
        if rows is None or pairs is None:
            raise InputError("the posterior needs the readings of the fit: sample a pair calibration from fit_pair, "
                             "not one loaded from a file", hint="bayescal fit FILE --sensor both --samples N")
        prior_a, prior_m = pair_priors(prior)
        self.acc, self.mag, self.al, self.kind = acc, cal.mag, al, kind
        # Averaged static poses carry no motion outliers, and with few of them a Student-t invariant
        # lets (δ, I) and the accelerometer fit all but a few pairs exactly: σ_i → 0, an unbounded
        # density (found on a 14-pose session). So the invariant on poses is Gaussian.
        self.poses_averaged = "intervals" in (cal.static or {})
        self.kind_i = "gaussian" if self.poses_averaged else kind
        self.prior_nu = float(prior_a.nu)
        self.ga, self.gm = acc.model, cal.mag.model
        self.pa, self.pm = _model.n_params(self.ga), _model.n_params(self.gm)
        self.prob_a = Problem.build(rows["accel"], acc.field, self.ga,
                                    _priors.resolve(prior_a, rows["accel"], acc.field), kind)
        self.prob_m = Problem.build(rows["mag"], cal.mag.field, self.gm,
                                    _priors.resolve(prior_m, rows["mag"], cal.mag.field), kind)
        qa = self.prob_a.norm.readings(pairs["accel"])
        qm = self.prob_m.norm.readings(pairs["mag"])
        n = len(qa)
        (qa, qmask), (qm, _) = (nlls.padded_rows(q, padded_size(n)) for q in (qa, qm))
        self.n_pairs = n
        self.args = {
            "acc": self.prob_a.args, "mag": self.prob_m.args,
            "qa": qa, "qm": qm, "qmask": qmask, "qn": jnp.asarray(float(n)),
            "r0": jnp.asarray(np.asarray(al.rotation, dtype=float)), "wi": jnp.asarray(1.0),
            "nu": jnp.asarray(float(prior_a.nu)),
        }
        self.checks = {"accel": {"applied": False}, "mag": {"applied": False}, "invariant": {"applied": False}}

    @property
    def ndim(self):
        return self.pa + self.pm + 7

    def start(self):
        """The joint least-squares optimum (and its noise scales) as a point of the posterior."""
        pa_phi = self.prob_a.to_phi(self.acc.theta, max(self.acc.sigma, 1e-9 * self.acc.field))
        pm_phi = self.prob_m.to_phi(self.mag.theta, max(self.mag.sigma, 1e-9 * self.mag.field))
        return np.concatenate([pa_phi[:-1], pm_phi[:-1], np.zeros(3), [math.radians(self.al.dip_deg)],
                               [pa_phi[-1], pm_phi[-1], math.log(max(self.al.sigma, 1e-12))]])

    def _args(self):
        a = dict(self.args)
        a["acc"], a["mag"] = dict(self.prob_a.args), dict(self.prob_m.args)  # after the model checks
        return a

    def neg_log_post(self, phi):
        f, g, h = _fn("vgh")(phi, self._args(), (self.ga, self.gm, self.kind, self.kind_i))
        return float(f), np.asarray(g), np.asarray(h)

    def find_mode(self, phi0, max_iter: int = 200):
        """Damped Newton (:func:`~bayescal.posterior.sampler.newton`) from ``phi0`` to the joint mode."""
        phi, f = newton(self.neg_log_post, np.asarray(phi0, dtype=float), max_iter)
        if not np.isfinite(f):
            raise InputError("the joint posterior is not finite at the least-squares optimum",
                             hint="check the readings, or widen the prior (--prior)")
        return phi

    def check_not_degenerate(self, phi):
        """Refuse a mode whose noise scale fell to under 1/:data:`COLLAPSE` of the least-squares residual sd:
        the likelihood there fits the data exactly and the density is (nearly) unbounded, so the walkers
        would all sit on one point and report sds of 1e-8 as if the data determined everything."""
        drop = self.start()[-3:] - np.asarray(phi)[-3:]
        bad = [name for name, d in zip(("accelerometer", "magnetometer", "invariant"), drop) if d > math.log(COLLAPSE)]
        if bad:
            hint = "drop --robust, or record more static poses" if self.kind == "student-t" else "record more static poses"
            raise NotConverged(f"no posterior sampled: the joint posterior is degenerate (its mode puts the "
                               f"{' and '.join(bad)} noise below 1/{COLLAPSE:g} of the least-squares residual sd: "
                               f"{self.n_pairs} pairs are fitted exactly); {hint}")

    def laplace(self, phi):
        """The Laplace covariance at the mode ``phi`` (:func:`~bayescal.posterior.sampler.laplace_covariance`)."""
        return laplace_covariance(self.neg_log_post(phi)[2])

    def parts(self, phis):
        """Per sensor the single-sensor coordinates ``(θ', log σ')`` of joint draws (..., ndim)."""
        pa, pm = self.pa, self.pm
        phis = np.asarray(phis)
        return (np.concatenate([phis[..., :pa], phis[..., pa + pm + 4:pa + pm + 5]], axis=-1),
                np.concatenate([phis[..., pa:pa + pm], phis[..., pa + pm + 5:pa + pm + 6]], axis=-1))

    # -- model checks (bayescal.posterior.checks, "Honest on real data") ----------
    def check_dependence(self, phi):
        """Each sensor's checks (its own :meth:`Problem.check_dependence`) and the invariant's time correlation."""
        phi_a, phi_m = self.parts(phi)
        self.checks["accel"] = self.prob_a.check_dependence(phi_a)
        self.checks["mag"] = self.prob_m.check_dependence(phi_m)
        th_a, th_m, d, inc, _, _, ls_i = _split(np.asarray(phi), self.pa, self.pm)
        n = self.n_pairs
        a = {k: np.asarray(self.args[k]) for k in ("qa", "qm", "qmask", "r0")}
        e = np.asarray(_invariant(th_a, th_m, d, inc, a, self.ga, self.gm, np))[:n]
        q, pval = ljung_box(e, LJUNG_BOX_LAGS)
        out = {"applied": False, "weight": 1.0, "ljung_box_q": q, "ljung_box_p": pval}
        if pval < ALPHA and n >= 20:
            ca = _model.apply(a["qa"][:n], th_a[:3], _model.matrix(th_a, self.ga, np))
            cm = _model.apply(a["qm"][:n], th_m[:3], _model.matrix(th_m, self.gm, np))
            ca /= np.linalg.norm(ca, axis=1, keepdims=True)
            cm /= np.linalg.norm(cm, axis=1, keepdims=True)
            v = cm @ (rotation_from_vector(d) @ a["r0"]).T
            jac = np.hstack([np.cross(v, ca), np.full((n, 1), math.cos(inc))])  # ∂e/∂(δ, I) (align._laplace)
            s2 = math.exp(2 * ls_i)
            scores = -(e / s2)[:, None] * jac
            h_lik = jac.T @ jac / s2
            ratio = batch_means_ratio(scores, h_lik, 1e-12 * np.trace(h_lik) * np.eye(4), BLOCKS)
            out["variance_ratio"] = ratio.tolist()
            if float(np.max(ratio)) > 1:
                out["weight"] = 1.0 / float(np.max(ratio))
                out["applied"] = True
                self.args["wi"] = jnp.asarray(out["weight"])
        out["n_eff"] = out["weight"] * n
        self.checks["invariant"] = out
        return any(c.get("applied") for c in self.checks.values())

    # -- draws -----------------------------------------------------------------
    def draws(self, phis) -> dict:
        """Every reported quantity for joint draws ``phis`` (..., ndim), numpy."""
        phi_a, phi_m = self.parts(phis)
        out = {}
        for name, prob, ph in (("accel", self.prob_a, phi_a), ("mag", self.prob_m, phi_m)):
            d = derived_draws(prob, ph)
            out.update({f"{name}_{k}": v for k, v in d.items()})
        pa, pm = self.pa, self.pm
        phis = np.asarray(phis)
        delta = phis[..., pa + pm:pa + pm + 3]
        rot = rotation_from_vector(delta) @ np.asarray(self.al.rotation)
        out["rotation_perturbation_deg"] = np.degrees(delta)
        out["rotation"] = rot
        out["rotation_vector_deg"] = np.degrees(rotation_vectors(rot))
        out["dip_deg"] = np.degrees(phis[..., pa + pm + 3])
        out["mag_matrix_in_accel_frame"] = rot @ out["mag_matrix"]
        out["invariant_sigma"] = np.exp(phis[..., pa + pm + 6])
        return out


# ---------------------------------------------------------------------------
# public entry point
# ---------------------------------------------------------------------------

def sample_pair(cal, samples: int = 2000, walkers: int | None = None, robust: bool = False, prior=None, seed: int = 0,
                progress=None, chain=None, dependence: str = "auto", ess: float | None = ESS_DEFAULT):
    """Sample the joint posterior of a pair calibration from :func:`bayescal.pair.joint.fit_pair`; fill it in place.

    ``samples``: the most ensemble steps (each walker takes that many; ``ess`` stops sooner, as for
    :func:`bayescal.posterior.sample.sample`); ``walkers``: default ``2 × dimensions + 4``
    (54 with the default gauges); ``robust``: Student-t likelihoods (nu from the accelerometer prior, 4);
    ``prior``: see :func:`pair_priors`; ``chain``: a ``.nc`` path for the draws; ``dependence``:
    ``"auto"`` (the model checks) or ``"iid"``. Raises :class:`~bayescal.errors.NotConverged` when the
    alignment is undetermined because a sensor's fit ran off (module docstring). Returns ``cal``.
    """
    if getattr(cal, "kind", None) != "pair":
        raise InputError("sample_pair needs a calibration of an accelerometer and magnetometer together",
                         hint="fit paired readings with bayescal.pair.joint.fit_pair or 'bayescal fit FILE --sensor both'")
    samples, progress = sampling_options(samples, dependence, progress)
    method = cal.alignment.method
    if method == "none":
        failed = [n for n, c in (("accelerometer", cal.accel), ("magnetometer", cal.mag)) if not c.converged]
        raise NotConverged(f"no posterior sampled: the {' and '.join(failed) or 'sensor'} fit"
                           f"{'s' if len(failed) > 1 else ''} did not converge, so the rotation and the dip are "
                           "not determined; record poses with the board turned onto its sides and ends (or sample "
                           "each sensor alone with --sensor accel or mag)")
    kind = "student-t" if robust else "gaussian"

    prob = PairProblem(cal, prior, kind)
    phi = prob.find_mode(prob.start())
    if dependence == "auto" and prob.check_dependence(phi):
        phi = prob.find_mode(phi)
    prob.check_not_degenerate(phi)
    a, settings = prob._args(), (prob.ga, prob.gm, kind, prob.kind_i)
    batch = _fn("batch")

    def log_prob_half(z, mean_j, chol_j):
        return batch(z, mean_j, chol_j, a, settings)

    run = run_ensemble(log_prob_half, phi, prob.laplace(phi), samples, walkers, seed, progress, check_ess(ess))
    idata = to_datatree(prob, run)
    post = summarise(idata, prob, run, method)

    common = {k: v for k, v in post.items() if k not in ALIGN_KEYS + SENSOR_KEYS + ("accel",)}
    cal.accel.posterior = {**common, **post["accel"], "joint": True}
    cal.mag.posterior = {**common, **{k: post[k] for k in SENSOR_KEYS if k in post}, "joint": True}
    cal.posterior = post
    cal.draws = idata
    ref = cal.reference
    if isinstance(ref, dict):
        inc_sd = ref["model"].get("inclination_sd_deg") or 0.0
        ref.setdefault("dip_minus_model_laplace_sd_deg", ref["dip_minus_model_sd_deg"])
        ref["dip_minus_model_sd_deg"] = float(np.hypot(post["dip_deg"]["sd"], inc_sd))
        ref["dip_minus_model_posterior_mean_deg"] = post["dip_deg"]["mean"] - ref["model"]["inclination_deg"]
        ref["dip_minus_model_sd_source"] = "posterior"
    if chain:
        save_chain(idata, chain)
    return cal


# ---------------------------------------------------------------------------
# ArviZ and the summary
# ---------------------------------------------------------------------------

def to_datatree(prob, run):
    """The draws (:class:`~bayescal.draws.Draws`; an ArviZ ``xarray.DataTree`` when read as ``cal.draws``):
    ``accel_*``, ``mag_*`` (offset, scale, misalignment, matrix, sigma), ``rotation_vector_deg``,
    ``rotation_perturbation_deg``, ``rotation``, ``dip_deg``, ``mag_matrix_in_accel_frame``, ``invariant_sigma``;
    dims ``axis`` (and ``column``) = x, y, z; walkers are the chains."""
    post = prob.draws(run.phis)
    dims = {}
    for name, v in post.items():
        extra_dims = v.ndim - 2
        dims[name] = ["axis", "column"][:extra_dims]
    return Draws(post, run.lp, dims)


def summarise(idata, prob, run, method) -> dict:
    """``posterior`` for the pair calibration file (module docstring)."""
    names = [f"{s}_{k}" for s in ("accel", "mag") for k in SENSOR_KEYS] + list(ALIGN_KEYS)
    stats = summary_stats(idata, names)
    out = sampler_summary(run)
    like = {"kind": prob.kind, "nu": float(prob.prior_nu) if prob.kind == "student-t" else None,
            "invariant_kind": prob.kind_i}
    for name, p, n in (("accel", prob.prob_a, prob.prob_a.n), ("mag", prob.prob_m, prob.prob_m.n),
                       ("invariant", None, prob.n_pairs)):
        ch = prob.checks.get(name, {})
        like[name] = {"weight": float(ch.get("weight", 1.0)), "n_eff": float(ch.get("weight", 1.0) * n),
                      "discrepancy_sd": float(ch.get("discrepancy_sd", 0.0)),
                      "checks": {k: v for k, v in ch.items() if k not in ("weight", "discrepancy_sd")}}
    out.update({
        "problem": "joint accelerometer + magnetometer (bayescal.pair.posterior)",
        "alignment_method": method,
        "noise": "three scales sampled: log sigma of the accelerometer, the magnetometer and the invariant",
        "likelihood": like,
        "prior": {"accel": prob.prob_a.prior.to_json(), "mag": prob.prob_m.prior.to_json(), "alignment": ALIGN_PRIOR,
                  "noise": "flat in each log sigma"},
    })
    out.update(stats_for(stats, "mag"))
    out["accel"] = stats_for(stats, "accel")
    for k in ALIGN_KEYS:
        out[k] = stats[k]
    al = prob.al
    out["laplace"] = {"rotation_sd_deg": [float(v) for v in al.rotation_sd_deg], "dip_sd_deg": float(al.dip_sd_deg),
                      "rotation_vector_deg": al.rotation_vector_deg.tolist(), "dip_deg": float(al.dip_deg)}
    # posterior sd of (δ, I) -> the same undetermined rule as the Laplace alignment
    draws = idata.posterior
    d = np.radians(draws["rotation_perturbation_deg"].reshape(-1, 3))
    i = np.radians(draws["dip_deg"].reshape(-1, 1))
    cov = np.cov(np.hstack([d, i]), rowvar=False)
    out["cov"] = cov
    out["undetermined"] = alignment_undetermined(cov, max_dip_sd_deg=MAX_DIP_SD_DEG)
    # which sensor parameters the prior, not the data, determines (posterior sd above half the prior sd)
    out["from_prior"] = {}
    for name, p in (("accel", prob.prob_a), ("mag", prob.prob_m)):
        psd = prior_sd(p.prior, p.gauge)
        src = out["accel"] if name == "accel" else out
        out["from_prior"][name] = [label for key, idx, label in _model.derived_labels(p.gauge)
                                   if psd[key][idx] > 0 and src[key]["sd"][idx] > PRIOR_DOMINATED * psd[key][idx]]
    return out


def stats_for(stats, sensor) -> dict:
    return {k: stats[f"{sensor}_{k}"] for k in SENSOR_KEYS}


# ---------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------

def _fmt_sd(v, fmt=".3g"):
    return "unknown" if v is None or not np.isfinite(v) else format(v, fmt)


def report_lines(cal, post) -> list[str]:
    """The posterior table of the pair report: the alignment next to its Laplace sd, then both sensors."""
    acc, al = cal.accel, cal.alignment
    lk = post["likelihood"]
    lines = ["", "posterior (emcee, joint accelerometer + magnetometer)", "-----------------------------------------------------",
             f"  {chain_line(post)}"]
    like = "Student-t (nu %g)" % lk["nu"] if lk["kind"] == "student-t" else "Gaussian"
    notes = []
    for name in ("accel", "mag", "invariant"):
        b = lk[name]
        if b["discrepancy_sd"] > 0:
            notes.append(f"{name}: model discrepancy sd {b['discrepancy_sd']:.3g} x field per term")
        if b["weight"] < 1:
            notes.append(f"{name}: residuals correlated in time, likelihood weight {b['weight']:.3g} "
                         f"(effective {b['n_eff']:.0f})")
    inv = "" if lk.get("invariant_kind", lk["kind"]) == lk["kind"] else " (Gaussian: averaged static poses)"
    lines.append(f"  likelihood: {like}, each sensor on its distance to the ellipsoid, the invariant on "
                 f"c_a.(R c_m) + sin I{inv}; three noise scales sampled" + ("; " + "; ".join(notes) if notes else ""))
    lines.append(f"  accelerometer {describe_prior(post['prior']['accel'])}")
    lines.append(f"  magnetometer {describe_prior(post['prior']['mag'])}")
    lines.append(f"  alignment priors: {ALIGN_PRIOR}")
    if not post["converged"]:
        lines.append(convergence_warning(post))
    lines.append("")
    lines.append(f"  {'parameter':<22}{'least sq.':>12}{'Laplace sd':>11}{'post. mean':>13}{'post. sd':>10}   "
                 f"{'94% HDI':^25}{'ess_bulk':>9}{'r_hat':>7}")
    rows = []
    rv, rsd = al.rotation_vector_deg, al.rotation_sd_deg
    for k, ax in enumerate(AXES):
        rows.append((f"rotation {ax} (deg)", rv[k], rsd[k], post["rotation_vector_deg"], (k,)))
    rows.append(("dip (deg)", al.dip_deg, al.dip_sd_deg, post["dip_deg"], ()))
    for name, c, src in (("accel", acc, post["accel"]), ("mag", cal.mag, post)):
        for k, ax in enumerate(AXES):
            rows.append((f"{name} offset b_{ax}", c.offset[k], c.uncertainty["offset"][k], src["offset"], (k,)))
        for k, ax in enumerate(AXES):
            rows.append((f"{name} scale k_{ax}", c.scale[k], c.uncertainty["scale"][k], src["scale"], (k,)))
        for i, j in _model.FREE_MISALIGNMENT[c.model]:
            if c.model == "symmetric" and i < j:
                continue
            lbl = f"{name} misalign M_{AXES[i]}{AXES[j]}"
            rows.append((lbl, c.misalignment[i, j], c.uncertainty["misalignment"][i, j], src["misalignment"], (i, j)))
        rows.append((f"{name} noise sigma", c.sigma, float("nan"), src["sigma"], ()))
    rows.append(("invariant noise sigma", al.sigma, float("nan"), post["invariant_sigma"], ()))
    bad_rhat, bad_ess = [], []
    for label, ls, lsd, st, idx in rows:
        get = (lambda key: np.asarray(st[key])[idx]) if idx else (lambda key: st[key])
        ess, rh = float(get("ess_bulk")), float(get("r_hat"))
        lsd_s = _fmt_sd(lsd) if lsd == lsd else ""  # NaN: no Laplace sd for the noise
        lines.append(f"  {label:<22}{ls:>12.6g}{lsd_s:>11}{float(get('mean')):>13.6g}{float(get('sd')):>10.3g}   "
                     f"[{float(get('hdi_low')):>11.6g}, {float(get('hdi_high')):>11.6g}]{ess:>9.0f}{rh:>7.3f}")
        if np.isfinite(rh) and rh > RHAT_MAX:
            bad_rhat.append((label, rh))
        if np.isfinite(ess) and ess < ESS_MIN:
            bad_ess.append((label, ess))

    def named(bad, fmt, worst):
        if len(bad) <= 4:
            return ", ".join(f"{n} ({format(v, fmt)})" for n, v in bad)
        n, v = worst(bad, key=lambda b: b[1])
        return f"{len(bad)} of {len(rows)} quantities (worst: {n}, {format(v, fmt)})"

    if bad_rhat:
        lines.append(f"  WARNING: r_hat above {RHAT_MAX} for {named(bad_rhat, '.3f', max)}: the walkers disagree; "
                     f"run --samples {max(2 * post['steps'], post['steps_needed'])} or more")
    if bad_ess:
        more = int(math.ceil(post["steps"] * ESS_MIN / max(1.0, min(e for _, e in bad_ess))))
        lines.append(f"  WARNING: ess_bulk below {ESS_MIN} for {named(bad_ess, '.0f', min)}: "
                     f"too few effective draws; run --samples {more} or more")
    for name, labels in post["from_prior"].items():
        if labels:
            lines.append(f"  NOTE: {name}: the uncertainty of {', '.join(labels)} comes from the prior, not the data "
                         "(posterior sd above 0.5 x prior sd): record more orientations")
    for u in post["undetermined"]:
        lines.append(f"  posterior: undetermined: {u}")
    dsd, lap = post["dip_deg"]["sd"], al.dip_sd_deg
    lines.append(f"  dip: posterior {post['dip_deg']['mean']:.3f} ± {dsd:.3f} deg (94% HDI "
                 f"[{post['dip_deg']['hdi_low']:.3f}, {post['dip_deg']['hdi_high']:.3f}]), Laplace sd {_fmt_sd(lap, '.3f')}")
    return lines
