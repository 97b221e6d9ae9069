"""A population prior learned from a tray (``bayescal fit-many --pool``), and each board refitted under it.

Boards of one lot scatter around a lot-wide distribution. Fitted one by one, a board that could only be
tilted through a cap gets wide intervals along what its data do not pin down; pooled, it borrows what
the rest of the lot says. The design has three stages, so that the two expensive ones run wherever
``fit-many`` runs its batches (this process, local processes, or Dask workers):

1. **Each board alone** (:func:`summarise`, on the workers): ``bayescal.fit``'s default, the MAP of the
   geometric residual with its checked Laplace covariance. Its likelihood is summarised in the prior
   coordinates ``u = (offset / gain, log scale, coupling)`` (:func:`bayescal.posterior.priors.coordinates`:
   comparable across boards, whatever the raw units) in information form: the Laplace precision of
   ``u`` less the default prior's precision (clipped to positive semi-definite), ``Λ``, and
   ``η = Λ û`` likewise. A direction the board's data leave unconstrained has ``Λ ≈ 0`` there, so it
   weighs nothing in stage 2.
2. **The population** (:func:`learn`, here: q = 9 numbers per board): a normal ``u ~ N(μ, Σ)``
   whose ``μ`` and ``Σ`` maximise the marginal likelihood of the boards' summaries (empirical Bayes,
   by EM; each E step is the closed-form normal–normal shrinkage of every board; the correlations are
   shrunk towards 0 by the Schäfer–Strimmer intensity, for the directions a tray of a few dozen boards
   cannot see). Robust to
   defective boards: it starts from the coordinate-wise median and MAD; then a board is excluded when
   one of its coordinates is implausible under the population (posterior predictive: its own estimate
   against ``N(μ_j, Σ_jj + C_jj)``, a two-sided Student-t tail on the boards' degrees of freedom, times
   the number of coordinates, below :data:`OUTLIER_P`), and the population is refitted, until the set of
   excluded boards no longer changes; a board excluded early that is plausible under the final
   population is included again. The uncertainty of ``μ`` and ``Σ`` is a bootstrap over the boards
   (:data:`BOOTSTRAP` replicates).
3. **Each board under the population** (:func:`refit`, on the workers): ``bayescal.fit`` again, with
   the predictive of a board of the lot as its prior (:func:`prior_of`: the uncertainty of ``μ`` and of
   ``Σ`` carried) in place of the default one: the exact posterior mode and its Laplace covariance under
   the population, not a linearised shrinkage. An outlier keeps its own fit (the population does not
   describe it) and is marked, with the reason: ``"x-offset 12.3 population sd from the lot mean"``.
   A board's ``shrinkage`` is the population's share of its posterior precision, averaged over its
   free parameters (0: its data decide; 1: the population does).

Boards are pooled by (sensor, gauge, field); a group of fewer than :data:`MIN_BOARDS` boards is not
pooled (its rows keep their own fits, and say so); a tray with no group that large is refused.
Why this design, and what it measures: docs/pool.md.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from functools import partial
from pathlib import Path

import numpy as np

from bayescal import model as _model
from bayescal.errors import InputError
from bayescal.files import write_atomic
from bayescal.fitting.sensor import fit
from bayescal.fleet.limits import as_limits
from bayescal.fleet.table_columns import POOL_COLUMNS, VALUE_COLUMNS
from bayescal.fleet.tray import FleetRow, error_message, read_session
from bayescal.medians import median
from bayescal.posterior import priors as _priors
from bayescal.posterior.summary import prior_derived
from bayescal.runtime import enable_compilation_cache, jax, jnp

MIN_BOARDS = 8
OUTLIER_P = 1e-3  # posterior-predictive tail probability below which a board is an outlier
BOOTSTRAP = 100
EM_STEPS = 2000
EM_TOL = 1e-9
VAR_FLOOR = 1e-14  # smallest population variance of a coordinate (u units: field units, log, radians)
FORMAT = "bayescal.population"
VERSION = 1


# -- stage 1 and 3: one board (run on the workers) ------------------------------------------------

def _fit(item, sensor, model, field, columns, skip_bad_rows, prior=None):
    r, sensor, lines, rails, source, skipped = read_session(item, sensor, columns, skip_bad_rows)
    kwargs = {} if rails is None else {"rails": rails}
    cal = fit(r, sensor=sensor, model=model, field=field, prior=prior, lines=lines, source=source, **kwargs)
    if skipped:
        cal.quality["skipped_rows"] = int(skipped)
    return cal


def summarise(item, sensor=None, model=None, field=None, columns=None, skip_bad_rows=False, limits=None,
              id=None) -> dict:
    """Stage 1 for one board: ``{"id", "record"`` (its table row, fitted alone) ``, "summary"}`` (None when
    it cannot be pooled). Never raises for a bad board: the record carries the error."""
    row = FleetRow(str(id if id is not None else item))
    try:
        cal = _fit(item, sensor, model, field, columns, skip_bad_rows)
        row.calibration = cal
        row.failures = as_limits(limits).check(cal)
    except Exception as e:  # noqa: BLE001 - one bad board is a row, never the end of the run
        row.error = error_message(e)
        return {"id": row.id, "record": row.record(), "summary": None}
    return {"id": row.id, "record": row.record(), "summary": likelihood_summary(cal)}


@partial(jax.jit, static_argnames=("gauge",))
def _coordinates_and_jacobian(theta, gauge: str):
    """The prior coordinates of ``theta`` and their Jacobian (compiled once a gauge)."""
    return _priors.coordinates(theta, gauge), jax.jacfwd(lambda t: _priors.coordinates(t, gauge))(theta)


def likelihood_summary(cal) -> dict | None:
    """The board's likelihood in the prior coordinates, in information form (stage 1 of the module
    docstring): ``u`` (its estimate), ``info`` (Λ) and ``eta`` (η), with ``post_cov`` (its own
    posterior covariance of u); None when its fit has no finite covariance."""
    theta = np.asarray(cal.theta, dtype=float)
    cov = np.asarray(cal.cov, dtype=float)
    if not (cal.converged and np.all(np.isfinite(cov)) and np.all(np.isfinite(theta))):
        return None
    gauge = cal.model
    u, jac = (np.asarray(x) for x in _coordinates_and_jacobian(jnp.asarray(theta), gauge))
    post_cov = jac @ cov @ jac.T
    post_prec = np.linalg.inv(0.5 * (post_cov + post_cov.T))
    default = _priors.from_json(cal.sensor, (cal.objective or {}).get("prior") or {})
    m0, c0 = default.moments(gauge)
    p0 = np.linalg.inv(c0)
    w, v = np.linalg.eigh(0.5 * (post_prec - p0 + (post_prec - p0).T))
    info = (v * np.clip(w, 0.0, None)) @ v.T
    kept = v[:, w > 0]
    eta = kept @ (kept.T @ (post_prec @ u - p0 @ m0))  # on the directions the data inform (Λ's range)
    return {"sensor": cal.sensor, "gauge": gauge, "field": float(cal.field), "u": u.tolist(),
            "info": info.tolist(), "eta": eta.tolist(), "post_cov": post_cov.tolist()}


def refit(item, population: dict, sensor=None, model=None, field=None, columns=None, skip_bad_rows=False,
          limits=None, id=None) -> dict:
    """Stage 3 for one board: its table row fitted under ``population`` (:func:`prior_of`), with its
    ``shrinkage``."""
    row = FleetRow(str(id if id is not None else item))
    try:
        cal = _fit(item, sensor, model, field, columns, skip_bad_rows, prior=prior_of(population))
        row.calibration = cal
        row.failures = as_limits(limits).check(cal)
    except Exception as e:  # noqa: BLE001
        row.error = error_message(e)
        return {**row.record(), "shrinkage": None}
    return {**row.record(), "shrinkage": shrinkage(cal)}


def shrinkage(cal) -> float | None:
    """The population's share of the posterior precision, averaged over the free parameters."""
    share = (cal.quality or {}).get("prior_share") or {}
    vals = [float(np.asarray(share[key])[idx]) for key, idx, _ in _model.derived_labels(cal.model) if key in share]
    return float(np.mean(vals)) if vals else None


