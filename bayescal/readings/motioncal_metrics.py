"""PJRC MotionCal's four calibration-quality figures, for a batch of calibrated readings.

MotionCal (github.com/PaulStoffregen/MotionCal) feeds every buffered reading,
already calibrated by its current fit (``apply_calibration`` in ``rawdata.c``,
called from ``display_callback`` in ``visualize.c``), to ``quality_update`` in
``quality.c``, and shows four percentages. Here ``c`` is an (n, 3) array of
calibrated readings (so the centre is the origin) and ``F`` the field they
should have; ``m_k = |c_k|``.

- **gaps** (``quality_surface_gap_error``): the sphere of directions is cut into
  100 equal-area regions (``sphere_region``: caps above ±78.52°, 15 regions per
  temperate band, 34 per tropical band, edges at ±42.84° and 0°); a region with
  no reading costs 1, with one 0.2, with two 0.01; the sum is the percentage.
  Reused from :func:`bayescal.readings.sphere_coverage.bin_counts` / :func:`~bayescal.readings.sphere_coverage.gap_error`.
- **variance** (``quality_magnitude_variance_error``): MotionCal gives
  ``100 · sqrt(mean((m − mean m)²)) / mean m``. Here the known ``F`` takes the
  place of the sample mean (MotionCal's stand-in for the field):
  ``100 · sqrt(mean((m − F)²)) / F``. The two agree when ``mean m = F``; only the
  second notices a cloud that is the wrong size or far off the origin.
- **wobble** (``quality_wobble_error``): with ``R`` the radius, ``p_i`` the mean
  of the readings in occupied region ``i`` and ``u_i`` MotionCal's fixed "ideal"
  unit direction of that region (``sphereideal`` in ``quality_reset``), the
  offset ``o = mean over occupied regions of (p_i − R u_i)`` and the figure is
  ``100 · |o| / R`` (100 with no data). MotionCal takes ``R = mean m``; here
  ``R = F``. Because each region counts once, however many readings it holds, a
  full sphere displaced by ``d`` scores about ``100 · |d| / (3 F)``, not
  ``100 · |d| / F``. The ideal table is MotionCal's as written, including its
  slip for regions 84–98 (longitude index ``i − 1`` where ``i − 84`` was meant);
  over a full sphere the slip cancels, on a partial one it does not.
- **fit_error** (``quality_spherical_fit_error`` returns ``magcal.FitError``, set
  in ``MagCal_Run`` from ``fUpdateCalibration4INV`` / ``7EIG`` / ``10EIG`` in
  ``magcal.c``): ``50 · sqrt(λ_min / n) / B²``, where λ_min is the residual sum of
  squares of the algebraic ellipsoid equation ``(r − V)ᵀ A (r − V) − B² = 0`` at
  its eigen-fit. Divided by ``B²`` that residual is ``|c|² − B²`` in calibrated
  units, so the same figure at the calibration under test is
  ``50 · sqrt(mean(((m² − F²) / F²)²))`` (≈ 100 · RMS(m − F) / F when small).
  How it differs from MotionCal: it is evaluated at the calibration being judged
  (centre 0, unit soft iron, ``B = F``) instead of at the algebraic fit that
  minimises it, so it also counts offset and scale errors; MotionCal's
  15–80 µT range test on ``B`` and its fit-error ageing are left out (units here
  are arbitrary). MotionCal's solver floors are kept: below 40 readings there is
  no fit (100 %), below 100 the 4-element solver's floor of 12 %, below 150 the
  7-element solver's 7.5 %.

The send button is enabled when gaps < 15, variance < 4.5, wobble < 4 and fit
error < 5 (``MyFrame::OnTimer`` in ``gui.cpp``), disabled again only when all
four exceed 20, 5, 5 and 6. :data:`ARDUPILOT` records ArduPilot's own acceptance
rules for its compass and accelerometer fits, for comparison.
"""

from __future__ import annotations

import numpy as np

from bayescal.linalg import row_norms
from bayescal.readings.sphere_coverage import N_BINS, bin_counts, bin_index, gap_error

__all__ = ["THRESHOLDS", "GAPS_MAX", "VARIANCE_MAX", "WOBBLE_MAX", "FIT_ERROR_MAX", "DISABLE_ABOVE",
           "ARDUPILOT", "metrics", "passes", "gaps", "variance", "wobble", "fit_error"]

