"""Plain-text reports for the CLI and ``Calibration.summary()``."""

from __future__ import annotations

import numpy as np

from bayescal import model as _model
from bayescal.readings.clean import notes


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
    for i, ax in enumerate(_model.AXES):
        lines.append(f"  offset b_{ax}  {_pm(cal.offset[i], u['offset'][i])}")
    for i, ax in enumerate(_model.AXES):
        lines.append(f"  scale  k_{ax}  {_pm(cal.scale[i], u['scale'][i])}")
    for i in range(3):
        for j in range(3):
            if i != j and (i, j) in _model.FREE_MISALIGNMENT[cal.model]:
                name = f"M_{_model.AXES[i]}{_model.AXES[j]}"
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
    obj = cal.extra.get("objective")
    if obj:
        lines.append(f"  estimate: {obj['estimate']} of the {obj['residual']} residual"
                     + (" under the weakly informative priors" if obj.get("prior") else ""))
    lc = q.get("laplace_check")
    if lc and np.isfinite(lc.get("pareto_k", np.nan)):
        esc = lc.get("escalated")
        lines.append(f"  Laplace check: Pareto k {lc['pareto_k']:.2f}"
                     + (f" > {lc['threshold']:g}: standard errors from a short emcee run ({esc['walkers']} walkers x "
                        f"{esc['steps']} steps); use --samples N for a full posterior" if esc else
                        f" <= {lc['threshold']:g}: the Laplace standard errors hold"))
    if q.get("likelihood", {}).get("weight", 1.0) < 1:
        lk = q["likelihood"]
        lines.append(f"  residuals correlated in time: standard errors use {lk['n_eff']:.0f} effective readings of {cal.n}")
    lines.append(f"  converged: {'yes' if cal.converged else 'NO'} ({cal.steps} steps, start: {q.get('start', '?')})")
    if cal.undetermined or q.get("held_by_prior"):
        lines.append(f"  WARNING: {advice(cal.undetermined, q.get('held_by_prior', []), q.get('coverage'))}")
    lines.extend(f"  note: {note}" for note in notes(q, cal.n))  # saturated rows dropped, thinning, repeats
    for extra in cal.extra.get("_report_lines", []):
        lines.append(extra)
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