def summarise_batch(paths, ids=None, cache: bool = True, threads=None, **options) -> list[dict]:
    """:func:`summarise` for each path: the unit of work of a worker (``threads`` is accepted for the
    same call as :func:`bayescal.fleet.tray.fit_batch` and not used)."""
    _cache(cache)
    ids = ids or paths
    return [summarise(p, id=i, **options) for p, i in zip(paths, ids)]


def refit_batch(paths, populations: dict, ids=None, cache: bool = True, threads=None, **options) -> list[dict]:
    """:func:`refit` for each path whose id ``populations`` maps to a population (the others: None)."""
    _cache(cache)
    ids = ids or paths
    return [refit(p, populations[str(i)], id=i, **options) if populations.get(str(i)) else None
            for p, i in zip(paths, ids)]


def _cache(cache: bool) -> None:
    if cache:
        enable_compilation_cache()


# -- stage 2: the population ------------------------------------------------------------------------

def groups(summaries: list[dict]) -> dict:
    """``{(sensor, gauge, field): [index, ...]}`` of the boards that have a summary."""
    out = {}
    for k, s in enumerate(summaries):
        if s.get("summary"):
            m = s["summary"]
            out.setdefault((m["sensor"], m["gauge"], m["field"]), []).append(k)
    return out


def _em(info, eta, mu, sigma, steps: int = EM_STEPS):
    """Empirical Bayes by EM: ``(μ, Σ)``. The M step's correlations are shrunk towards 0 by the
    Schäfer–Strimmer intensity (:func:`_shrinkage_intensity`) of the boards' posterior means: a
    9-dimensional covariance from a few dozen boards has directions it cannot see (its sample
    correlations are about ``1/√n`` even when the truth has none), and a prior that believed them
    would be too narrow there. The variances are kept."""
    n, q = eta.shape
    for _ in range(steps):
        s_inv = np.linalg.inv(sigma)
        v = np.linalg.inv(info + s_inv[None])
        m = np.einsum("nij,nj->ni", v, eta + (s_inv @ mu)[None])
        mu_new = m.mean(axis=0)
        d = m - mu_new
        full = (d.T @ d + v.sum(axis=0)) / n
        sd = np.sqrt(np.diag(full))
        corr = full / np.outer(sd, sd)
        lam = _shrinkage_intensity(d)
        sigma_new = np.outer(sd, sd) * ((1 - lam) * corr + lam * np.eye(q)) + VAR_FLOOR * np.eye(q)
        done = (np.max(np.abs(mu_new - mu) / np.sqrt(np.diag(sigma_new))) < EM_TOL
                and np.max(np.abs(sigma_new - sigma) / np.sqrt(np.outer(np.diag(sigma_new), np.diag(sigma_new))))
                < EM_TOL)
        mu, sigma = mu_new, sigma_new
        if done:
            break
    return mu, sigma


