"""``bayescal.fit``: clean → closed-form starts → nonlinear least squares → Laplace → Calibration."""

from __future__ import annotations

import math
import threading

import numpy as np

from bayescal import draws as _draws
from bayescal import model as _model
from bayescal.blas_threads import with_one_blas_thread
from bayescal.calibration import Calibration
from bayescal.errors import CannotCalibrate, InputError, NotConverged
from bayescal.fitting import nlls, ols, quality
from bayescal.fitting import verdict as _verdict
from bayescal.fitting.heading_bound import heading_error_deg, heading_error_from_draws
from bayescal.fitting.pointfit import PARETO_K_MAX, fit_map
from bayescal.fitting.verdict import STILL_MAX, ellipsoid_structure
from bayescal.geomag import references
from bayescal.posterior.sample import sample
from bayescal.posterior.summary import derived_jacobian
from bayescal.readings.clean import FIT_MAX_ROWS, clean
from bayescal.readings.motioncal_metrics import metrics
from bayescal.readings.static import (
    LOW_MOTION,
    LOW_MOTION_WARNING,
    drop_saturated,
    original_intervals,
    pose_means,
    select_static,
)
from bayescal.runtime import to_device
from bayescal.vocabulary import DEFAULT_MODEL, FIELD_UNITS, INT16_RAILS, SENSORS, STATIC_MODES

RESIDUALS = ("geometric", "radial")


