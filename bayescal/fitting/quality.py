"""Quality of a calibration: the paper's residual figure, coverage, and what the data leaves undetermined."""

from __future__ import annotations

import numpy as np

from bayescal import model as _model
from bayescal.fitting.ols import sphere_residual_percent
from bayescal.linalg import row_norms
from bayescal.readings.sphere_coverage import N_BINS, session_bins_many

# Relative standard errors above these mean "the data does not determine it".
UNDETERMINED_OFFSET = 0.05  # offset sd as a fraction of the field
UNDETERMINED_SCALE = 0.05  # scale sd as a fraction of the scale
UNDETERMINED_COUPLING = 0.05  # misalignment sd (dimensionless, ≈ radians)


def residual_percent(calibrated, field: float) -> float:
    """The paper's headline figure: ``100 · std(|c| − F) / F``."""
    norms = row_norms(calibrated)
    return float(100.0 * np.std(norms - field) / field)


def report(raw, calibrated, field: float, sphere=None) -> dict:
    """``residual_percent`` after calibration, ``residual_percent_raw`` of the raw cloud about its best sphere
    (``sphere``: its ``(centre, radius)`` when already fitted, as for the sphere start), and the fraction of
    the sphere of directions covered, counted on the raw cloud's own spheres
    (:func:`bayescal.readings.sphere_coverage.session_coverage`): it does not depend on the fit it judges, and it never
    decreases as readings are added."""
    return reports([raw], [calibrated], field, [sphere])[0]


def reports(raws, calibrateds, fields, spheres=None, threads: int = 1) -> list[dict]:
    """:func:`report` of many sessions at once (the fleet fit), each the same as :func:`report` of that one:
    the coverage of all of them in one batched call (:func:`bayescal.readings.sphere_coverage.session_bins_many`,
    on ``threads`` threads). ``fields``: one field for all, or one a session; ``spheres``: as for :func:`report`,
    one a session."""
    fields = np.broadcast_to(np.asarray(fields, dtype=float), (len(raws),))
    spheres = [None] * len(raws) if spheres is None else list(spheres)
    hits = np.count_nonzero(session_bins_many(raws, threads=threads), axis=1) if len(raws) else []
    res, raw_res = [None] * len(raws), [None] * len(raws)
    groups: dict = {}
    for k, (r, c, sph) in enumerate(zip(raws, calibrateds, spheres)):
        if sph is None or np.ndim(r) != 2 or np.shape(c) != np.shape(r):
            res[k], raw_res[k] = residual_percent(c, float(fields[k])), sphere_residual_percent(r, sph)
        else:
            groups.setdefault(len(r), []).append(k)
    for idx in groups.values():  # sessions of one length: the same reductions, row by row, in one call each
        f = fields[idx]
        norms = row_norms(np.stack([np.asarray(calibrateds[k], dtype=float) for k in idx]))
        spread = 100.0 * np.std(norms - f[:, None], axis=1) / f
        centre = np.stack([np.asarray(spheres[k][0], dtype=float) for k in idx])
        radius = np.array([float(spheres[k][1]) for k in idx])
        d = row_norms(np.stack([np.asarray(raws[k], dtype=float) for k in idx]) - centre[:, None, :])
        with np.errstate(invalid="ignore", divide="ignore"):
            raw_spread = 100.0 * np.std(d - radius[:, None], axis=1) / radius
        for pos, k in enumerate(idx):
            res[k] = float(spread[pos])
            raw_res[k] = float(raw_spread[pos]) if radius[pos] > 0 else float("nan")
    return [{"residual_percent": a, "residual_percent_raw": b, "coverage": float(h / N_BINS)}
            for a, b, h in zip(res, raw_res, hits)]


def undetermined(values: dict, unc: dict, gauge: str, drift: dict | None = None) -> list[str]:
    """Names of the parameters the data does not pin down.

    A parameter is undetermined when its standard error is large (relative to
    the field, so units do not matter: an offset sd above 5 % of the field, a
    scale sd above 5 % of the scale, a coupling sd above 0.05), or when
    ``drift`` (how far each value moved when a fit that had not converged was
    continued) exceeds one standard error: least squares is running off along it.
    """

    # Python floats, not numpy scalars: the fleet calls this once a session (47 → 26 µs a call)
    k = np.abs(np.asarray(values["scale"], dtype=float)).tolist()
    k_mean = (k[0] + k[1] + k[2]) / 3  # np.mean's bits (not sum(), which compensates since Python 3.12)
    sd = {key: np.asarray(v, dtype=float).tolist() for key, v in unc.items()}
    moved = {key: np.asarray(v, dtype=float).tolist() for key, v in drift.items()} if drift else None
    names = []
    for key, idx, label in _model.derived_labels(gauge):  # a symmetric gauge's couplings once, as the lower entry
        s, d = sd[key], moved[key] if moved else None
        for i in idx if key == "misalignment" else idx[:1]:
            s, d = s[i], None if d is None else d[i]
        limit = (UNDETERMINED_OFFSET * k_mean if key == "offset" else UNDETERMINED_SCALE * k[idx[0]]
                 if key == "scale" else UNDETERMINED_COUPLING)
        if not (s <= limit and (0.0 if d is None else d) <= s):
            names.append(label)
    return names
