"""Quality of a calibration: the paper's residual figure, coverage, and what the data leaves undetermined."""

from __future__ import annotations

import numpy as np

from bayescal import model as _model


def residual_percent(calibrated, field: float) -> float:
    """The paper's headline figure: ``100 · std(|c| − F) / F``."""
    norms = np.linalg.norm(np.asarray(calibrated, dtype=float), axis=1)
    return float(100.0 * np.std(norms - field) / field)


def report(raw, calibrated, field: float) -> dict:
    """``residual_percent`` after calibration, ``residual_percent_raw`` of the raw cloud about its best sphere,
    and the fraction of the sphere of directions covered, counted on the raw cloud's own spheres
    (:func:`bayescal.readings.sphere_coverage.session_coverage`): it does not depend on the fit it judges, and it never
    decreases as readings are added."""
    from bayescal.fitting.ols import sphere_residual_percent

    out = {
        "residual_percent": residual_percent(calibrated, field),
        "residual_percent_raw": sphere_residual_percent(raw),
    }
    from bayescal.readings.sphere_coverage import session_coverage

    out["coverage"] = float(session_coverage(raw))
    return out


def undetermined(values: dict, unc: dict, gauge: str, drift: dict | None = None) -> list[str]:
    """Names of the parameters the data does not pin down.

    A parameter is undetermined when its standard error is large (relative to
    the field, so units do not matter: an offset sd above 5 % of the field, a
    scale sd above 5 % of the scale, a coupling sd above 0.05), or when
    ``drift`` (how far each value moved when a fit that had not converged was
    continued) exceeds one standard error: least squares is running off along it.
    """
    from bayescal.fitting.sensor import UNDETERMINED_COUPLING, UNDETERMINED_OFFSET, UNDETERMINED_SCALE

    names = []
    drift = drift or {key: np.zeros_like(np.asarray(v, dtype=float)) for key, v in unc.items()}

    def bad(key, idx, limit):
        return not (unc[key][idx] <= limit and drift[key][idx] <= unc[key][idx])

    k = np.abs(np.asarray(values["scale"], dtype=float))
    k_mean = float(np.mean(k))
    for i, ax in enumerate(_model.AXES):
        if bad("offset", i, UNDETERMINED_OFFSET * k_mean):
            names.append(f"{ax}-offset")
    for i, ax in enumerate(_model.AXES):
        if bad("scale", i, UNDETERMINED_SCALE * k[i]):
            names.append(f"{ax}-scale")
    for i, j in _model.FREE_MISALIGNMENT[gauge]:
        if gauge == "symmetric" and i < j:
            continue  # A symmetric: report each coupling once, as the lower entry
        if bad("misalignment", (i, j), UNDETERMINED_COUPLING):
            names.append(f"misalignment {_model.AXES[i]}{_model.AXES[j]}")
    return names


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