# MotionCal gui.cpp, MyFrame::OnTimer: `gaps < 15.0f && variance < 4.5f && wobble < 4.0f && fiterror < 5.0f`
GAPS_MAX, VARIANCE_MAX, WOBBLE_MAX, FIT_ERROR_MAX = 15.0, 4.5, 4.0, 5.0
THRESHOLDS = {"gaps": GAPS_MAX, "variance": VARIANCE_MAX, "wobble": WOBBLE_MAX, "fit_error": FIT_ERROR_MAX}
# same function: the button is disabled again only when `gaps > 20 && variance > 5 && wobble > 5 && fiterror > 6`
DISABLE_ABOVE = {"gaps": 20.0, "variance": 5.0, "wobble": 5.0, "fit_error": 6.0}

# ArduPilot (github.com/ArduPilot/ardupilot) acceptance rules; compass units are milligauss, accel m/s².
ARDUPILOT = {
    "compass": {
        # AP_Compass.cpp var_info "CAL_FIT" = AP_COMPASS_CALIBRATION_FITNESS_DEFAULT (AP_Compass.h), mGauss;
        # CompassCalibrator.cpp fit_acceptable(): mean((radius - |W (s + offset)|)²) <= tolerance², an RMS limit
        "fitness_default": 16.0,
        # AP_Compass_Calibration.cpp _start_calibration: internal or non-primary compasses get CAL_FIT * 2
        "fitness_internal_factor": 2.0,
        # CompassCalibrator.cpp fit_acceptable(): FIELD_RADIUS_MIN < radius < FIELD_RADIUS_MAX (mGauss)
        "radius_range": (150.0, 950.0),
        # CompassCalibrator.cpp fit_acceptable(): 0.2 < diag < 5.0 on each axis
        "diag_range": (0.2, 5.0),
        # CompassCalibrator.cpp fit_acceptable(): |offdiag| < 1.0 on each
        "offdiag_max": 1.0,
        # fit_acceptable(): |offset| < COMPASS_OFFS_MAX, default AP_COMPASS_OFFSETS_MAX_DEFAULT (AP_Compass.cpp)
        "offset_max_default": 1800.0,
        # CompassCalibrator.cpp fix_radius(): WMM field / radius within [1/1.5, 1.5] else BAD_RADIUS
        # (COMPASS_MAX_SCALE_FACTOR in CompassCalibrator.h; older releases used 0.85 .. 1.4)
        "scale_factor_range": (1.0 / 1.5, 1.5),
    },
    "accel": {
        # AccelCalibrator.h ACCEL_CAL_TOLERANCE; AccelCalibrator.cpp new_sample(): `_fitness < _conf_tolerance`,
        # _fitness = mean((GRAVITY_MSS - |M (s + offset)|)²) in (m/s²)², not squared again: RMS < 0.316 m/s²
        "fitness_tolerance": 0.1,
        # AccelCalibrator.cpp accept_result(): |offset| <= GRAVITY_MSS on each axis
        "offset_max": 9.80665,
        # AccelCalibrator.cpp accept_result(): 0.8 <= diag <= 1.2 on each axis (off-diagonals are not checked)
        "diag_range": (0.8, 1.2),
    },
}


def _ideal() -> np.ndarray:
    """MotionCal's ``sphereideal`` table (quality_reset), one unit direction per region, as written."""
    u = np.zeros((N_BINS, 3))
    u[0] = (0.0, 0.0, 1.0)
    u[99] = (0.0, 0.0, -1.0)
    for first, last, width, lon_base, lat in ((1, 15, 15, 1, 1.05911), (16, 49, 34, 16, 0.37388),
                                              (50, 83, 34, 50, -0.37388), (84, 98, 15, 1, -1.05911)):
        i = np.arange(first, last + 1)
        lon = (i - lon_base + 0.5) * (2 * np.pi / width)  # 84..98 use i - 1, as in quality.c
        u[i] = np.column_stack([-np.cos(lon) * np.cos(lat), -np.sin(lon) * np.cos(lat), np.full(len(i), np.sin(lat))])
    return u


_IDEAL = _ideal()


