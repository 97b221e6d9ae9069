"""The plain-text reports of ``Calibration.summary()`` and ``PairCalibration.summary()`` (what the CLI
prints), rendered from what the calibration holds, so a loaded file reports as the fitted one did.

The posterior tables come from :mod:`bayescal.posterior.summary` and :mod:`bayescal.pair.posterior`
(which load jax): this module is imported when a report is asked for, not with the calibration.
"""

from __future__ import annotations

import math

import numpy as np

from bayescal import model as _model
from bayescal.pair.posterior import report_lines as pair_posterior_lines
from bayescal.posterior.summary import report_lines as posterior_lines
from bayescal.readings.clean import notes
from bayescal.vocabulary import AXES


def _pm(v, sd, width=12):
    sd_txt = "undetermined" if not np.isfinite(sd) else f"{sd:.3g}"
    return f"{v:>{width}.6g} ± {sd_txt}"


def verdict_lines(cal) -> list[str]:
    """``verdict: …`` (with the heading bound of a magnetometer), then one line per reason."""
    q = cal.quality
    v = q.get("verdict")
    if v is None:
        return []
    head = f"verdict: {v}"
    hd = q.get("heading_error_deg")
    if cal.sensor == "mag" and hd is not None:
        bound = "undetermined" if not np.isfinite(hd) else f"{hd:.2f} deg"
        head += f"  (heading error from the calibration's uncertainty: {bound} at 95 %, level, dip {q.get('heading_dip_deg', 60):g} deg)"
    return [head] + [f"  - {reason}" for reason in q.get("reasons", [])]


def summary(cal) -> str:
    u = cal.uncertainty
    unit = f" {cal.field_unit}" if cal.field_unit else ""
    lines = verdict_lines(cal) + [
        f"bayescal calibration: {cal.sensor}, model {cal.model}, field {cal.field:g}{unit}, n = {cal.n}",
        "  c = A (r - b),  A = M · diag(1/k)",
        "",
        "  parameter        value ± standard error",
    ]
    for i, ax in enumerate(AXES):
        lines.append(f"  offset b_{ax}  {_pm(cal.offset[i], u['offset'][i])}")
    for i, ax in enumerate(AXES):
        lines.append(f"  scale  k_{ax}  {_pm(cal.scale[i], u['scale'][i])}")
    for i in range(3):
        for j in range(3):
            if i != j and (i, j) in _model.FREE_MISALIGNMENT[cal.model]:
                name = f"M_{AXES[i]}{AXES[j]}"
                lines.append(f"  misalign {name} {_pm(cal.misalignment[i, j], u['misalignment'][i, j], 11)}")
    lines.append("")
    lines.append("  matrix A:")
    for row in np.asarray(cal.matrix):
        lines.append("    [" + "  ".join(f"{v:>13.6g}" for v in row) + "]")
    q = cal.quality
    lines.append("")
    lines.append(f"  residual 100·std(|c|-F)/F: raw (best sphere) {q.get('residual_percent_raw', float('nan')):.3f} %"
                 f"  ->  calibrated {q.get('residual_percent', float('nan')):.3f} %")
    if "coverage" in q:
        lines.append(f"  coverage of the sphere of directions: {100 * q['coverage']:.0f} %")
    if "field_error_percent" in q:
        fe = q["field_error_percent"]
        lines.append("  field error over the whole sphere from the calibration's uncertainty (1 sd, RMS): "
                     + ("undetermined" if not np.isfinite(fe) else f"{fe:.3g} %"))
    if "motioncal" in q:
        m = q["motioncal"]
        lines.append(f"  MotionCal's figures: gaps {m['gaps']:.1f} %, variance {m['variance']:.2f} %, "
                     f"wobble {m['wobble']:.2f} %, fit error {m['fit_error']:.2f} %")
    lines.append(f"  noise sigma: {cal.sigma:.4g}{unit}")
    obj = cal.objective
    if obj:
        pop = (obj.get("prior") or {}).get("population")
        under = (f" under the population prior of {pop.get('boards')} boards ({pop.get('source') or 'this tray'}, "
                 f"{pop.get('date')})" if pop else " under the weakly informative priors" if obj.get("prior") else "")
        lines.append(f"  estimate: {obj['estimate']} of the {obj['residual']} residual{under}")
    lc = q.get("laplace_check")
    if lc and np.isfinite(lc.get("pareto_k", np.nan)):
        esc = lc.get("escalated")
        on = ""
        if lc.get("rows") and lc["rows"] < cal.n:  # files before the weighted subsample: its readings at their own weight
            on = (f" (on {lc['rows']} evenly spaced readings standing for all {cal.n})" if lc.get("weighted")
                  else f" (on {lc['rows']} evenly spaced readings)")
        lines.append(f"  Laplace check: Pareto k {lc['pareto_k']:.2f}{on}"
                     + (f" > {lc['threshold']:g}: {_escalation(esc)}; use --samples N for a full posterior" if esc else
                        f" <= {lc['threshold']:g}: the Laplace standard errors hold"))
    if q.get("likelihood", {}).get("weight", 1.0) < 1:
        lk = q["likelihood"]
        lines.append(f"  residuals correlated in time: standard errors use {lk['n_eff']:.0f} effective readings of {cal.n}")
    lines.append(f"  converged: {'yes' if cal.converged else 'NO'} ({cal.steps} steps, start: {q.get('start', '?')})")
    if cal.undetermined or q.get("held_by_prior"):
        lines.append(f"  WARNING: {advice(cal.undetermined, q.get('held_by_prior', []), q.get('coverage'))}")
    lines.extend(f"  note: {note}" for note in notes(q, cal.n))  # saturated rows dropped, thinning, repeats
    st = cal.static
    if st and st.get("mode") == "low-motion":
        lines.append(f"  WARNING: {st['warning']} ({st['rows']} of {st['of']} rows)")
    elif st and st.get("intervals") is not None:
        lines.append(f"  static poses: {st['poses']} detected ({st['mode']})")
        if st.get("saturated_rows_dropped"):
            lines.append(f"  {st['saturated_rows_dropped']} readings at the ADC rails dropped before averaging the poses")
    lines += temperature_lines(cal.temperature)
    post = cal.posterior
    if post and post.get("sampled") is False:
        lines += ["", f"  posterior: not sampled ({post.get('reason', 'no point fit to start from')})"]
    elif post and not post.get("joint"):  # a pair's joint posterior is the pair report's table
        lines += posterior_lines(cal, as_arrays(post), cal.significance or {})
    return "\n".join(lines)