def _shrinkage_intensity(d) -> float:
    """Schäfer and Strimmer's (2005) shrinkage intensity of the correlations of the rows of ``d`` towards
    0: the estimated variance of the sample correlations over their sum of squares, in [0, 1]."""
    n = len(d)
    if n < 3:
        return 1.0
    x = (d - d.mean(axis=0)) / np.maximum(d.std(axis=0, ddof=1), 1e-300)
    w = x[:, :, None] * x[:, None, :]
    r = w.sum(axis=0) / (n - 1)
    var = n / (n - 1) ** 3 * np.sum((w - w.mean(axis=0)) ** 2, axis=0)
    off = ~np.eye(d.shape[1], dtype=bool)
    den = float(np.sum(r[off] ** 2))
    return 1.0 if den <= 0 else float(np.clip(np.sum(var[off]) / den, 0.0, 1.0))


def predictive_z(own, own_cov, mu, sigma) -> np.ndarray:
    """Each board's distance from the lot mean per coordinate, under the posterior predictive: its own
    estimate ``û`` (fitted alone) against ``N(μ, Σ + C)``, ``C`` its own posterior covariance."""
    return (own - mu) / np.sqrt(np.diag(sigma)[None] + np.diagonal(own_cov, axis1=1, axis2=2))


def predictive_p(own, own_cov, mu, sigma, boards: int) -> np.ndarray:
    """Each board's smallest two-sided tail probability over its coordinates (:func:`predictive_z`, on
    Student's t with ``boards − 1`` degrees of freedom: the population's variances are estimated from
    ``boards`` boards), times the number of coordinates (Bonferroni), at most 1."""
    from scipy.special import stdtr

    z = np.abs(predictive_z(own, own_cov, mu, sigma))
    p = 2.0 * stdtr(max(boards - 1, 1), -z)
    return np.minimum(1.0, p.min(axis=1) * z.shape[1])