@with_one_blas_thread  # large sessions: numpy's idle BLAS threads spun on the cores XLA computes on
def fit(readings, sensor: str = "accel", model: str | None = None, field: float | None = None, *,
        source=None, raise_on_failure: bool = False, samples: int | None = None, lines=None,
        rails=INT16_RAILS, max_rows: int | None = FIT_MAX_ROWS, residual: str = "geometric", prior=None,
        dip_deg: float | None = None, seed: int = 0, t=None, static: str = "auto", location: dict | None = None,
        **posterior_options) -> Calibration:
    """Calibrate one sensor from raw ``readings`` (n×3).

    ``model`` is the gauge (``triangular`` default for an accelerometer,
    ``symmetric`` for a magnetometer, ``diagonal`` for the paper's model);
    ``field`` the magnitude the calibrated readings should have (1 g or 1
    normalised unit by default).

    ``residual="geometric"`` (the default) is the posterior mode of the distance of each reading
    to the ellipsoid under the weakly informative priors (``prior``: :mod:`bayescal.posterior.priors`), with
    a checked Laplace covariance (:mod:`bayescal.fitting.pointfit`). ``residual="radial"`` is the least
    squares of ``|A(r − b)| − F`` that most tools use, for the paper's comparison: biased under
    partial coverage, where it runs off. Either way the starts are the paper's OLS, the general algebraic
    fit and a sphere fit; the radial least squares solves from the one of least cost first, and from the
    others only when that solve does not converge (:func:`bayescal.fitting.nlls.solve_starts`).

    Every calibration gets ``quality["verdict"]`` (``good``, ``limited`` or ``redo``) and
    ``quality["reasons"]`` (:mod:`bayescal.fitting.verdict`); a magnetometer also gets
    ``quality["heading_error_deg"]`` (the 95 % bound for a level compass at ``dip_deg``, default
    60°). Readings that show no ellipsoid (a still or stuck board) raise
    :class:`~bayescal.errors.CannotCalibrate`. ``source`` names the data in error messages. With
    ``raise_on_failure`` a fit that did not converge raises :class:`~bayescal.errors.NotConverged`.

    ``samples=N`` also samples the posterior (see :mod:`bayescal.posterior.sample`); further keyword
    arguments go to it.

    Before the fit, :func:`bayescal.readings.clean.clean` drops readings at the ADC
    ``rails`` (±32767, −32768 counts by default; ``rails=None`` keeps them),
    thins more than ``max_rows`` readings to every k-th, and counts repeated
    rows; the counts go to ``quality``. ``lines`` (each row's line in the file)
    makes errors name the line.

    ``location`` (``{"lat", "lon", "alt_m", "date"}``) sets the field, unless ``field`` is given, to
    the World Magnetic Model's total (µT) or WGS-84 normal gravity (m/s²), the dip of the heading
    bound to the model's inclination, and ``cal.reference`` to both. An accelerometer with a time
    column ``t`` (or ``static="rows"`` / ``"time"``) is reduced to one reading per static pose
    (:func:`bayescal.readings.static.select_static`; rails dropped first), recorded in ``cal.static``.
    """

    if sensor not in SENSORS:
        raise InputError(f"unknown sensor {sensor!r}", hint="choose --sensor accel or mag")
    if residual not in RESIDUALS:
        raise ValueError(f"unknown residual {residual!r}: choose one of {', '.join(RESIDUALS)}")
    gauge = _model.check_gauge(model or DEFAULT_MODEL[sensor])
    reference, unit = references(location), ""
    if reference is not None:
        if field is None:
            field, unit = ((reference["gravity_m_s2"], "m/s^2") if sensor == "accel"
                           else (reference["model"]["total_uT"], "uT"))
        if dip_deg is None and sensor == "mag":
            dip_deg = reference["model"]["inclination_deg"]
    readings, lines, poses = _static_poses(readings, sensor, t, static, rails, lines, source)
    field = 1.0 if field is None else float(field)
    if not np.isfinite(field) or field <= 0:
        raise InputError(f"field must be a positive number, not {field!r}", hint="pass --field F with F > 0")

    r, cleaning = clean(readings, source=source, lines=lines, rails=rails, max_rows=max_rows)
    if residual == "geometric":
        cal = _fit_geometric(r, sensor, gauge, field, cleaning, prior, dip_deg, seed, source)
        if not cal.converged and raise_on_failure:
            raise NotConverged(f"the fit did not converge ({cal.steps} steps from the {cal.quality.get('start')} start)")
    else:
        check_structure(r, source)
        norm = nlls.Normaliser.of(r, field)
        tried, start_costs = nlls.solve_starts(r, field, gauge, ols.closed_form_starts(r, field, gauge), norm)
        best = best_solve(tried, source)
        if not best.converged and raise_on_failure:
            raise NotConverged(f"the fit did not converge from any start ({', '.join(s.start for s in tried)})",)
        continued = None
        if not best.converged:  # is it running off? continue once and see what moves
            continued = nlls.solve(r, field, gauge, best.theta, start="continued", norm=norm)
        cov, sigma = nlls.laplace(best.theta, r, field, gauge, norm=norm)
        cal = calibration_from(r, sensor, gauge, field, tried, best, cov, sigma, continued=continued, cleaning=cleaning,
                               start_costs=start_costs)
        cal.objective = {"residual": "radial", "estimate": "least squares", "prior": None}
        add_verdict(cal, r, dip_deg=dip_deg)
    if samples and not cal.converged:  # no mode to start from: the point fit says why
        cal.posterior = {"sampled": False, "reason": "the point fit did not converge"}
    elif samples:
        sample(cal, r, samples=samples, prior=prior, seed=seed, **posterior_options)
        add_verdict(cal, r, dip_deg=dip_deg)
    elif posterior_options:
        raise TypeError(f"unexpected options without samples=: {', '.join(posterior_options)}")
    cal.reference, cal.static = reference, poses
    if unit:
        cal.field_unit = unit
    return cal