def advice(names: list[str], held: list[str] = (), coverage: float | None = None) -> str:
    """What to do when parameters are undetermined or held by the prior, in one sentence.

    With most of the sphere covered, turn the sensor over; with little of it (a board that cannot be
    turned over), the way out is information from elsewhere: a prior, the paper's diagonal model, or
    the posterior."""
    names = list(dict.fromkeys([*held, *names]))
    if not names:
        return ""
    axes = sorted({n[0] for n in names if n[1] == "-"}) or list("xyz")
    point = " and ".join(a.upper() for a in axes)
    if coverage is not None and coverage < 0.3:
        return (f"the data does not determine {', '.join(names)}: if the board can be turned, record more orientations; "
                "if it cannot, give the datasheet sensitivity (--prior with nominal_scale), fit the paper's diagonal "
                "model (--model diagonal), or run --samples N for intervals that say what the data leave open")
    return (f"the data does not determine {', '.join(names)}: record more orientations, "
            f"pointing the {point} axis both along and against the field (turn the sensor over)")


def pair_summary(cal) -> str:
    """The plain-text report of a :class:`~bayescal.calibration.PairCalibration`."""
    acc, al = cal.accel, cal.alignment
    st = cal.static or {}
    lines = ["accelerometer", "-------------", acc.summary()]
    if st.get("mode") == "low-motion":
        lines.append(f"  static poses: none; {st.get('poses')} low-motion rows of {st.get('of')}. WARNING: {st.get('warning')}")
    elif st.get("mode") in ("rows", "time"):
        lines.append(f"  static poses: {st.get('poses')} detected ({st.get('mode')}), {st.get('distinct')} distinct")
    else:
        lines.append(f"  static poses: every row ({st.get('poses')})")
    lines += ["", "magnetometer (own frame, symmetric gauge)", "-----------------------------------------", cal.mag.summary(), ""]
    lines += ["alignment (paper §4)", "--------------------", al.summary()]
    rm = cal.mag_matrix_in_accel_frame
    rm_sd = None if al.rm_sd is None else np.asarray(al.rm_sd, dtype=float)
    if rm_sd is not None and not np.isfinite(rm_sd).any():
        rm_sd = None  # nothing known: say so once
        lines.append("magnetometer matrix in the accelerometer frame, R·A_m (sd unknown: the alignment is not determined):")
    else:
        lines.append("magnetometer matrix in the accelerometer frame, R·A_m" + (" (± sd)" if rm_sd is not None else "") + ":")
    for i, row in enumerate(rm):
        cells = [f"{v:>13.6g}" + (f" ± {_sd(rm_sd[i][j], '.2g')}" if rm_sd is not None else "") for j, v in enumerate(row)]
        lines.append("  [" + "  ".join(cells) + "]")
    if cal.posterior:
        lines += pair_posterior_lines(cal, as_arrays(cal.posterior))
    ref = cal.reference
    if isinstance(ref, dict):
        mdl, loc = ref["model"], ref["location"]
        sd_note = ""
        if ref.get("dip_minus_model_sd_source") == "posterior":
            sd_note = f" (posterior sd; Laplace {_sd(ref.get('dip_minus_model_laplace_sd_deg'))})"
        lines += ["", f"reference at {loc['lat']:.5f}, {loc['lon']:.5f}, {loc['alt_m']:.0f} m ({mdl['edition']}, {mdl['decimal_year']:.2f}):",
                  f"  field {mdl['total_uT']:.3f} µT, inclination {mdl['inclination_deg']:.3f} ± {mdl.get('inclination_sd_deg') or 0:.2f} deg, "
                  f"declination {mdl['declination_deg']:.3f} deg; gravity {ref['gravity_m_s2']:.6f} m/s²",
                  f"  estimated dip - model inclination: {ref['dip_minus_model_deg']:+.3f} ± {_sd(ref['dip_minus_model_sd_deg'])} deg"
                  + sd_note + ("" if al.dip_determined else " (the dip is not determined: no comparison)")]
        if mdl.get("warning"):
            lines.append(f"  WARNING: {mdl['warning']}")
        if ref["dip_minus_model_deg"] * mdl["inclination_deg"] < 0 and abs(al.dip_deg + mdl["inclination_deg"]) < abs(ref["dip_minus_model_deg"]):
            lines.append("  the estimated dip has the wrong sign: does the accelerometer report gravity (down) instead of "
                         "specific force (up at rest)? Negate its axes and refit.")
    return "\n".join(lines)


