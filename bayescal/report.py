"""Plain-text reports for the CLI and ``Calibration.summary()``."""

from __future__ import annotations

import numpy as np

from . import model as _model


def _pm(v, sd, width=12):
    sd_txt = "undetermined" if not np.isfinite(sd) else f"{sd:.3g}"
    return f"{v:>{width}.6g} ± {sd_txt}"


def summary(cal) -> str:
    u = cal.uncertainty
    unit = f" {cal.field_unit}" if cal.field_unit else ""
    lines = [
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
    lines.append(f"  noise sigma: {cal.sigma:.4g}{unit}")
    lines.append(f"  converged: {'yes' if cal.converged else 'NO'} ({cal.steps} steps, start: {q.get('start', '?')})")
    if cal.undetermined:
        from .quality import advice

        lines.append(f"  WARNING: {advice(cal.undetermined)}")
    from .clean import notes

    lines.extend(f"  note: {note}" for note in notes(q, cal.n))  # saturated rows dropped, thinning, repeats
    for extra in cal.extra.get("_report_lines", []):
        lines.append(extra)
    return "\n".join(lines)