def _static_poses(readings, sensor, t, static, rails, lines, source):
    """``(rows to fit, their lines, cal.static)``: an accelerometer with a time column (or ``static``
    rows/time) becomes one reading per static pose, rails dropped before the poses are averaged."""
    if static not in STATIC_MODES:
        raise InputError(f"unknown --static {static!r}", hint=f"choose one of {', '.join(STATIC_MODES)}")
    if sensor != "accel" or (static == "auto" and t is None):
        return readings, lines, None
    r = np.asarray(readings, dtype=float)
    arrays, t, _, saturation, rows = drop_saturated({"accel": r}, {"accel": rails}, t, lines)
    kept = arrays["accel"]
    mode, intervals = select_static(kept, t, static, source=source)
    if intervals is None:
        return readings, lines, None
    if mode == LOW_MOTION:  # no pauses: the calmer rows themselves, each with its line
        keep = intervals
        kept_lines = None if lines is None else np.asarray(lines)[keep if rows is None else rows[keep]]
        return kept[keep], kept_lines, {"mode": mode, "rows": int(len(keep)), "of": int(len(r)),
                                        "warning": LOW_MOTION_WARNING}
    poses = {"mode": mode, "poses": len(intervals),
             "intervals": [list(iv) for iv in original_intervals(intervals, rows)]}
    if saturation:
        poses["saturated_rows_dropped"] = saturation["accel"]["saturated_rows"]
    return pose_means(kept, intervals), None, poses  # a pose is a mean: it has no line


def check_structure(r, source=None) -> None:
    """Refuse readings that show no ellipsoid: a still or stuck board (:func:`bayescal.fitting.verdict.ellipsoid_structure`)."""

    refusal = structure_refusal(ellipsoid_structure(r), source)
    if refusal is not None:
        raise refusal


def structure_refusal(structure: float, source=None) -> CannotCalibrate | None:
    """The error :func:`check_structure` raises for readings of this ``structure`` (None where they show an
    ellipsoid): the fleet gives a still board's row the same."""
    if structure <= STILL_MAX:
        return None
    return CannotCalibrate(
        f"the readings show no ellipsoid (structure {structure:.2f} > {STILL_MAX:g}): the board did not move, or moved "
        "too little for its noise", path=source,
        hint="turn the board through many orientations while recording; a board that cannot be turned needs "
             "a prior (--prior with nominal_scale) or the paper's diagonal model (--model diagonal)")


OVERLAP_ROWS = 20_000  # from this many readings the estimate's own figures are computed beside the fit's last steps


def _fit_geometric(r, sensor, gauge, field, cleaning, prior, dip_deg, seed, source) -> Calibration:
    pending = {}
    beside = len(r) >= OVERLAP_ROWS
    # what needs the readings alone runs beside the fit's problems and starts, on the worker, in this order: the
    # still-board check (joined before the first solve: check_structure's refusal, from there on the main thread),
    # the sample noise (before the figures), the sphere start (fit_map); below OVERLAP_ROWS the check runs here
    if not beside:
        check_structure(r, source)
    structure = _beside().submit(ellipsoid_structure, r) if beside else None
    noise = _beside().submit(_verdict.sample_noise, r) if beside else None

    def ready():  # raises check_structure's refusal
        refusal = None if structure is None else structure_refusal(structure.result(), source)
        if refusal is not None:
            raise refusal

    def on_mode(theta, sphere):  # the figures that need the estimate alone, beside the checks and PSIS
        if beside:
            pending["figures"] = _beside().submit(estimate_figures, r, theta, gauge, field, sphere, noise)
        else:
            pending["figures"] = estimate_figures(r, theta, gauge, field, sphere)

    try:
        m = fit_map(r, field, gauge, sensor, prior=prior, seed=seed, on_mode=on_mode, ready=ready,
                    beside=_beside() if beside else None)
    except Exception:
        ready()  # a board that did not move: that refusal, whatever its fit raised
        raise
    figures = pending["figures"]
    figures = figures if isinstance(figures, dict) else figures.result()
    theta = m.theta
    values = figures["values"]
    unc = derived_uncertainty(theta, m.cov, gauge)
    undetermined = quality.undetermined(values, unc, gauge)
    q = figures["quality"]
    q["starts"] = m.starts
    q["start"] = m.start
    q.update(cleaning or {})
    q["laplace_check"] = {"pareto_k": m.pareto_k, "threshold": PARETO_K_MAX, "escalated": m.escalated,
                          "rows": m.pareto_rows, "weighted": m.pareto_rows < len(r)}
    q["prior_share"] = m.prior_share
    q["held_by_prior"] = m.held
    q["likelihood"] = {"weight": float(m.checks.get("weight", 1.0)), "n_eff": float(m.checks.get("weight", 1.0) * len(r)),
                       "discrepancy_sd": float(m.checks.get("discrepancy_sd", 0.0)),
                       "checks": {k: v for k, v in m.checks.items() if k not in ("weight", "discrepancy_sd")}}
    cal = Calibration(
        sensor=sensor, model=gauge, field=field, uncertainty=unc, quality=q, converged=m.converged,
        steps=m.steps, sigma=m.sigma, n=len(r), undetermined=undetermined, theta=theta, cov=m.cov,
        field_unit=FIELD_UNITS.get(sensor, ""), **values,
    )
    cal.objective = {"residual": "geometric", "estimate": "posterior mode (MAP)", "prior": m.prior}
    add_verdict(cal, r, dip_deg=dip_deg, calibrated=figures["calibrated"], noise=figures["noise"],
                motioncal=figures["motioncal"])
    return cal