def learn(summaries: list[dict], seed: int = 0) -> dict:
    """Stage 2 on one group's summaries (the ``summary`` dicts): the population and the outliers."""
    info = np.array([s["info"] for s in summaries])
    eta = np.array([s["eta"] for s in summaries])
    own = np.array([s["u"] for s in summaries])
    n, q = own.shape
    own_cov = np.array([s["post_cov"] for s in summaries])
    med = median(own, axis=0)
    mad = 1.4826 * median(np.abs(own - med), axis=0)
    p = predictive_p(own, own_cov, med, np.diag(mad ** 2 + VAR_FLOOR), n)  # a robust start: median and MAD
    included = _plausible(p)
    mu = np.mean(own[included], axis=0)
    sigma = np.cov(own[included].T) + np.diag(mad ** 2 + VAR_FLOOR)
    for _ in range(20):  # exclude the implausible, refit, until the excluded set stays the same
        mu, sigma = _em(info[included], eta[included], mu, sigma)
        p = predictive_p(own, own_cov, mu, sigma, int(included.sum()))
        new = _plausible(p)
        if np.array_equal(new, included):
            break
        included = new
    rng = np.random.default_rng(seed)
    idx = np.flatnonzero(included)
    reps = []
    for _ in range(BOOTSTRAP):
        take = rng.choice(idx, size=len(idx), replace=True)
        reps.append(_em(info[take], eta[take], mu, sigma, steps=200))
    mu_cov = np.cov(np.array([m for m, _ in reps]).T)
    sds = np.array([np.sqrt(np.diag(s)) for _, s in reps])
    return {"mean": mu, "cov": sigma, "mean_cov": mu_cov, "sd_sd": sds.std(axis=0, ddof=1),
            "replicates": reps, "included": included, "p": p, "own": own, "own_cov": own_cov}


def _plausible(p) -> np.ndarray:
    """Boards at or above :data:`OUTLIER_P`; at least the :data:`MIN_BOARDS` most plausible."""
    keep = p >= OUTLIER_P
    return keep if keep.sum() >= MIN_BOARDS else p >= np.sort(p)[::-1][MIN_BOARDS - 1]


def outlier_reason(u, u_cov, mu, sigma, gauge: str) -> str:
    """The coordinate furthest from the lot mean, in population sd: ``"x-offset 12.3 population sd
    from the lot mean"``."""
    z = predictive_z(u[None], u_cov[None], mu, sigma)[0]
    k = int(np.argmax(np.abs(z)))
    dist = (u[k] - mu[k]) / np.sqrt(sigma[k, k])
    return f"{coordinate_labels(gauge)[k]} {abs(dist):.1f} population sd from the lot mean"


def coordinate_labels(gauge: str) -> list[str]:
    labels = [f"{a}-offset" for a in "xyz"] + [f"{a}-scale" for a in "xyz"]
    if gauge == "triangular":
        labels += ["misalignment yx", "misalignment zx", "misalignment zy"]
    elif gauge == "symmetric":
        labels += ["coupling xy", "coupling xz", "coupling yz"]
    return labels


# -- the population file ----------------------------------------------------------------------------

def population_json(learned: dict, key: tuple, ids: list, excluded: list, date: str | None = None) -> dict:
    """The population as a file's content: ``offset``, ``scale``, ``misalignment`` each with ``mean``
    and ``sd`` (sensor units, the shapes of a calibration file) and their ``uncertainty`` (bootstrap
    sd), and ``coordinates`` (what ``fit --prior-from`` uses)."""
    sensor, gauge, field = key
    derived = _derived_moments(learned["mean"], learned["cov"], gauge)
    reps = [_derived_moments(m, s, gauge, draws=2000) for m, s in learned["replicates"]]
    out = {"format": FORMAT, "version": VERSION, "sensor": sensor, "model": gauge, "field": field,
           "boards": int(np.sum(learned["included"])), "ids": [i for i, ok in zip(ids, learned["included"]) if ok],
           "excluded": excluded, "date": date or _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}
    for name in ("offset", "scale", "misalignment"):
        out[name] = {"mean": derived[name]["mean"].tolist(), "sd": derived[name]["sd"].tolist(),
                     "uncertainty": {stat: np.std([r[name][stat] for r in reps], axis=0, ddof=1).tolist()
                                     for stat in ("mean", "sd")}}
    out["coordinates"] = {"names": coordinate_labels(gauge), "kind": "offset / gain (field units), log scale, "
                          + ("coupling" if gauge != "diagonal" else "").strip(", "),
                          "mean": learned["mean"].tolist(), "cov": learned["cov"].tolist(),
                          "mean_cov": learned["mean_cov"].tolist()}
    out["method"] = ("empirical Bayes (EM) on each board's Laplace summary of its geometric-residual likelihood; "
                     f"outliers excluded at posterior-predictive p < {OUTLIER_P:g}; uncertainty from "
                     f"{BOOTSTRAP} bootstrap replicates over the boards")
    return out


