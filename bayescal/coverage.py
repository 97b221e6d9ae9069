"""How much of the sphere of directions a session covers (MotionCal's "gaps" figure).

The sphere is cut into :data:`N_BINS` = 100 regions of equal area, laid out as
in PJRC MotionCal's ``quality.c``: a polar cap of 1 region at each pole, a
temperate band of 15 regions and a tropical band of 34 regions in each
hemisphere (1 + 15 + 34 + 34 + 15 + 1). The band edges sit at the latitudes
where the caps hold exactly 1/100, 16/100 and 50/100 of the area, so every
region has area 4π/100.

``coverage(x)`` is the fraction of regions hit by at least one reading::

    >>> from bayescal.coverage import coverage
    >>> coverage(readings)                    # raw readings: directions about a fitted centre
    >>> coverage(calibrated, center=[0, 0, 0])

Raw readings are turned into directions about a rough centre: a linear
least-squares sphere fit (``|r|² = 2 r·c + k``), or the mid-range of each axis
when there are too few points for a fit (:func:`rough_center`). Unit vectors
(every norm 1 to 1e-6) are used as they are. Pass ``center=`` to choose the
centre yourself, e.g. zeros for calibrated readings.

:func:`bin_counts` says how many readings fell in each region (so a display
can show which are empty), :func:`bin_index` gives the region of each
direction, and :func:`gap_error` is MotionCal's weighted "gaps" percentage
(an empty region counts 1, a region with one reading 0.2, with two 0.01;
MotionCal asks for less than 15 %).
"""

from __future__ import annotations

import numpy as np

N_BINS = 100

# Regions per band, north (+z) to south. A cap holding k of the 100 regions has
# area fraction k/100 = (1 - sin(lat)) / 2, so the band edges are at these sines.
_BANDS = np.array([1, 15, 34, 34, 15, 1])
_EDGES = (0.98, 0.68, 0.0, -0.68, -0.98)
_FIRST = np.concatenate([[0], np.cumsum(_BANDS)[:-1]])  # index of each band's first region

__all__ = ["N_BINS", "coverage", "bin_counts", "bin_index", "directions", "rough_center", "gap_error"]


def coverage(readings_or_directions, center=None) -> float:
    """Fraction (0 to 1) of the 100 equal-area regions of the sphere hit by at least one direction.

    ``readings_or_directions`` is an (n, 3) array: raw readings (directions are
    taken about ``center``, by default a rough centre fitted to the points; see
    :func:`rough_center`) or unit vectors. Rows that are not finite, or that sit
    on the centre, are ignored. An empty array covers 0.
    """
    return float(np.count_nonzero(bin_counts(readings_or_directions, center)) / N_BINS)


def bin_counts(readings_or_directions, center=None) -> np.ndarray:
    """How many directions fall in each of the :data:`N_BINS` regions (an int array of length 100).

    Region 0 is the cap around +z, 99 the cap around -z (MotionCal numbers them
    from the -z end); within a band, regions run east from longitude -180°.
    """
    d = directions(readings_or_directions, center)
    return np.bincount(bin_index(d), minlength=N_BINS)


def bin_index(directions_) -> np.ndarray:
    """The region (0 to 99) of each direction in an (n, 3) array (need not be unit length)."""
    d = np.asarray(directions_, dtype=float).reshape(-1, 3)
    norm = np.linalg.norm(d, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.clip(d[:, 2] / norm, -1.0, 1.0)  # sin(latitude)
    lon = np.arctan2(d[:, 1], d[:, 0]) + np.pi  # 0 .. 2π
    band = np.zeros(len(d), dtype=int)
    for edge in _EDGES:
        band += s < edge  # the equator itself belongs to the north, as in MotionCal
    counts = _BANDS[band]
    k = np.clip(np.floor(lon * counts / (2 * np.pi)).astype(int), 0, counts - 1)
    return _FIRST[band] + k


def directions(readings_or_directions, center=None) -> np.ndarray:
    """Unit directions of the finite rows of an (n, 3) array about ``center`` (see :func:`coverage`)."""
    x = np.asarray(readings_or_directions, dtype=float)
    if x.size == 0:
        return np.empty((0, 3))
    x = x.reshape(-1, 3)
    x = x[np.all(np.isfinite(x), axis=1)]
    if center is None:
        norm = np.linalg.norm(x, axis=1)
        center = np.zeros(3) if np.all(np.abs(norm - 1.0) < 1e-6) else rough_center(x)
    v = x - np.asarray(center, dtype=float).reshape(3)
    norm = np.linalg.norm(v, axis=1)
    keep = norm > 0
    return v[keep] / norm[keep, None]


def rough_center(readings) -> np.ndarray:
    """A quick centre of a cloud of readings: a linear sphere fit, or the per-axis mid-range.

    The sphere fit solves ``|r|² = 2 r·c + k`` by least squares. It needs at least
    10 finite points spread over more than a plane; otherwise (or when the fit
    gives no real sphere) the mid-range ``(max + min) / 2`` of each axis is used.
    A cloud on a small cap still gives a centre on the right side of the cap, which
    the mid-range does not (it puts the centre on the cap itself and overstates
    coverage).
    """
    x = np.asarray(readings, dtype=float).reshape(-1, 3)
    x = x[np.all(np.isfinite(x), axis=1)]
    if len(x) == 0:
        return np.zeros(3)
    mid = 0.5 * (x.max(axis=0) + x.min(axis=0))
    if len(x) < 10:
        return mid
    # centre first (conditioning), then fit |y|² = 2 y·c + k
    y = x - mid
    design = np.column_stack([2 * y, np.ones(len(y))])
    sol, _, rank, sv = np.linalg.lstsq(design, np.einsum("ij,ij->i", y, y), rcond=None)
    if rank < 4 or not np.all(np.isfinite(sol)) or sv[-1] < 1e-9 * sv[0]:
        return mid
    c, k = sol[:3], sol[3]
    if k + c @ c <= 0:  # radius² = k + |c|²
        return mid
    return mid + c


def gap_error(counts) -> float:
    """MotionCal's surface-gap error in percent from :func:`bin_counts` (empty 1, one reading 0.2, two 0.01)."""
    n = np.asarray(counts)
    return float(np.sum(n == 0) * 1.0 + np.sum(n == 1) * 0.2 + np.sum(n == 2) * 0.01) * 100.0 / N_BINS
