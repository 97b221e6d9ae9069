"""``bayescal.fit``: clean → closed-form starts → nonlinear least squares → Laplace → Calibration."""

from __future__ import annotations

import numpy as np

from . import model as _model
from .calibration import Calibration, FIELD_UNITS
from .clean import FIT_MAX_ROWS, INT16_RAILS
from .errors import InputError, NotConverged

DEFAULT_MODEL = {"accel": "triangular", "mag": "symmetric"}
SENSORS = ("accel", "mag")
MIN_ROWS = 10
# Relative standard errors above these mean "the data does not determine it".
UNDETERMINED_OFFSET = 0.05  # offset sd as a fraction of the field
UNDETERMINED_SCALE = 0.05  # scale sd as a fraction of the scale
UNDETERMINED_COUPLING = 0.05  # misalignment sd (dimensionless, ≈ radians)


def fit(readings, sensor: str = "accel", model: str | None = None, field: float | None = None, *,
        source=None, raise_on_failure: bool = False, samples: int | None = None, lines=None,
        rails=INT16_RAILS, max_rows: int | None = FIT_MAX_ROWS, **posterior_options) -> Calibration:
    """Calibrate one sensor from raw ``readings`` (n×3).

    ``model`` is the gauge (``triangular`` default for an accelerometer,
    ``symmetric`` for a magnetometer, ``diagonal`` for the paper's model);
    ``field`` the magnitude the calibrated readings should have (1 g or 1
    normalised unit by default). The solve starts from the paper's OLS, the
    general algebraic fit (the fallback when the paper's start does not converge)
    and a sphere fit, and keeps the converged solution of least cost: under
    partial coverage the answer depends on the start. ``source`` names the data in error messages. With
    ``raise_on_failure`` a fit that did not converge raises
    :class:`~bayescal.errors.NotConverged`; otherwise ``converged`` is False.

    ``samples=N`` also samples the posterior (see :mod:`bayescal.posterior`);
    further keyword arguments go to it.

    Before the fit, :func:`bayescal.clean.clean` drops readings at the ADC
    ``rails`` (±32767, −32768 counts by default; ``rails=None`` keeps them),
    thins more than ``max_rows`` readings to every k-th, and counts repeated
    rows; the counts go to ``quality``. ``lines`` (each row's line in the file)
    makes errors name the line.
    """
    from . import nlls, ols

    if sensor not in SENSORS:
        raise InputError(f"unknown sensor {sensor!r}", hint="choose --sensor accel or mag")
    gauge = _model.check_gauge(model or DEFAULT_MODEL[sensor])
    field = 1.0 if field is None else float(field)
    if not np.isfinite(field) or field <= 0:
        raise InputError(f"field must be a positive number, not {field!r}", hint="pass --field F with F > 0")
    from .clean import clean

    r, cleaning = clean(readings, source=source, lines=lines, rails=rails, max_rows=max_rows)

    norm = nlls.Normaliser.of(r, field)
    tried = []
    for name, start in _starts(r, field, gauge, ols):
        tried.append(nlls.solve(r, field, gauge, start, start=name, norm=norm))
    best = best_solve(tried, source)
    if not best.converged and raise_on_failure:
        raise NotConverged(f"the fit did not converge from any start ({', '.join(s.start for s in tried)})",)

    continued = None
    if not best.converged:  # is it running off? continue once and see what moves
        continued = nlls.solve(r, field, gauge, best.theta, start="continued", norm=norm)
    cov, sigma = nlls.laplace(best.theta, r, field, gauge, norm=norm)
    cal = calibration_from(r, sensor, gauge, field, tried, best, cov, sigma, continued=continued, cleaning=cleaning)
    if samples:
        from .posterior import sample

        sample(cal, r, samples=samples, **posterior_options)
    elif posterior_options:
        raise TypeError(f"unexpected options without samples=: {', '.join(posterior_options)}")
    return cal


def best_solve(tried: list, source=None):
    """The multi-start policy: the converged solve of least cost, else the finite one of least cost.

    Raises :class:`~bayescal.errors.NotConverged` when no start gave a finite answer. Shared by
    :func:`fit` and the batched :func:`bayescal.fleet.fit_many`.
    """
    converged = [s for s in tried if s.converged and np.all(np.isfinite(s.theta))]
    if not any(np.all(np.isfinite(s.theta)) for s in tried):  # nothing finite to report: say so, never NaN
        where = f"{source}: " if source is not None else ""
        raise NotConverged(f"{where}the fit failed numerically from every start "
                           f"({', '.join(s.start for s in tried) or 'none could be computed'}); "
                           "check the columns and units, and record more orientations")
    return min(converged or [s for s in tried if np.all(np.isfinite(s.theta))] or tried, key=lambda s: s.cost)