def _derived_moments(mu, sigma, gauge, draws: int = 20000) -> dict:
    """Mean and sd of offset, scale and misalignment (sensor units) over draws of ``u ~ N(μ, Σ)``."""
    prior = _priors.Prior(0, 0, 0, 0, 4.0, population={"gauge": gauge, "mean": mu, "cov": sigma})
    d = prior_derived(_priors.sample_prior(prior, gauge, draws, seed=1), gauge)
    return {k: {"mean": np.asarray(v).mean(axis=0), "sd": np.asarray(v).std(axis=0)} for k, v in d.items()}


def prior_of(population: dict) -> dict:
    """The prior settings (for ``bayescal.fit(prior=...)``) of a population file's content: the predictive
    of a new board of the lot, ``N(μ, (Σ + cov μ̂) ν / (ν − 2))`` with ``ν`` = boards − 1: the uncertainty of
    the lot mean carried, and the variance of the Student-t predictive that an estimated ``Σ`` gives."""
    c = population["coordinates"]
    nu = max(float(population["boards"]) - 1.0, 3.0)
    cov = (np.asarray(c["cov"], dtype=float) + np.asarray(c["mean_cov"], dtype=float)) * nu / (nu - 2.0)
    return {"population": {"gauge": population["model"], "mean": np.asarray(c["mean"], dtype=float), "cov": cov,
                           "source": population.get("source"), "boards": population["boards"],
                           "date": population["date"], "sensor": population["sensor"]}}


def write_population(populations: list[dict], path) -> Path:
    """One population: the file is it; several (mixed sensors or gauges): ``{"format", "version",
    "populations": [...]}``."""
    data = populations[0] if len(populations) == 1 else {"format": FORMAT, "version": VERSION,
                                                         "populations": populations}
    return write_atomic(path, json.dumps(data, indent=2) + "\n")


