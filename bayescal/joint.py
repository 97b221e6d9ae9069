"""Accelerometer and magnetometer of one board, calibrated together (paper §4, issue 5).

:func:`fit_pair` runs the pipeline:

1. **references** — with a location, the field magnitude, inclination and
   declination from the World Magnetic Model and WGS-84 normal gravity
   (:mod:`bayescal.geomag`); the magnetometer is then calibrated in µT and the
   accelerometer in m/s²;
2. **static selection** — with a time column, static intervals are detected
   (:mod:`bayescal.static`) and each becomes one accelerometer pose; without
   one, ``static="all"`` takes every row as a pose and ``static="rows"``
   detects pauses by row index;
3. **accelerometer**, then **magnetometer** (all rows), each with
   :func:`bayescal.fit`;
4. **alignment** — ``R`` (magnetometer → accelerometer frame) and the dip ``I``
   from the invariant on the static pairs (:func:`bayescal.align.align`);
5. **joint refinement** — one least-squares problem over both sensors'
   parameters, ``R`` and ``I``: the two radial residuals and the invariant,
   each divided by its stage's residual sd. Its Laplace covariance carries the
   sensors' calibration uncertainty into the sd of ``R`` and ``I`` (the
   invariant alone would understate them), and the invariant in turn sharpens
   the magnetometer's shape.

The result is the magnetometer's :class:`~bayescal.calibration.Calibration`
(symmetric gauge, its own frame) carrying the rest in ``extra``: ``"accel"``
(the accelerometer's complete calibration), ``"alignment"`` (``R``, dip, their
sds, ``R·A_m`` — the magnetometer matrix in the accelerometer frame — and the
invariant residual before and after), ``"reference"`` (location, model values,
dip − model inclination ± sd) and ``"static"`` (how poses were chosen, how many).
:func:`is_pair`, :func:`accel_of`, :func:`alignment_of` read them back from a
loaded file; :func:`heading_of_calibration` is ``Calibration.heading``.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

STATIC_MODES = ("auto", "all", "rows", "time")
PAIR_MARK = "both"


# -- reading a pair calibration back -----------------------------------------------------------


def is_pair(cal) -> bool:
    return isinstance(cal.extra, dict) and cal.extra.get("sensors") == PAIR_MARK and "accel" in cal.extra


def _require_pair(cal):
    if not is_pair(cal):
        raise InputError(
            f"this is a {cal.sensor or 'single-sensor'} calibration, not one of an accelerometer and magnetometer together",
            hint="fit paired readings with 'bayescal fit FILE --sensor both'",
        )


def accel_of(cal):
    """The accelerometer :class:`Calibration` held by a pair calibration."""
    _require_pair(cal)
    if "_accel" in cal.extra:
        return cal.extra["_accel"]
    from .calibration import Calibration

    return Calibration.from_json(cal.extra["accel"], path="<calibration accel>")


def alignment_of(cal):
    """The :class:`~bayescal.align.Alignment` held by a pair calibration."""
    _require_pair(cal)
    if "_alignment" in cal.extra:
        return cal.extra["_alignment"]
    from .align import Alignment

    return Alignment.from_json(cal.extra["alignment"])


def apply_pair(cal, accel, mag) -> tuple[np.ndarray, np.ndarray]:
    """Calibrated ``(a, m)``, both in the accelerometer frame (``m`` turned by ``R``)."""
    acc = accel_of(cal)
    rot = alignment_of(cal).rotation
    return acc.apply(accel), cal.apply(mag) @ rot.T


def declination_of(cal):
    ref = cal.extra.get("reference") if isinstance(cal.extra, dict) else None
    if isinstance(ref, dict) and isinstance(ref.get("model"), dict):
        return ref["model"].get("declination_deg")
    return None


def heading_of_calibration(cal, accel, mag, declination_deg=None) -> np.ndarray:
    """Tilt-compensated heading (degrees, [0, 360)) for raw paired readings.

    True north when a declination is known (``declination_deg``, or the one the
    calibration's location gave), magnetic north otherwise.
    """
    from .align import heading

    a, m = apply_pair(cal, np.asarray(accel, dtype=float), np.asarray(mag, dtype=float))
    dec = declination_of(cal) if declination_deg is None else declination_deg
    return heading(a, m, 0.0 if dec is None else float(dec))


# -- the fit -----------------------------------------------------------------------------------


def references(location: dict | None) -> dict | None:
    """``{"location", "model", "gravity_m_s2"}`` for ``location = {lat, lon, alt_m, date}``, or None."""
    if not location:
        return None
    from .geomag import magnetic_field, normal_gravity

    missing = [k for k in ("lat", "lon") if location.get(k) is None]
    if missing:
        raise InputError(f"a location needs --lat and --lon (missing {' and '.join('--' + k for k in missing)})")
    alt = float(location.get("alt_m") or 0.0)
    wmm = magnetic_field(location["lat"], location["lon"], alt, location.get("date"))
    return {
        "location": {"lat": float(location["lat"]), "lon": float(location["lon"]), "alt_m": alt,
                     "date": None if location.get("date") is None else str(location.get("date"))},
        "model": wmm,
        "gravity_m_s2": normal_gravity(float(location["lat"]), alt),
    }


def select_static(accel, t, static: str = "auto", minimum: int = 9, source=None, **options):
    """``(mode, intervals or None)``: ``None`` means every row is a pose."""
    from .static import detect_static, detect_static_rows, poses_from_intervals, require_poses

    if static not in STATIC_MODES:
        raise InputError(f"unknown --static {static!r}", hint=f"choose one of {', '.join(STATIC_MODES)}")
    mode = static
    if mode == "auto":
        mode = "time" if t is not None else "all"
    if mode == "all":
        return mode, None
    if mode == "time":
        if t is None:
            raise InputError("--static time needs a time column (t, time or timestamp)", path=source,
                             hint="use --static rows to detect pauses by row index, or --static all")
        intervals = detect_static(t, accel, **options)
    else:
        intervals = detect_static_rows(accel, **options)
    sp = poses_from_intervals(accel, intervals)
    require_poses(sp, minimum, path=source)
    return mode, intervals


def _pose_means(x, intervals):
    return np.array([x[a:b].mean(axis=0) for a, b in intervals]).reshape(-1, 3)


def fit_pair(accel, mag, t=None, *, static: str = "auto", accel_model: str | None = None, mag_model: str | None = None,
             accel_field: float | None = None, mag_field: float | None = None, location: dict | None = None,
             refine: bool = True, source=None, min_poses: int = 9, static_options: dict | None = None):
    """Calibrate a board's accelerometer and magnetometer together; see the module docstring.

    ``accel``, ``mag``: raw paired readings (n×3 each, row ``i`` taken at the
    same moment); ``t``: optional time column (s). ``location``: ``{"lat",
    "lon", "alt_m" (metres), "date"}``; it sets both fields unless
    ``accel_field``/``mag_field`` are given. Returns the magnetometer's
    :class:`~bayescal.calibration.Calibration` with the accelerometer, the
    alignment and the references in ``extra``.
    """
    from .align import align
    from .fitting import fit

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

    mode, intervals = select_static(accel, t, static, min_poses, source, **(static_options or {}))
    if intervals is None:
        a_fit, pairs_a, pairs_m = accel, accel, mag
    else:
        a_fit = _pose_means(accel, intervals)
        pairs_a, pairs_m = a_fit, _pose_means(mag, intervals)

    acc = fit(a_fit, "accel", accel_model, a_field, source=source)
    magc = fit(mag, "mag", mag_model, m_field, source=source)
    if a_unit:
        acc.field_unit = a_unit
    if m_unit:
        magc.field_unit = m_unit
    al = align(acc.apply(pairs_a), magc.apply(pairs_m))
    sequential = al
    method = "sequential"
    if refine:
        try:
            acc, magc, al = _refine(acc, magc, al, a_fit, mag, pairs_a, pairs_m)
            method = "joint"
        except np.linalg.LinAlgError:
            pass
    _attach(magc, acc, al, sequential, method, ref, mode, intervals, accel, a_fit)
    return magc


def _attach(magc, acc, al, sequential, method, ref, mode, intervals, accel, a_fit):
    rm = al.rotation @ magc.matrix
    align_json = al.to_json()
    align_json.update({
        "method": method,
        "mag_matrix_in_accel_frame": rm.tolist(),
        "mag_matrix_in_accel_frame_sd": None if "rm_sd" not in al.extra else np.asarray(al.extra["rm_sd"]).tolist(),
        "sequential": {"rotation_vector_deg": sequential.rotation_vector_deg.tolist(),
                       "rotation_sd_deg": np.asarray(sequential.rotation_sd_deg).tolist(),
                       "dip_deg": sequential.dip_deg, "dip_sd_deg": sequential.dip_sd_deg},
    })
    static_json = {"mode": mode, "poses": int(len(a_fit))}
    if intervals is not None:
        from .static import distinct_poses, poses_from_intervals

        sp = poses_from_intervals(accel, intervals)
        static_json.update({"distinct": distinct_poses(sp.poses), "intervals": [list(map(int, iv)) for iv in intervals],
                            "pose_sd": sp.sd.tolist(), "pose_samples": sp.counts.tolist()})
    extra = {"sensors": PAIR_MARK, "accel": acc.to_json(), "alignment": align_json, "static": static_json,
             "_accel": acc, "_alignment": al}
    if ref is not None:
        wmm = ref["model"]
        diff = al.dip_deg - wmm["inclination_deg"]
        sd = float(np.hypot(al.dip_sd_deg, wmm.get("inclination_sd_deg") or 0.0))
        extra["reference"] = {**ref, "dip_minus_model_deg": diff, "dip_minus_model_sd_deg": sd}
    magc.extra.update(extra)


def _refine(acc, magc, al, a_fit, m_fit, pairs_a, pairs_m):
    """Joint least squares over (θ_a, θ_m, δ, I); returns updated accel, mag calibrations and alignment."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from . import model as _model
    from . import nlls, quality
    from .align import Alignment, rotation_from_vector, rotation_undetermined
    from .fitting import derived_uncertainty

    ga, gm = acc.model, magc.model
    pa, pm = _model.n_params(ga), _model.n_params(gm)
    na_, nm_ = nlls.Normaliser.of(a_fit, acc.field), nlls.Normaliser.of(m_fit, magc.field)
    ra, rm = jnp.asarray(na_.readings(a_fit)), jnp.asarray(nm_.readings(m_fit))
    qa, qm = jnp.asarray(na_.readings(pairs_a)), jnp.asarray(nm_.readings(pairs_m))
    r0 = jnp.asarray(al.rotation)
    sig = jnp.asarray([max(acc.sigma / acc.field, 1e-12), max(magc.sigma / magc.field, 1e-12), max(al.sigma, 1e-12)])

    solve, jacobian, fn, expm = _joint_functions(ga, gm)
    y0 = jnp.asarray(np.concatenate([na_.to_normalised(acc.theta, ga), nm_.to_normalised(magc.theta, gm),
                                     np.zeros(3), [np.radians(al.dip_deg)]]))
    args = (ra, rm, qa, qm, r0, sig)
    y, ok, steps = solve(y0, args)
    y = np.asarray(y)
    converged = bool(ok) and bool(np.all(np.isfinite(y)))
    if not converged:
        raise np.linalg.LinAlgError("joint refinement did not converge")
    jac = np.asarray(jacobian(jnp.asarray(y), args))
    e = np.asarray(fn(jnp.asarray(y), args))
    dof = max(len(e) - len(y), 1)
    chi2 = float(e @ e) / dof
    cov_n = chi2 * nlls._inverse_psd(jac.T @ jac)
    d = np.concatenate([na_.diag(ga), nm_.diag(gm), np.ones(4)])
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
                                   undetermined=und, **values)

    acc2 = rebuild(acc, theta_a, cov[sa, sa], a_fit, ga)
    mag2 = rebuild(magc, theta_m, cov[sm, sm], m_fit, gm)

    rot = rotation_from_vector(y[pa + pm:pa + pm + 3]) @ al.rotation
    dip = float(np.arctan2(np.sin(y[-1]), abs(np.cos(y[-1]))))
    ah, mh = acc2.apply(pairs_a), mag2.apply(pairs_m)
    ah = ah / np.linalg.norm(ah, axis=1, keepdims=True)
    mh = mh / np.linalg.norm(mh, axis=1, keepdims=True)
    e_inv = np.einsum("ni,ni->n", ah, mh @ rot.T) + np.sin(dip)
    cov_o = cov[so, so]
    undetermined = rotation_undetermined(cov_o[:3, :3])
    sd_r = np.degrees(np.sqrt(np.clip(np.diag(cov_o)[:3], 0, None)))

    # R·A_m and its sd by the delta method over (θ_m, δ).
    idx = np.r_[pa:pa + pm, pa + pm:pa + pm + 3]
    th_m_j = jnp.asarray(theta_m)

    def rm_flat(v):
        return jnp.ravel(expm(v[pm:]) @ jnp.asarray(rot) @ _model.matrix(v[:pm], gm, jnp))

    g = np.asarray(jax.jacfwd(rm_flat)(jnp.concatenate([th_m_j, jnp.zeros(3)])))
    c = cov[np.ix_(idx, idx)]
    rm_sd = np.sqrt(np.clip(np.einsum("ja,ab,jb->j", g, np.where(np.isfinite(c), c, 0.0), g), 0, None)).reshape(3, 3)

    al2 = Alignment(
        rotation=rot, dip_deg=float(np.degrees(dip)), dip_sd_deg=float(np.degrees(np.sqrt(max(cov_o[3, 3], 0.0)))),
        rotation_sd_deg=sd_r, cov=cov_o, sigma=float(np.sqrt(np.mean(e_inv**2))), rms_before=al.rms_before,
        rms_after=float(np.sqrt(np.mean(e_inv**2))), n=al.n, converged=converged,
        steps=int(steps), undetermined=undetermined, extra={"rm_sd": rm_sd, "chi2": chi2},
    )
    return acc2, mag2, al2


_JOINT_CACHE: dict = {}


def _joint_functions(ga: str, gm: str):
    """Jitted ``solve(y0, args) -> (y, ok, steps)``, ``jacobian(y, args)``, the residual ``fn`` and ``expm``."""
    if (ga, gm) in _JOINT_CACHE:
        return _JOINT_CACHE[(ga, gm)]
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    from . import model as _model
    from . import nlls  # noqa: F401  (float64 on)

    pa, pm = _model.n_params(ga), _model.n_params(gm)

    def expm(w):
        th2 = jnp.dot(w, w)
        small = th2 < 1e-12
        th2s = jnp.where(small, 1.0, th2)
        th = jnp.sqrt(th2s)
        a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
        b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
        k = jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
        return jnp.eye(3) + a * k + b * (k @ k)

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