def estimate_figures(r, theta, gauge: str, field: float, sphere, noise=None) -> dict:
    """What the calibration reports that depends on the estimate ``theta`` alone, not on its covariance: the
    derived values, the calibrated readings, the quality report (coverage, residuals), the sample-to-sample noise
    (``noise``: its future, where it was started before) and MotionCal's figures."""
    values = {k: np.asarray(v) for k, v in _model.derived(theta, gauge, np).items()}
    calibrated = _model.apply(r, values["offset"], values["matrix"])
    return {"values": values, "calibrated": calibrated, "quality": quality.report(r, calibrated, field, sphere=sphere),
            "noise": _verdict.sample_noise(r) if noise is None else noise.result(),
            "motioncal": metrics(calibrated, field)}


_BESIDE: list = []  # one worker thread, made on first use
_BESIDE_LOCK = threading.Lock()


def _beside():
    """The worker thread :func:`estimate_figures` runs on beside a large fit's covariance, checks and PSIS (numpy
    and XLA leave the interpreter lock while they compute; the fit's BLAS is on one thread, bayescal.blas_threads)."""
    with _BESIDE_LOCK:  # fits on several threads share the one worker
        if not _BESIDE:
            from concurrent.futures import ThreadPoolExecutor

            _BESIDE.append(ThreadPoolExecutor(max_workers=1, thread_name_prefix="bayescal-figures"))
        return _BESIDE[0]


def add_verdict(cal: Calibration, r, dip_deg: float | None = None, calibrated=None, noise=None,
                motioncal=None) -> None:
    """Fill ``quality`` with the predicted field error, the heading bound (magnetometer), MotionCal's
    metrics, the sample-to-sample noise and the verdict with its reasons (:mod:`bayescal.fitting.verdict`);
    ``calibrated`` (``cal.apply(r)``), ``noise`` (``sample_noise(r)``) and ``motioncal`` (``metrics`` of the
    calibrated readings) when already computed (:func:`estimate_figures`)."""

    q = cal.quality
    post = cal.posterior if _draws.stored(cal) is not None else None  # sampled: the posterior's draws decide
    theta = np.asarray(cal.theta, dtype=float)
    cov = np.asarray(cal.cov, dtype=float) if cal.cov is not None else None
    held = list(q.get("held_by_prior", []))
    draws = None
    if post:
        draws = _theta_draws(cal)
        held = list(dict.fromkeys(held + list(post.get("from_prior", []))))
    if draws is not None:
        fe = _verdict.predicted_field_error(theta, None, cal.model, cal.field, draws=draws)
    else:
        fe = _verdict.predicted_field_error(theta, cov, cal.model, cal.field) if cov is not None else float("inf")
    q["field_error_percent"] = fe
    noise, ordered = _verdict.sample_noise(r) if noise is None else noise
    k = float(np.mean(np.abs(cal.scale)))
    noise_fraction = noise / k / cal.field if ordered and k > 0 else None
    q["sample_noise_percent"] = None if noise_fraction is None else 100 * noise_fraction
    heading = None
    if cal.sensor == "mag":
        dip = 60.0 if dip_deg is None else float(dip_deg)
        if draws is not None:
            heading = heading_error_from_draws(draws, theta, cal.model, cal.field, dip)
        elif cov is not None:
            heading = heading_error_deg(theta, cov, cal.model, cal.field, dip)
        q["heading_error_deg"] = heading
        q["heading_dip_deg"] = dip
    if motioncal is None:
        motioncal = metrics(cal.apply(r) if calibrated is None else calibrated, cal.field)
    q["motioncal"] = motioncal
    sigma = float(post["sigma"]["mean"]) if post else cal.sigma  # sampled (perhaps Student-t): its noise scale
    v, reasons = _verdict.judge(converged=cal.converged, sigma_fraction=sigma / cal.field,
                                noise_fraction=noise_fraction, field_error=fe, held=held,
                                undetermined=list(cal.undetermined), coverage=q.get("coverage"), heading_deg=heading,
                                laplace=None if post else q.get("laplace_check"))
    q["verdict"], q["reasons"] = v, reasons