def _rows(calibrated) -> np.ndarray:
    x = np.asarray(calibrated, dtype=float).reshape(-1, 3)
    return x[np.all(np.isfinite(x), axis=1)]


def _field(field) -> float:
    f = float(field)
    if not np.isfinite(f) or f <= 0:
        raise ValueError(f"field must be a positive number, got {field!r}")
    return f


def gaps(calibrated) -> float:
    """MotionCal's surface-gap error in percent for calibrated readings (directions about the origin)."""
    return gap_error(bin_counts(_rows(calibrated), center=np.zeros(3)))


def variance(calibrated, radius: float | None = None) -> float:
    """Spread of ``|c|`` in percent, ``100·RMS(|c| − radius)/radius``; ``radius=None``: MotionCal's sample mean."""
    m = np.linalg.norm(_rows(calibrated), axis=1)
    if len(m) == 0:
        return 100.0
    r = float(m.mean()) if radius is None else _field(radius)
    return float(100.0 * np.sqrt(np.mean((m - r) ** 2)) / r)


def wobble(calibrated, radius: float | None = None) -> float:
    """MotionCal's wobble in percent: mean offset of the region means from ``radius`` × the ideal directions."""
    x = _rows(calibrated)
    if len(x) == 0:
        return 100.0
    r = float(np.linalg.norm(x, axis=1).mean()) if radius is None else _field(radius)
    idx = bin_index(x)
    counts = np.bincount(idx, minlength=N_BINS)
    sums = np.zeros((N_BINS, 3))
    np.add.at(sums, idx, x)
    hit = counts > 0
    offset = (sums[hit] / counts[hit, None] - r * _IDEAL[hit]).mean(axis=0)
    return float(100.0 * np.linalg.norm(offset) / r)


def fit_error(calibrated, field: float) -> float:
    """MotionCal's fit error ``50·sqrt(mean(((|c|²−F²)/F²)²))`` at this calibration, with its solver floors."""
    return _fit_error_of_norms(np.linalg.norm(_rows(calibrated), axis=1), _field(field))


def _fit_error_of_norms(m, f: float) -> float:
    n = len(m)
    if n < 40:  # MINMEASUREMENTS4CAL: MotionCal has no fit yet and shows its initial 100 %
        return 100.0
    e = float(50.0 * np.sqrt(np.mean(((m**2 - f**2) / f**2) ** 2)))
    if n < 100:  # MINMEASUREMENTS7CAL: the 4-element solver's floor
        return max(e, 12.0)
    if n < 150:  # MINMEASUREMENTS10CAL: the 7-element solver's floor
        return max(e, 7.5)
    return e


def metrics(calibrated, field: float) -> dict:
    """MotionCal's four figures (percent) for calibrated readings that should have magnitude ``field``: those of
    :func:`gaps`, :func:`variance`, :func:`wobble` and :func:`fit_error`, from one pass (the finite rows, their
    norms and their regions once; 10⁵ readings 12 ms against 42 ms for the four)."""
    f = _field(field)
    x = _rows(calibrated)
    if len(x) == 0:
        return {"gaps": gap_error(np.zeros(N_BINS, dtype=int)), "variance": 100.0, "wobble": 100.0,
                "fit_error": fit_error(x, f)}
    m = row_norms(x)
    idx = bin_index(x)
    on = m > 0  # gaps: directions about the origin (a row on it has none)
    counts = np.bincount(idx, minlength=N_BINS)
    sums = np.column_stack([np.bincount(idx, weights=x[:, j], minlength=N_BINS) for j in range(3)])
    hit = counts > 0
    offset = (sums[hit] / counts[hit, None] - f * _IDEAL[hit]).mean(axis=0)
    return {"gaps": gap_error(counts if on.all() else np.bincount(idx[on], minlength=N_BINS)),
            "variance": float(100.0 * np.sqrt(np.mean((m - f) ** 2)) / f),
            "wobble": float(100.0 * np.linalg.norm(offset) / f), "fit_error": _fit_error_of_norms(m, f)}


def passes(m: dict) -> bool:
    """True when every figure of :func:`metrics` is below MotionCal's send threshold (:data:`THRESHOLDS`)."""
    return all(m[k] < v for k, v in THRESHOLDS.items())