def load_population(path, sensor: str | None, gauge: str | None, field: float | None) -> dict:
    """The population in the file at ``path`` for ``sensor`` (any, when the file holds one; and ``gauge``
    when given), checked; an :class:`InputError` that says what is wrong otherwise."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("no such population file", path=path,
                         hint="write one with fit-many --pool --population") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"not a population file (not JSON: {e})", path=path) from None
    pops = data.get("populations", [data]) if isinstance(data, dict) else []
    if not pops or any(not isinstance(p, dict) or p.get("format") != FORMAT for p in pops):
        raise InputError("not a population file (no \"format\": \"bayescal.population\")", path=path,
                         hint="write one with bayescal fit-many DIR --pool --population FILE")
    if any(p.get("version") != VERSION for p in pops):
        raise InputError(f"population format version {pops[0].get('version')!r} is not supported (this bayescal "
                         f"reads version {VERSION})", path=path)
    match = [p for p in pops if sensor in (None, p.get("sensor")) and (gauge is None or p.get("model") == gauge)]
    if len(match) > 1:
        raise InputError(f"the population file holds {len(match)} populations", path=path,
                         hint="say which with --sensor and --model")
    if not match:
        have = ", ".join(f"{p.get('sensor')} ({p.get('model')})" for p in pops)
        raise InputError(f"the population file holds {have}, not {sensor or 'that'}" + (f" ({gauge})" if gauge else ""),
                         path=path, hint="fit with the population's --sensor and --model")
    pop = dict(match[0])
    if field is not None and not np.isclose(float(field), float(pop["field"]), rtol=1e-9):
        raise InputError(f"the population was learned with field {pop['field']:g}, not {field:g}", path=path,
                         hint=f"fit with --field {pop['field']:g}")
    try:
        c = pop["coordinates"]
        q = 6 if pop["model"] == "diagonal" else 9
        mean, cov = np.asarray(c["mean"], float), np.asarray(c["cov"], float)
        ok = mean.shape == (q,) and cov.shape == (q, q) and np.all(np.isfinite(cov)) and np.all(np.isfinite(mean))
        ok = ok and np.all(np.linalg.eigvalsh(0.5 * (cov + cov.T)) > 0)
    except (KeyError, TypeError, ValueError, np.linalg.LinAlgError):
        ok = False
    if not ok:
        raise InputError("the population's coordinates (mean, positive definite cov) are missing or broken", path=path)
    pop["source"] = str(path)
    return pop


# -- the whole run ----------------------------------------------------------------------------------

def pooled_table(summaries: list[dict], refits: list, fits: dict) -> list[dict]:
    """The table with ``--pool``: the pooled values in the value and sd columns, each board's own in the
    ``unpooled_`` columns, ``shrinkage``, ``outlier`` and ``outlier_reason`` (see :data:`POOL_COLUMNS`)."""
    out = []
    status = {}
    for key, (idx, learned) in fits.items():
        for j, k in enumerate(idx):
            status[k] = (key, learned, j)
    for k, s in enumerate(summaries):
        own = s["record"]
        row = dict.fromkeys(POOL_COLUMNS)
        pooled = refits[k]
        row.update(pooled if pooled else own)
        for c in VALUE_COLUMNS:
            row[f"unpooled_{c}"] = own.get(c)
        row["outlier"], row["shrinkage"] = False, (pooled or {}).get("shrinkage", 0.0 if own["error"] is None else None)
        if k in status:
            key, learned, j = status[k]
            if learned is None:
                row["outlier_reason"] = f"not pooled: fewer than {MIN_BOARDS} {key[0]} boards in the {key[1]} gauge"
            elif not learned["included"][j]:
                row["outlier"] = True
                reason = outlier_reason(learned["own"][j], learned["own_cov"][j], learned["mean"], learned["cov"], key[1])
                row["outlier_reason"] = f"{reason} (posterior predictive p = {learned['p'][j]:.2g})"
        elif own["error"] is None:
            row["outlier_reason"] = "not pooled: its fit has no finite covariance"
        out.append({c: row.get(c) for c in POOL_COLUMNS})
    return out


def plan(summaries: list[dict], ids: list, date: str | None = None):
    """Stage 2 over the tray: ``(fits, populations, per-board population)``; ``fits`` maps each group to
    ``(board indices, fit or None)`` (None: too few boards). Raises :class:`InputError` when no group
    has :data:`MIN_BOARDS` boards."""
    grouped = groups(summaries)
    if not any(len(v) >= MIN_BOARDS for v in grouped.values()):
        counts = ", ".join(f"{len(v)} {k[0]} ({k[1]})" for k, v in grouped.items()) or "none"
        raise InputError(f"too few boards to pool: {counts} with a usable fit; pooling needs at least {MIN_BOARDS} "
                         "of one sensor and gauge", hint="fit more boards of the lot, or run fit-many without --pool")
    fits, populations, per_board = {}, [], {}
    for key, idx in sorted(grouped.items(), key=lambda kv: -len(kv[1])):
        if len(idx) < MIN_BOARDS:
            fits[key] = (idx, None)
            continue
        learned = learn([summaries[k]["summary"] for k in idx])
        fits[key] = (idx, learned)
        group_ids = [ids[k] for k in idx]
        excluded = [i for i, ok in zip(group_ids, learned["included"]) if not ok]
        pop = population_json(learned, key, group_ids, excluded, date)
        populations.append(pop)
        for j, k in enumerate(idx):
            if learned["included"][j]:
                per_board[str(ids[k])] = pop
    return fits, populations, per_board


def fit_pooled(sessions, sensor=None, model=None, field=None, limits=None, *, columns=None,
               skip_bad_rows: bool = False, ids=None):
    """The three stages in this process: ``(table rows, populations)`` (see the module docstring).
    ``sessions``: paths, arrays or Readings (``ids`` name them; default: the paths, else 0, 1, …)."""
    sessions = list(sessions)
    ids = [str(i) for i in ids] if ids is not None else [
        str(s) if isinstance(s, (str, os.PathLike)) else str(k) for k, s in enumerate(sessions)]
    options = {"sensor": sensor, "model": model, "field": field, "limits": limits, "columns": columns,
               "skip_bad_rows": skip_bad_rows}
    summaries = [summarise(s, id=i, **options) for s, i in zip(sessions, ids)]
    fits, populations, per_board = plan(summaries, ids)
    refits = [refit(s, per_board[i], id=i, **options) if i in per_board else None for s, i in zip(sessions, ids)]
    return pooled_table(summaries, refits, fits), populations


__all__ = ["fit_pooled", "learn", "load_population", "plan", "pooled_table", "prior_of", "summarise",
           "refit", "write_population"]