VERDICT_DRAWS = 2000  # posterior draws the verdict's field error and heading bound use (evenly spaced)


def _theta_draws(cal) -> np.ndarray:
    """At most :data:`VERDICT_DRAWS` θ draws (sensor units) from a sampled calibration's draws."""
    post = _draws.arrays(_draws.stored(cal))
    off = np.asarray(post["offset"]).reshape(-1, 3)
    mat = np.asarray(post["matrix"]).reshape(-1, 3, 3)
    keep = np.unique(np.linspace(0, len(off) - 1, min(len(off), VERDICT_DRAWS)).astype(int))
    thetas = _model.theta_from_many(off[keep], mat[keep], cal.model)
    if any(t is None for t in thetas):  # a singular draw: as theta_from would (never from a sampled posterior)
        raise np.linalg.LinAlgError("a posterior draw's matrix is singular: AᵀA has no Cholesky factor")
    return np.stack(thetas)


def best_solve(tried: list, source=None):
    """The multi-start policy: the converged solve of least cost, else the finite one of least cost.

    Raises :class:`~bayescal.errors.NotConverged` when no start gave a finite answer. Shared by
    :func:`fit` and the batched :func:`bayescal.fleet.tray.fit_many`.
    """
    finite = [s for s in tried if np.isfinite(s.theta).all()]
    converged = [s for s in finite if s.converged]
    if not finite:  # nothing finite to report: say so, never NaN
        where = f"{source}: " if source is not None else ""
        raise NotConverged(f"{where}the fit failed numerically from every start "
                           f"({', '.join(s.start for s in tried) or 'none could be computed'}); "
                           "check the columns and units, and record more orientations")
    return min(converged or finite, key=lambda s: s.cost)


def calibration_from(r, sensor: str, gauge: str, field: float, tried: list, best, cov, sigma: float, *,
                     continued=None, cleaning: dict | None = None, unc: dict | None = None,
                     report: dict | None = None, start_costs: dict | None = None,
                     values: dict | None = None) -> Calibration:
    """The :class:`Calibration` of a solved fit: ``best`` (one of the solves ``tried`` on the cleaned
    readings ``r``) with its Laplace ``cov`` and ``sigma``.

    ``continued`` is the solve continued from a ``best`` that did not converge (what moves is
    running off, so it is undetermined); ``unc`` the standard errors when already computed (the
    fleet fit computes them batched), else :func:`derived_uncertainty` computes them here; ``report``
    likewise the :func:`bayescal.fitting.quality.report` of ``r`` and its calibrated readings. ``start_costs``
    (``{start: Σe² at it}``, :func:`bayescal.fitting.nlls.solve_starts`) names the starts screened out too;
    ``values`` the :func:`bayescal.model.derived` quantities of ``best.theta`` when already computed.
    """

    theta = best.theta
    values = {k: np.asarray(v) for k, v in (values or _model.derived(theta, gauge, np)).items()}
    unc = derived_uncertainty(theta, cov, gauge) if unc is None else unc
    drift = None
    if continued is not None:
        moved = _model.derived(continued.theta, gauge, np)
        drift = {k: np.abs(np.asarray(moved[k]) - values[k]) for k in values}
    undetermined = quality.undetermined(values, unc, gauge, drift)
    if report is None:
        report = quality.report(r, _model.apply(r, values["offset"], values["matrix"]), field)
    q = dict(report)
    q["starts"] = starts_record(tried, start_costs)
    q["start"] = best.start
    q.update(cleaning or {})
    return Calibration(
        sensor=sensor, model=gauge, field=field, uncertainty=unc, quality=q, converged=best.converged,
        steps=best.steps, sigma=sigma, n=len(r), undetermined=undetermined, theta=theta, cov=cov,
        field_unit=FIELD_UNITS.get(sensor, ""), **values,
    )


