"""Weakly informative priors for the posterior (:mod:`bayescal.posterior.sample`).

The prior is written on "prior coordinates" of ``theta`` that mean the same
thing in every gauge, each independent and normal:

==================  ==============================================================  ==============  ==============
coordinate          meaning                                                         accelerometer   magnetometer
==================  ==============================================================  ==============  ==============
``b_i / g``         offset in units of the field (``g`` = geometric mean scale)     N(0, 1)         N(0, 5)
``log k_i``         log scale (raw units per unit of field)                         sd 0.05         sd 0.25
``log g``           overall gain, only when no ``nominal_scale`` is given           sd 1.0          sd 1.0
coupling            triangular: ``m_yx, m_zx, m_zy``; symmetric:                   N(0, 0.05)      N(0, 0.15)
                    ``A_ij / sqrt(A_ii A_jj)``
``sigma``           noise sd                                                        ∝ 1/σ           ∝ 1/σ
==================  ==============================================================  ==============  ==============

- **Scales.** With ``nominal_scale`` (the datasheet sensitivity, in raw units
  per unit of the field: 16384 for an MPU-6050 at ±2 g with ``field`` 1 g)
  ``log k_i ~ N(log nominal_i, scale_sd)``: a few percent for an accelerometer,
  25 % for a magnetometer, whose soft iron reaches 10–20 %. Without it the
  sensitivity of a sensor read in counts is not known, so the *ratios* of the
  three scales keep ``scale_sd`` and the overall gain gets a wide log-normal
  (``gain_sd`` = 1, a factor e) centred on ``median |r| / F``: the gain at which
  the readings would have the field's magnitude if the offset were zero, which
  is the offset prior's own centre. It is not a fit: it never uses the data
  mean or the paper's OLS start, which partial coverage biases.
- **Offsets** are centred on zero and broad relative to the field (hard iron
  can be several times the Earth's field).
- **Couplings** (axis misalignment, soft-iron cross terms) are centred on zero.
  The magnetometer's default is wider than the 0.05 of an accelerometer's
  misalignment: soft-iron cross terms of 0.05–0.1 are common, and a prior that
  conflicts with the data moves the estimate a long way along the direction a
  partial-coverage session does not determine.
- **Noise**: a scale-free prior on ``sigma`` (flat in ``log sigma``). The
  Student-t likelihood (``robust=True``) has ``nu`` = 4 degrees of freedom.

Everything is overridable: ``prior={"scale_sd": 0.1}`` from Python, or a small
TOML/JSON file with the same keys (``bayescal fit --prior FILE``).

**A population prior** (``Prior.population``, from ``bayescal fit-many --pool --population pop.json``
and ``bayescal fit --prior-from pop.json``; :mod:`bayescal.fleet.pool`) replaces the independent
normals above by one multivariate normal over the same coordinates, learned from a lot of boards:
its ``mean`` and ``cov`` (q×q, q = 9, or 6 in the diagonal gauge). The noise prior and ``nu`` stay. Priors stay
out of the way when the data determine a parameter; under partial coverage
they keep the posterior finite, and the report names the parameters whose
posterior sd is close to their prior sd (see ``prior_sd``).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from bayescal.errors import InputError
from bayescal.linalg import row_norms
from bayescal.medians import median

DEFAULTS = {
    "accel": {"scale_sd": 0.05, "coupling_sd": 0.05, "offset_sd": 1.0, "gain_sd": 1.0, "nu": 4.0},
    "mag": {"scale_sd": 0.25, "coupling_sd": 0.15, "offset_sd": 5.0, "gain_sd": 1.0, "nu": 4.0},
}
KEYS = ("nominal_scale", "scale_sd", "coupling_sd", "offset_sd", "gain_sd", "nu")


@dataclass(frozen=True)
class Prior:
    """Prior settings (see the module docstring); ``log_k_mean`` and ``log_k_cov`` are resolved for one session."""

    scale_sd: float
    coupling_sd: float
    offset_sd: float
    gain_sd: float
    nu: float
    nominal_scale: tuple | None = None
    log_k_mean: tuple | None = None  # (3,), filled by resolve()
    gain_source: str = ""
    population: dict | None = None  # {"gauge", "mean" (q,), "cov" (q×q), "source", "boards"}: see the module docstring

    def log_k_cov(self) -> np.ndarray:
        cov = self.scale_sd ** 2 * np.eye(3)
        if self.nominal_scale is None:
            cov = cov + self.gain_sd ** 2 * np.ones((3, 3))
        return cov

    def moments(self, gauge: str) -> tuple[np.ndarray, np.ndarray]:
        """``(mean, cov)`` of the prior coordinates (:func:`coordinates`) of ``gauge``: the population's
        when there is one, else the independent defaults (``log_k_mean`` must be resolved)."""
        q = 6 if gauge == "diagonal" else 9
        if self.population is not None:
            pop = self.population
            mean, cov = np.asarray(pop["mean"], dtype=float), np.asarray(pop["cov"], dtype=float)
            if pop.get("gauge") != gauge and gauge != "diagonal":
                raise InputError(f"the population prior is for the {pop.get('gauge')} gauge, not {gauge}",
                                 path=pop.get("source"), hint=f"fit with --model {pop.get('gauge')}")
            # the diagonal gauge (the significance check's comparison model): the offsets' and scales' marginal
            return mean[:q], cov[:q, :q]
        mean = np.zeros(q)
        mean[3:6] = np.asarray(self.log_k_mean, dtype=float)
        cov = np.zeros((q, q))
        cov[:3, :3] = self.offset_sd ** 2 * np.eye(3)
        cov[3:6, 3:6] = self.log_k_cov()
        if q == 9:
            cov[6:, 6:] = self.coupling_sd ** 2 * np.eye(3)
        return mean, cov

    def to_json(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k not in ("log_k_mean", "population")}
        d["nominal_scale"] = None if self.nominal_scale is None else list(self.nominal_scale)
        d["scale_centre"] = None if self.log_k_mean is None else [float(np.exp(v)) for v in self.log_k_mean]
        if self.population is not None:
            d["population"] = {k: self.population.get(k) for k in ("source", "boards", "date", "sensor", "gauge")}
        return d


def prior_for(sensor: str, prior=None) -> Prior:
    """The default prior for ``sensor``, updated by ``prior`` (None, a dict, a :class:`Prior`, or a file path)."""
    if isinstance(prior, Prior):
        return prior
    base = dict(DEFAULTS["mag" if sensor == "mag" else "accel"])
    if isinstance(prior, dict) and "population" in prior:  # a population (bayescal.fleet.pool), with settings
        prior = dict(prior)
        population = prior.pop("population")
        return replace(prior_for(sensor, prior or None), population=population)
    where = None
    if isinstance(prior, (str, Path)):
        where = prior
        prior = load_prior_file(prior)
    if prior:
        if not isinstance(prior, dict):
            raise InputError(f"a prior must be a dict of settings, not {type(prior).__name__}", path=where)
        unknown = sorted(set(prior) - set(KEYS))
        if unknown:
            raise InputError(f"unknown prior setting {', '.join(map(repr, unknown))}", path=where,
                             hint=f"the settings are {', '.join(KEYS)}")
        for key, value in prior.items():
            base[key] = _check_value(key, value, where)
    nominal = base.pop("nominal_scale", None)
    return Prior(nominal_scale=nominal, **base)


def from_json(sensor: str, d: dict) -> Prior:
    """The resolved prior :meth:`Prior.to_json` wrote (a calibration's ``objective.prior``); the defaults
    for what it lacks."""
    base = prior_for(sensor, {k: d[k] for k in KEYS if d.get(k) is not None})
    centre = d.get("scale_centre")
    return replace(base, log_k_mean=None if centre is None else tuple(float(np.log(c)) for c in centre),
                   gain_source=d.get("gain_source", ""))


def resolve(prior: Prior, readings, field: float) -> Prior:
    """Fix the centre of the log-scale prior for this session (see the module docstring)."""
    if prior.population is not None:
        mean = np.asarray(prior.population["mean"], dtype=float)
        return replace(prior, log_k_mean=tuple(mean[3:6]), gain_source="population")
    if prior.nominal_scale is not None:
        k = np.broadcast_to(np.asarray(prior.nominal_scale, dtype=float), (3,))
        return replace(prior, log_k_mean=tuple(np.log(k)), gain_source="nominal_scale")
    norms = row_norms(readings)
    gain = float(median(norms)) / float(field)
    if not gain > 0:
        gain = 1.0
    return replace(prior, log_k_mean=(math.log(gain),) * 3, gain_source="median |r| / F")


def load_prior_file(path) -> dict:
    """Read a prior file: TOML (``scale_sd = 0.1``) or JSON (``{"scale_sd": 0.1}``); a ``[prior]`` table is accepted."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("no such prior file", path=path) from None
    except UnicodeDecodeError:
        raise InputError("the prior file is not UTF-8 text", path=path) from None
    if path.suffix.lower() == ".json" or text.lstrip().startswith("{"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError(f"not valid JSON ({e.msg})", path=path, line=e.lineno) from None
    else:
        import tomllib

        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise InputError(f"not valid TOML ({e})", path=path,
                             hint="write lines like 'scale_sd = 0.1', or use JSON") from None
    if isinstance(data, dict) and set(data) == {"prior"} and isinstance(data["prior"], dict):
        data = data["prior"]
    if not isinstance(data, dict):
        raise InputError("a prior file holds settings such as scale_sd = 0.1", path=path)
    return data


def _check_value(key, value, where):
    if key == "nominal_scale":
        if value is None:
            return None
        arr = np.atleast_1d(np.asarray(value, dtype=float)) if _numeric(value) else None
        if arr is None or arr.shape not in ((1,), (3,)) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            raise InputError(f"nominal_scale must be a positive number or three of them, not {value!r}", path=where)
        return tuple(float(v) for v in np.broadcast_to(arr, (3,)))
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
        raise InputError(f"prior setting {key} must be a positive number, not {value!r}", path=where)
    return float(value)


def _numeric(value) -> bool:
    try:
        np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return False
    return True


# -- densities (jax) -----------------------------------------------------------

def coordinates(theta, gauge: str):
    """Prior coordinates ``(offset / g, log k, coupling)`` of ``theta`` (sensor units), with jax.numpy."""
    import jax.numpy as jnp

    b = theta[:3]
    if gauge == "symmetric":
        a = theta[3:9]
        d = jnp.stack([a[0], a[3], a[5]])
        log_k = -jnp.log(d)
        coupling = jnp.stack([a[1] / jnp.sqrt(a[0] * a[3]), a[2] / jnp.sqrt(a[0] * a[5]), a[4] / jnp.sqrt(a[3] * a[5])])
    else:
        log_k = jnp.log(theta[3:6])
        coupling = theta[6:9] if gauge == "triangular" else jnp.zeros(0)
    offset = b * jnp.exp(-jnp.mean(log_k))
    return jnp.concatenate([offset, log_k, coupling])


def valid(theta, gauge: str):
    """Whether ``theta`` is inside the gauge's domain (positive scales; A positive definite)."""
    import jax.numpy as jnp

    if gauge == "symmetric":
        a = theta[3:9]
        m2 = a[0] * a[3] - a[1] ** 2
        det = a[0] * (a[3] * a[5] - a[4] ** 2) - a[1] * (a[1] * a[5] - a[4] * a[2]) + a[2] * (a[1] * a[4] - a[3] * a[2])
        return (a[0] > 0) & (m2 > 0) & (det > 0)
    return jnp.all(theta[3:6] > 0)


def params(prior: Prior, gauge: str) -> dict:
    """The prior as arrays, for :func:`log_density` (passed into jitted code as an argument): the mean of
    the prior coordinates and ``chol`` = Lᵀ, where L Lᵀ is their precision (so ``|chol (u − mean)|²`` is
    the Mahalanobis distance)."""
    mean, cov = prior.moments(gauge)
    prec = np.linalg.inv(0.5 * (cov + cov.T))
    return {"mean": mean, "chol": np.linalg.cholesky(0.5 * (prec + prec.T)).T}


def log_density(theta, gauge: str, p: dict):
    """``log p(theta)`` (sensor units, up to a constant) with jax.numpy; ``-inf`` outside the domain.

    The density of the prior coordinates times the Jacobian ``|det ∂u/∂theta|``.
    """
    import jax.numpy as jnp

    ok = valid(theta, gauge)
    safe = jnp.where(ok, theta, _safe_point(gauge, theta))
    z = standardised(safe, gauge, p)
    lp = -0.5 * jnp.sum(z * z) + log_jacobian(safe, gauge)
    return jnp.where(ok & jnp.isfinite(lp), lp, -jnp.inf)


def standardised(theta, gauge: str, p: dict):
    """``Lᵀ (u − mean)``, u the prior coordinates of ``theta``: ``−½|·|²`` is the prior's log density less
    its log-Jacobian (the least-squares form the point fit solves)."""
    return p["chol"] @ (coordinates(theta, gauge) - p["mean"])


def log_jacobian(theta, gauge: str):
    """``log |det ∂u/∂theta|`` of :func:`coordinates`, in closed form (the map is block-triangular).

    triangular, diagonal: ``−2 Σ log k_i``; symmetric: ``−Σ log A_ii``. The tests check it against
    ``slogdet(jacfwd(coordinates))``.
    """
    import jax.numpy as jnp

    if gauge == "symmetric":
        return -(jnp.log(theta[3]) + jnp.log(theta[6]) + jnp.log(theta[8]))
    return -2.0 * jnp.sum(jnp.log(theta[3:6]))


def _safe_point(gauge, theta):
    import jax.numpy as jnp

    safe = jnp.zeros_like(theta)
    if gauge == "symmetric":
        return safe.at[3].set(1.0).at[6].set(1.0).at[8].set(1.0)
    return safe.at[3:6].set(1.0)


def sample_prior(prior: Prior, gauge: str, size: int = 4000, seed: int = 0) -> np.ndarray:
    """Draws of ``theta`` (sensor units) from the prior, to compare prior and posterior sd."""
    rng = np.random.default_rng(seed)
    mean, cov = prior.moments(gauge)
    u = rng.multivariate_normal(mean, cov, size)
    log_k = u[:, 3:6]
    k = np.exp(log_k)
    g = np.exp(log_k.mean(axis=1))
    b = u[:, :3] * g[:, None]
    if gauge == "diagonal":
        return np.column_stack([b, k])
    c = u[:, 6:9]
    if gauge == "triangular":
        return np.column_stack([b, k, c])
    d = 1.0 / k
    a = np.column_stack([d[:, 0], c[:, 0] * np.sqrt(d[:, 0] * d[:, 1]), c[:, 1] * np.sqrt(d[:, 0] * d[:, 2]),
                         d[:, 1], c[:, 2] * np.sqrt(d[:, 1] * d[:, 2]), d[:, 2]])
    return np.column_stack([b, a])