def _sd(v, fmt=".3f") -> str:
    """An sd for the report: ``unknown`` when infinite (in memory) or null (from a file)."""
    return "unknown" if v is None or not math.isfinite(v) else format(v, fmt)


_ARRAY_KEYS = {"mean", "sd", "hdi_low", "hdi_high", "ess_bulk", "r_hat", "cov"}


def as_arrays(v, key=None):
    """A posterior summary as the sampler made it: its statistics (lists, from a file) back to float
    arrays, null to NaN, so that a loaded calibration reports as the fitted one did."""
    if isinstance(v, dict):
        return {k: as_arrays(x, k) for k, x in v.items()}
    if key in _ARRAY_KEYS and isinstance(v, list) and _numeric(v):
        return np.array(_nan_none(v), dtype=float)
    return v


def _numeric(x) -> bool:
    if isinstance(x, list):
        return bool(x) and all(_numeric(y) for y in x)
    return x is None or (isinstance(x, (int, float)) and not isinstance(x, bool))


def _nan_none(x):
    return [_nan_none(y) for y in x] if isinstance(x, list) else (np.nan if x is None else x)


def _escalation(esc: dict) -> str:
    """What replaced the Laplace standard errors (a bootstrap now; a short emcee run in files written before the bootstrap)."""
    if esc.get("method") == "parametric bootstrap":
        if esc.get("used") is False:
            return (f"only {esc['converged']} of {esc['replicates']} bootstrap refits converged, so the Laplace "
                    "standard errors stay and may be too small")
        return f"standard errors widened by a parametric bootstrap ({esc['converged']} refits of simulated sessions)"
    return f"standard errors from a short emcee run ({esc.get('walkers')} walkers x {esc.get('steps')} steps)"