def calibration_from(r, sensor: str, gauge: str, field: float, tried: list, best, cov, sigma: float, *,
                     continued=None, cleaning: dict | None = None, unc: dict | None = None) -> Calibration:
    """The :class:`Calibration` of a solved fit: ``best`` (one of the solves ``tried`` on the cleaned
    readings ``r``) with its Laplace ``cov`` and ``sigma``.

    ``continued`` is the solve continued from a ``best`` that did not converge (what moves is
    running off, so it is undetermined); ``unc`` the standard errors when already computed (the
    fleet fit computes them batched), else :func:`derived_uncertainty` computes them here.
    """
    from . import quality

    theta = best.theta
    values = {k: np.asarray(v) for k, v in _model.derived(theta, gauge, np).items()}
    unc = derived_uncertainty(theta, cov, gauge) if unc is None else unc
    drift = None
    if continued is not None:
        moved = _model.derived(continued.theta, gauge, np)
        drift = {k: np.abs(np.asarray(moved[k]) - values[k]) for k in values}
    undetermined = quality.undetermined(values, unc, gauge, drift)
    calibrated = _model.apply(r, values["offset"], values["matrix"])
    q = quality.report(r, calibrated, field)
    q["starts"] = {s.start: {"converged": s.converged, "cost": s.cost, "steps": s.steps} for s in tried}
    q["start"] = best.start
    q.update(cleaning or {})
    return Calibration(
        sensor=sensor, model=gauge, field=field, uncertainty=unc, quality=q, converged=best.converged,
        steps=best.steps, sigma=sigma, n=len(r), undetermined=undetermined, theta=theta, cov=cov,
        field_unit=FIELD_UNITS.get(sensor, ""), **values,
    )


def check_readings(readings, source=None) -> np.ndarray:
    """An (n, 3) float array of usable readings, or an :class:`InputError` saying what is wrong."""
    r = np.asarray(readings, dtype=float)
    if r.ndim != 2 or r.shape[1] != 3:
        raise InputError(f"expected readings of shape (n, 3), got {r.shape}", path=source)
    if not np.all(np.isfinite(r)):
        bad = int(np.argmax(~np.all(np.isfinite(r), axis=1)))
        raise InputError(f"reading {bad} is NaN or infinite", path=source, hint="drop non-finite rows first")
    if len(r) < MIN_ROWS:
        raise InputError(f"only {len(r)} usable readings; at least {MIN_ROWS} are needed", path=source,
                         hint="record more samples while turning the sensor")
    centred = r - r.mean(axis=0)
    sv = np.linalg.svd(centred / np.sqrt(len(r)), compute_uv=False)
    span = max(np.abs(r).max(), 1e-300)
    if sv[0] <= 1e-9 * span:
        raise InputError("all readings are identical: the sensor is stuck or not being read", path=source,
                         hint="check the wiring and that the sketch prints live values")
    if sv[1] < 0.05 * sv[0]:
        raise InputError("the readings lie on a line", path=source,
                         hint="turn the sensor through many orientations, not along one axis")
    if sv[2] < 0.05 * sv[0]:
        raise InputError("the readings lie on a plane: rotate the sensor about a second axis", path=source,
                         hint="a rotation about one axis only cannot calibrate three axes")
    return r


def derived_uncertainty(theta, cov, gauge: str) -> dict:
    """Standard errors of offset, scale, misalignment and matrix by the delta method.

    Entries fixed by the gauge get 0; entries that depend on a parameter with
    infinite variance get inf.
    """
    import jax
    import jax.numpy as jnp

    from . import nlls  # noqa: F401  (float64 on)

    g = np.asarray(jax.jacfwd(lambda t: _model.derived_flat(t, gauge, jnp))(jnp.asarray(theta)))
    return uncertainty_from_jacobian(g, cov, gauge)


def uncertainty_from_jacobian(g, cov, gauge: str) -> dict:
    """:func:`derived_uncertainty` given ``g = ∂ derived_flat / ∂ theta`` (24 × p); the fleet fit
    computes ``g`` for many sensors at once."""
    g = np.asarray(g, dtype=float)
    cov = np.asarray(cov, dtype=float)
    inf_param = ~np.isfinite(np.diag(cov))
    finite_cov = np.where(np.isfinite(cov), cov, 0.0)
    var = np.einsum("ja,ab,jb->j", g, finite_cov, g)
    touches_inf = np.any((np.abs(g) > 0) & inf_param[None, :], axis=1)
    sd = np.where(touches_inf, np.inf, np.sqrt(np.clip(var, 0, None)))
    out = _model.unflatten_derived(sd)
    fixed = np.ones((3, 3), bool)
    for i, j in _model.FREE_MISALIGNMENT[gauge]:
        fixed[i, j] = False
    out["misalignment"][fixed] = 0.0  # exactly 0 where the gauge fixes the entry (not 1e-17 of rounding)
    return out


def _starts(r, field, gauge, ols):
    """Starting points in the order tried: the paper's OLS, the algebraic fit, a sphere."""
    try:
        b, a = ols.paper_ols(r, field)
        yield "paper", _model.theta_from(b, a, gauge)
    except (ValueError, np.linalg.LinAlgError):
        pass
    try:
        b, a = ols.algebraic_fit(r, field)
        yield "algebraic", _model.theta_from(b, a, gauge)
    except (ValueError, np.linalg.LinAlgError):
        pass
    try:
        c, radius = ols.sphere_fit(r)
    except (ValueError, np.linalg.LinAlgError):
        return
    yield "sphere", _model.theta_from(c, np.eye(3) * field / max(radius, 1e-300), gauge)
