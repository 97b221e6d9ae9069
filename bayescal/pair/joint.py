"""Accelerometer and magnetometer of one board, calibrated together (the paper's section 4).

:func:`fit_pair` runs the pipeline:

1. **references** — with a location, the field magnitude, inclination and
   declination from the World Magnetic Model and WGS-84 normal gravity
   (:mod:`bayescal.geomag`); the magnetometer is then calibrated in µT and the
   accelerometer in m/s²;
2. **saturation** — paired rows where either sensor reads an ADC rail
   (:func:`bayescal.readings.clean.saturated`, the rows the fit itself would drop) go
   first, so that no clipped sample is averaged into a pose or paired in the
   invariant; the counts go to each sensor's ``quality["saturated_rows"]``;
3. **static selection** — with a time column, static intervals are detected
   (:mod:`bayescal.readings.static`, block-wise: bounded memory on long files) and each
   becomes one accelerometer pose; without one, ``static="all"`` takes every
   row as a pose and ``static="rows"`` detects pauses by row index; more than
   ``bayescal.readings.clean.FIT_MAX_ROWS`` rows are thinned as the fit would;
4. **accelerometer**, then **magnetometer**, each with :func:`bayescal.fit`;
5. **alignment** — ``R`` (magnetometer → accelerometer frame) and the dip ``I``
   from the invariant on the static pairs (:func:`bayescal.pair.align.align`);
6. **joint refinement** — one least-squares problem over both sensors'
   parameters, ``R`` and ``I``: the two radial residuals and the invariant,
   each divided by its stage's residual sd. Its Laplace covariance carries the
   sensors' calibration uncertainty into the sd of ``R`` and ``I`` (the
   invariant alone would understate them), and the invariant in turn sharpens
   the magnetometer's shape. When the refinement does not converge, the same
   covariance is taken at the sequential estimate (``method = "sequential"``).

**Honesty.** The sd of ``R`` and ``I`` means something only when both sensor
calibrations converged. A board kept level (turned in heading, tilted 30° or
less) shows each sensor a cap of directions; both fits run off, and the
invariant then compares the wrong directions: on a simulated level board the
rotation came out 17.5° off and the dip 80.1° (true 65.6°) with sds of 0.1–1°
and 0.06°, because those sds were conditional on the run-off calibrations. Such
an alignment is reported with every component undetermined
(``method = "none"``, sds infinite, null in the file; rotation about x, y, z
and the dip named in ``undetermined``). Otherwise a rotation direction whose sd
exceeds :data:`bayescal.pair.align.MAX_SD_DEG`, or a dip whose sd exceeds
:data:`bayescal.pair.align.MAX_DIP_SD_DEG`, is named undetermined.

The result is a :class:`~bayescal.calibration.PairCalibration`: ``accel`` and ``mag`` (each
sensor's :class:`~bayescal.calibration.Calibration` in its own frame), ``alignment`` (``R``, dip,
their sds, the method, the sd of ``R·A_m`` — the magnetometer matrix in the accelerometer frame —
and the invariant residual before and after), ``reference`` (location, model values, dip − model
inclination ± sd) and ``static`` (how poses were chosen, how many). ``heading`` and ``apply`` use
it; a loaded file (:func:`bayescal.load`) gives the same object.

**Posterior.** ``fit_pair(..., samples=N)`` (``bayescal fit --sensor both --samples N``)
also samples the joint problem with emcee (:mod:`bayescal.pair.posterior`); the
results go to ``posterior`` (and ``draws``) beside the least-squares values. It is refused
(``NotConverged``) when the alignment is undetermined (``method = "none"``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from bayescal import model as _model
from bayescal.calibration import PairCalibration
from bayescal.draws import stored
from bayescal.errors import InputError
from bayescal.fitting import nlls, quality
from bayescal.fitting.sensor import derived_uncertainty, fit
from bayescal.geomag import references
from bayescal.linalg import inverse_psd
from bayescal.pair.align import (
    Alignment,
    align,
    alignment_undetermined,
    not_determined,
    rotation_from_vector,
)
from bayescal.pair.align import rotation_from_vector_jax as expm
from bayescal.pair.posterior import sample_pair
from bayescal.readings.clean import FIT_MAX_ROWS
from bayescal.readings.static import (
    LOW_MOTION,
    LOW_MOTION_WARNING,
    distinct_poses,
    drop_saturated,
    original_intervals,
    pose_means,
    poses_from_intervals,
    select_static,
)
from bayescal.runtime import jax, jnp
from bayescal.vocabulary import INT16_RAILS

# -- the fit -----------------------------------------------------------------------------------


def _thin(n: int) -> slice:
    """Every k-th row so that at most ``bayescal.readings.clean.FIT_MAX_ROWS`` remain (the fit's own thinning)."""

    return slice(None, None, max(1, math.ceil(n / FIT_MAX_ROWS)))


def fit_pair(accel, mag, t=None, *, static: str = "auto", accel_model: str | None = None, mag_model: str | None = None,
             accel_field: float | None = None, mag_field: float | None = None, location: dict | None = None,
             refine: bool = True, source=None, min_poses: int = 9, static_options: dict | None = None,
             rails=None, lines=None, samples: int | None = None, **posterior_options):
    """Calibrate a board's accelerometer and magnetometer together; see the module docstring.

    ``accel``, ``mag``: raw paired readings (n×3 each, row ``i`` taken at the
    same moment); ``t``: optional time column (s). ``location``: ``{"lat",
    "lon", "alt_m" (metres), "date"}``; it sets both fields unless
    ``accel_field``/``mag_field`` are given. ``rails``: ``{"accel": values,
    "mag": values}`` that mean a saturated ADC (default ±32767/−32768 counts for
    both; ``{}`` keeps every row); ``lines``: each row's line in the file (for
    messages). Returns a :class:`~bayescal.calibration.PairCalibration`.

    ``samples=N`` also samples the joint posterior (:func:`bayescal.pair.posterior.sample_pair`,
    which takes the other keyword arguments: ``walkers``, ``robust``, ``prior``, ``seed``,
    ``progress``, ``chain``, ``dependence``); it raises
    :class:`~bayescal.errors.NotConverged` when a sensor's fit ran off (the alignment is then
    undetermined, and no posterior is sampled).
    """

    accel = np.asarray(accel, dtype=float)
    mag = np.asarray(mag, dtype=float)
    if accel.shape != mag.shape or accel.ndim != 2 or accel.shape[1] != 3:
        raise InputError(f"paired readings must be two (n, 3) arrays, got {accel.shape} and {mag.shape}", path=source)
    good = np.all(np.isfinite(accel), axis=1) & np.all(np.isfinite(mag), axis=1)
    if t is not None:
        t = np.asarray(t, dtype=float)
        good &= np.isfinite(t)
    if not good.all():
        raise InputError(f"{int((~good).sum())} paired rows hold NaN or infinite values", path=source,
                         hint="drop them first (or --skip-bad-rows when they cannot be parsed)")

    ref = references(location)
    a_field, a_unit, m_field, m_unit = accel_field, None, mag_field, None
    if ref is not None:
        if a_field is None:
            a_field, a_unit = ref["gravity_m_s2"], "m/s^2"
        if m_field is None:
            m_field, m_unit = ref["model"]["total_uT"], "uT"

    # 1. rows at an ADC rail go before anything is averaged or paired
    rails = {"accel": INT16_RAILS, "mag": INT16_RAILS} if rails is None else rails
    arrays, t, lines, saturation, kept_rows = drop_saturated({"accel": accel, "mag": mag}, rails, t, lines)
    accel, mag = arrays["accel"], arrays["mag"]
    # 2. static poses; a long session is thinned as the fit would thin it (pairs, joint refinement)
    mode, intervals = select_static(accel, t, static, min_poses, source, **(static_options or {}))
    every = _thin(len(mag))
    m_fit = mag[every]
    if intervals is None:
        a_fit, pairs_a, pairs_m = accel[every], accel[every], m_fit
        a_lines = None if lines is None else lines[every]
    elif mode == LOW_MOTION:  # no pauses: the calmer rows (indices), each paired with its magnetometer row
        a_fit, pairs_a, pairs_m = accel[intervals], accel[intervals], mag[intervals]
        a_lines = None if lines is None else lines[intervals]
    else:
        a_fit = pose_means(accel, intervals)
        pairs_a, pairs_m, a_lines = a_fit, pose_means(mag, intervals), None

    # 3. each sensor alone (rails already dropped, thinning already done)
    # each sensor alone by the radial least squares, as the pair refinement (joint.refine) fits them
    acc = fit(a_fit, "accel", accel_model, a_field, source=source, lines=a_lines, rails=None, residual="radial")
    magc = fit(m_fit, "mag", mag_model, m_field, source=source, lines=None if lines is None else lines[every],
               rails=None, residual="radial")
    if a_unit:
        acc.field_unit = a_unit
    if m_unit:
        magc.field_unit = m_unit
    # 4. alignment, and its honest uncertainty
    al = align(acc.apply(pairs_a), magc.apply(pairs_m))
    sequential = al
    failed = [name for name, c in (("accelerometer", acc), ("magnetometer", magc)) if not c.converged]
    if failed:
        # A calibration that ran off makes the invariant compare the wrong directions: the alignment's
        # sd given that calibration is small and meaningless (a level board: 17° off with 1° sd).
        method = "none"
        al = not_determined(al, f"the {' and '.join(failed)} calibration{'s' if len(failed) > 1 else ''} did not "
                                "converge", "record poses with the board turned onto its sides and ends (a board "
                                "kept level shows each sensor only a cap of directions)")
    else:
        method = "sequential"
        try:
            if refine:
                acc, magc, al = _joint(acc, magc, al, a_fit, m_fit, pairs_a, pairs_m, solve=True)
                method = "joint"
        except np.linalg.LinAlgError:
            pass
        if method == "sequential":  # sd given the calibrations would understate: carry their covariance in
            al = _joint(acc, magc, al, a_fit, m_fit, pairs_a, pairs_m, solve=False)[2]
    every_n = every.step or 1
    for c, name, n_rows in ((acc, "accel", len(accel)), (magc, "mag", len(mag))):
        c.quality.update(saturation.get(name, {}))
        if every_n > 1 and (name == "mag" or intervals is None):
            c.quality["thinned"] = {"rows": int(n_rows), "every": int(every_n)}
    # the invariant alone, taking the calibrations as exact: its sds are conditional on them
    al = dataclasses.replace(al, method=method, sequential={
        "rotation_vector_deg": sequential.rotation_vector_deg.tolist(),
        "rotation_sd_deg_given_calibrations": [float(v) if np.isfinite(v) else None for v in sequential.rotation_sd_deg],
        "dip_deg": sequential.dip_deg,
        "dip_sd_deg_given_calibrations": sequential.dip_sd_deg if np.isfinite(sequential.dip_sd_deg) else None})
    pair = PairCalibration(accel=acc, mag=magc, alignment=al, reference=_dip_reference(ref, al),
                           static=_static_section(mode, intervals, accel, a_fit, saturation, kept_rows),
                           fit_rows={"accel": a_fit, "mag": m_fit},  # what each sensor was fitted to (plots)
                           pairs={"accel": pairs_a, "mag": pairs_m})  # the pairs of the invariant (posterior)
    if samples is not None:
        sample_pair(pair, samples, **posterior_options)
    return pair


def _dip_reference(ref, al):
    """The location's references, with the estimated dip minus the model's inclination and its sd."""
    if ref is None:
        return None
    wmm = ref["model"]
    diff = al.dip_deg - wmm["inclination_deg"]
    sd = float(np.hypot(al.dip_sd_deg, wmm.get("inclination_sd_deg") or 0.0))
    return {**ref, "dip_minus_model_deg": diff, "dip_minus_model_sd_deg": sd}


def _static_section(mode, intervals, accel, a_fit, saturation, kept_rows) -> dict:
    static_json = {"mode": mode, "poses": int(len(a_fit))}
    if saturation:
        static_json["saturated_rows_dropped"] = {k: v["saturated_rows"] for k, v in saturation.items()}
    if mode == LOW_MOTION:
        static_json.update({"of": int(len(accel)), "warning": LOW_MOTION_WARNING})
    elif intervals is not None:
        sp = poses_from_intervals(accel, intervals)
        static_json.update({"distinct": distinct_poses(sp.poses),  # intervals: rows of the input, saturated ones skipped
                            "intervals": [list(iv) for iv in original_intervals(intervals, kept_rows)],
                            "pose_sd": sp.sd.tolist(), "pose_samples": sp.counts.tolist()})
    return static_json


def _joint(acc, magc, al, a_fit, m_fit, pairs_a, pairs_m, solve: bool = True):
    """The joint least-squares problem over (θ_a, θ_m, δ, I): updated accel, mag calibrations and alignment.

    ``solve``: refine all of them together (raises ``LinAlgError`` when that does
    not converge); without it, only the Laplace covariance of the joint problem
    at the sequential estimate, so that the alignment's sd carries the two
    calibrations' uncertainty (the calibrations are returned unchanged).
    """
    import dataclasses



    ga, gm = acc.model, magc.model
    pa, pm = _model.n_params(ga), _model.n_params(gm)
    na_, nm_ = nlls.Normaliser.of(a_fit, acc.field), nlls.Normaliser.of(m_fit, magc.field)
    ra, rm = jnp.asarray(na_.readings(a_fit)), jnp.asarray(nm_.readings(m_fit))
    qa, qm = jnp.asarray(na_.readings(pairs_a)), jnp.asarray(nm_.readings(pairs_m))
    r0 = jnp.asarray(al.rotation)
    sig = jnp.asarray([max(acc.sigma / acc.field, 1e-12), max(magc.sigma / magc.field, 1e-12), max(al.sigma, 1e-12)])

    solver, jacobian, fn, expm = _joint_functions(ga, gm)
    y0 = jnp.asarray(np.concatenate([na_.to_normalised(acc.theta, ga), nm_.to_normalised(magc.theta, gm),
                                     np.zeros(3), [np.radians(al.dip_deg)]]))
    args = (ra, rm, qa, qm, r0, sig)
    if solve:
        y, ok, steps = solver(y0, args)
        y = np.asarray(y)
        converged = bool(ok) and bool(np.all(np.isfinite(y)))
        if not converged:
            raise np.linalg.LinAlgError("joint refinement did not converge")
    else:
        y, steps, converged = np.asarray(y0), 0, al.converged
    jac = np.asarray(jacobian(jnp.asarray(y), args))
    e = np.asarray(fn(jnp.asarray(y), args))
    dof = max(len(e) - len(y), 1)
    chi2 = float(e @ e) / dof
    cov_n = chi2 * inverse_psd(jac.T @ jac)
    d = np.concatenate([na_.diag(ga), nm_.diag(gm), np.ones(4)])
    with np.errstate(invalid="ignore"):
        cov = cov_n * np.outer(d, d)
    theta_a = na_.from_normalised(y[:pa], ga)
    theta_m = nm_.from_normalised(y[pa:pa + pm], gm)
    sa, sm = slice(0, pa), slice(pa, pa + pm)
    so = slice(pa + pm, pa + pm + 4)

    def rebuild(cal, theta, cov_t, r, gauge):
        values = {k: np.asarray(v) for k, v in _model.derived(theta, gauge, np).items()}
        unc = derived_uncertainty(theta, cov_t, gauge)
        res = np.asarray(_model.residuals(theta, r, cal.field, gauge, np))
        sigma = float(np.sqrt(res @ res / max(len(r) - len(theta), 1)))
        q = quality.report(r, _model.apply(r, values["offset"], values["matrix"]), cal.field)
        q = {**cal.quality, **q, "joint": True}
        und = quality.undetermined(values, unc, gauge)
        return dataclasses.replace(cal, theta=theta, cov=cov_t, uncertainty=unc, sigma=sigma, quality=q,
                                   undetermined=und, draws=stored(cal), **values)  # draws as held: no tree built

    if solve:
        acc2 = rebuild(acc, theta_a, cov[sa, sa], a_fit, ga)
        mag2 = rebuild(magc, theta_m, cov[sm, sm], m_fit, gm)
        rot = rotation_from_vector(y[pa + pm:pa + pm + 3]) @ al.rotation
    else:
        acc2, mag2, rot = acc, magc, al.rotation
    dip = float(np.arctan2(np.sin(y[-1]), abs(np.cos(y[-1]))))
    ah, mh = acc2.apply(pairs_a), mag2.apply(pairs_m)
    ah = ah / np.linalg.norm(ah, axis=1, keepdims=True)
    mh = mh / np.linalg.norm(mh, axis=1, keepdims=True)
    e_inv = np.einsum("ni,ni->n", ah, mh @ rot.T) + np.sin(dip)
    cov_o = cov[so, so]
    undetermined = alignment_undetermined(cov_o)
    sd_r = np.degrees(np.sqrt(np.clip(np.diag(cov_o)[:3], 0, None)))

    # R·A_m and its sd by the delta method over (θ_m, δ).
    idx = np.r_[pa:pa + pm, pa + pm:pa + pm + 3]
    th_m_j = jnp.asarray(theta_m)

    def rm_flat(v):
        return jnp.ravel(expm(v[pm:]) @ jnp.asarray(rot) @ _model.matrix(v[:pm], gm, jnp))

    g = np.asarray(jax.jacfwd(rm_flat)(jnp.concatenate([th_m_j, jnp.zeros(3)])))
    c = cov[np.ix_(idx, idx)]
    with np.errstate(invalid="ignore"):
        rm_sd = np.sqrt(np.clip(np.einsum("ja,ab,jb->j", g, np.where(np.isfinite(c), c, 0.0), g), 0, None)).reshape(3, 3)
    touched = np.abs(g) > 1e-12  # an entry that depends on a parameter of infinite variance is unknown
    rm_sd[(touched & ~np.isfinite(np.diag(c))[None, :]).any(axis=1).reshape(3, 3)] = np.inf

    al2 = Alignment(
        rotation=rot, dip_deg=float(np.degrees(dip)),
        dip_sd_deg=float(np.degrees(np.sqrt(cov_o[3, 3]))) if cov_o[3, 3] >= 0 else np.inf,
        rotation_sd_deg=sd_r, cov=cov_o, sigma=float(np.sqrt(np.mean(e_inv**2))), rms_before=al.rms_before,
        rms_after=float(np.sqrt(np.mean(e_inv**2))), n=al.n, converged=converged,
        steps=int(steps), undetermined=undetermined, rm_sd=rm_sd,
    )
    return acc2, mag2, al2


_JOINT_CACHE: dict = {}


def _joint_functions(ga: str, gm: str):
    """Jitted ``solve(y0, args) -> (y, ok, steps)``, ``jacobian(y, args)``, the residual ``fn`` and ``expm``."""
    if (ga, gm) in _JOINT_CACHE:
        return _JOINT_CACHE[(ga, gm)]
    import optimistix as optx


    pa, pm = _model.n_params(ga), _model.n_params(gm)


    def unit(x):
        return x / jnp.sqrt(jnp.sum(x * x, axis=1, keepdims=True))

    def fn(y, args):
        ra, rm, qa, qm, r0, sig = args
        ta, tm, d, inc = y[:pa], y[pa:pa + pm], y[pa + pm:pa + pm + 3], y[pa + pm + 3]
        ea = _model.residuals(ta, ra, 1.0, ga, jnp) / sig[0]
        em = _model.residuals(tm, rm, 1.0, gm, jnp) / sig[1]
        ca = unit((qa - ta[None, :3]) @ _model.matrix(ta, ga, jnp).T)
        cm = unit((qm - tm[None, :3]) @ _model.matrix(tm, gm, jnp).T)
        rot = expm(d) @ r0
        ei = (jnp.sum(ca * (cm @ rot.T), axis=1) + jnp.sin(inc)) / sig[2]
        return jnp.concatenate([ea, em, ei])

    @jax.jit
    def solve(y0, args):
        sol = optx.least_squares(fn, optx.LevenbergMarquardt(rtol=1e-8, atol=1e-10), y0, args=args, max_steps=100,
                                 throw=False)
        ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
        return sol.value, ok, sol.stats["num_steps"]

    @jax.jit
    def jacobian(y, args):
        return jax.jacfwd(lambda v: fn(v, args))(y)

    _JOINT_CACHE[(ga, gm)] = (solve, jacobian, fn, expm)
    return _JOINT_CACHE[(ga, gm)]