def gyro_summary(g) -> str:
    """The plain-text report of a :class:`~bayescal.calibration.GyroCalibration`."""
    u, q = g.uncertainty, g.quality
    lines = [f"bayescal calibration: gyro, rates in {g.unit}, axes in the accelerometer's frame",
             "  w = A (r - b),  A = M · diag(1/k),  M unit-diagonal and full", "",
             "  parameter        value ± standard error"]
    for i, ax in enumerate(AXES):
        lines.append(f"  bias   b_{ax}  {_pm(g.offset[i], u['offset'][i])}  {g.unit}")
    for i, ax in enumerate(AXES):
        lines.append(f"  scale  k_{ax}  {_pm(g.scale[i], u['scale'][i])}")
    for i in range(3):
        for j in range(3):
            if i != j:
                lines.append(f"  misalign M_{AXES[i]}{AXES[j]} {_pm(g.misalignment[i, j], u['misalignment'][i, j], 11)}")
    miss = q.get("gravity_miss_deg", {})
    lines += ["", f"  poses {q.get('poses')}, motions {q.get('motions')}, initial still {q.get('initial_still_s', 0):.1f} s",
              f"  gravity carried from pose to pose, RMS miss: raw {miss.get('raw', float('nan')):.3f}°, bias removed "
              f"{miss.get('bias_only', float('nan')):.3f}°  ->  calibrated {miss.get('calibrated', float('nan')):.4f}°"]
    drift = q.get("bias", {}).get("drift")
    if drift:
        spread = ", ".join(f"{v:.3g}" for v in drift["spread"])
        lines.append(f"  bias between the {q['bias']['intervals']} static intervals: spread ({spread}) {g.unit}; "
                     f"chi-square p = {drift['p_value']:.3g}: "
                     + ("it drifts (significant), its standard error is the spread's" if drift["significant"]
                        else "no drift beyond the noise"))
    lines += temperature_lines(g.temperature)  # the bias slopes (bayescal.gyro.temperature)
    for o in q.get("left_out", []):
        lines.append(f"  left out: the motion of rows {o['rows'][0] + 1}-{o['rows'][1] + 1} (gravity missed by "
                     f"{o['miss_deg']:.2f}° after a first fit: a knock, a slip or a gap the time stamps do not show)")
    turn = q.get("turn_deg")
    if turn is not None:
        lines.append("  turned about x, y, z in all: " + ", ".join(f"{v:.0f}°" for v in turn))
    lines.append(f"  converged: {'yes' if g.converged else 'NO'} ({g.steps} steps)")
    for reason in g.undetermined:
        lines.append(f"  WARNING: {reason}")
    held = q.get("held_by_prior") or []
    if held:
        lines.append(f"  WARNING: {', '.join(held)} held by the prior (prior share > 50 %): turn the board about "
                     "every axis between poses")
    post = g.posterior
    if post and post.get("sampled"):
        lines += ["", f"  posterior (emcee, {post['walkers']} walkers x {post['steps']} steps, first {post['burn_in']} "
                      f"burn-in; acceptance {post['acceptance']:.2f}; the bias is not sampled):",
                  "  parameter            mean          sd     94% HDI                    ess_bulk  r_hat"]
        entries = [(f"k_{ax}", "scale", (i,)) for i, ax in enumerate(AXES)]
        entries += [(f"M_{AXES[i]}{AXES[j]}", "misalignment", (i, j)) for i in range(3) for j in range(3) if i != j]
        for label, key, idx in entries:
            e = {k: np.asarray(v)[idx] for k, v in post[key].items()}
            lines.append(f"  {label:<10} {e['mean']:>14.6g} {e['sd']:>11.3g}  [{e['hdi_low']:>10.6g}, {e['hdi_high']:>10.6g}]"
                         f"  {e['ess_bulk']:>8.0f}  {e['r_hat']:.3f}")
    return "\n".join(lines)


def temperature_lines(t) -> list[str]:
    """The offset slopes of a ``temperature`` section, and what the test said."""
    if not t:
        return []
    lo, hi = t["range_c"]
    head = f"  temperature {lo:.1f} to {hi:.1f} °C, reference T0 = {t['reference_c']:.2f} °C ({t['model']})"
    if t.get("offset_slope") is None:
        return [head] + [f"  WARNING: {u}" for u in t.get("undetermined", [])]
    s, sd = t["offset_slope"], t["uncertainty"]["offset_slope"]
    test = t.get("test", {})
    verdict = ("the drift is significant; the offsets are those at T0, and apply uses the temperature column"
               if t.get("applied") else "no significant drift; the slopes are recorded, not applied")
    post = t.get("posterior") or {}
    lines = [head, "  offset slope per °C: " + ", ".join(f"{v:.4g} ± {e:.2g}" for v, e in zip(s, sd)),
             f"  likelihood-ratio test against no slopes: p = {test.get('p_value', float('nan')):.3g}"
             + ("" if t.get("decided_by") == "posterior" else f": {verdict}")]
    if post.get("sampled") is False:
        lines.append(f"  slopes' posterior: not sampled ({post.get('reason', '')})")
    elif "offset_slope" in post:
        e = post["offset_slope"]
        lines.append("  slopes' posterior (94 % HDI): " + ", ".join(
            f"{m:.4g} ± {d:.2g} [{lo:.4g}, {hi:.4g}]"
            for m, d, lo, hi in zip(e["mean"], e["sd"], e["hdi_low"], e["hdi_high"])))
        if post["test"].get("used", True):
            lines.append("  posterior test (joint region of the slopes reaching 0): "
                         f"p = {post['test']['p_value']:.3g}: {verdict}")
        else:
            lines.append(f"  WARNING: slopes' posterior: {post['test']['why_not']}")
    return lines + [f"  WARNING: {u}" for u in t.get("undetermined", [])]