def starts_record(tried: list, start_costs: dict | None = None) -> dict:
    """``quality["starts"]``: each solve's ``converged``, ``cost`` and ``steps``; with ``start_costs``, every
    start's ``start_cost`` and whether it was ``solved`` (one screened out has ``converged`` and ``cost`` None)."""
    solved = {s.start: s for s in tried}
    if start_costs is None:
        return {name: {"converged": s.converged, "cost": s.cost, "steps": s.steps} for name, s in solved.items()}
    out = {}
    for name, c in start_costs.items():  # Python floats (math.isfinite: the fleet builds 1 000 of these a tray)
        s = solved.get(name)
        c = float(c)
        out[name] = {"converged": None if s is None else s.converged, "cost": None if s is None else s.cost,
                     "steps": 0 if s is None else s.steps, "start_cost": c if math.isfinite(c) else None,
                     "solved": s is not None}
    return out


def derived_uncertainty(theta, cov, gauge: str) -> dict:
    """Standard errors of offset, scale, misalignment and matrix by the delta method.

    Entries fixed by the gauge get 0; entries that depend on a parameter with
    infinite variance get inf.
    """

    g = np.asarray(derived_jacobian(to_device(theta, dtype=float), gauge))
    return uncertainty_from_jacobian(g, cov, gauge)


def uncertainty_from_jacobian(g, cov, gauge: str) -> dict:
    """:func:`derived_uncertainty` given ``g = ∂ derived_flat / ∂ theta`` (24 × p): :func:`uncertainties_from_jacobians`
    of one."""
    return uncertainties_from_jacobians(np.asarray(g, dtype=float)[None], np.asarray(cov, dtype=float)[None], gauge)[0]


def uncertainties_from_jacobians(g, cov, gauge: str) -> list[dict]:
    """:func:`uncertainty_from_jacobian` of S sensors at once (``g`` S × 24 × p, ``cov`` S × p × p): the fleet fit
    computes them batched, each sensor's numbers the same in any batch."""
    g = np.asarray(g, dtype=float)
    cov = np.asarray(cov, dtype=float)
    inf_param = ~np.isfinite(np.diagonal(cov, axis1=1, axis2=2))
    finite_cov = np.where(np.isfinite(cov), cov, 0.0)
    var = np.einsum("sjb,sjb->sj", g @ finite_cov, g)  # gᵀΣg row by row (a three-operand einsum loops 6× slower)
    touches_inf = np.any((np.abs(g) > 0) & inf_param[:, None, :], axis=2)
    sd = np.where(touches_inf, np.inf, np.sqrt(np.clip(var, 0, None)))
    fixed = np.ones((3, 3), bool)
    for i, j in _model.FREE_MISALIGNMENT[gauge]:
        fixed[i, j] = False
    out = []
    for row in sd:
        unc = _model.unflatten_derived(row)  # views of this sensor's own row
        unc["misalignment"][fixed] = 0.0  # exactly 0 where the gauge fixes the entry (not 1e-17 of rounding)
        out.append(unc)
    return out
