"""How much of the sphere of directions a session covers (MotionCal's "gaps" figure).

The sphere is cut into :data:`N_BINS` = 100 regions of equal area, laid out as
in PJRC MotionCal's ``quality.c``: a polar cap of 1 region at each pole, a
temperate band of 15 regions and a tropical band of 34 regions in each
hemisphere (1 + 15 + 34 + 34 + 15 + 1). The band edges sit at the latitudes
where the caps hold exactly 1/100, 16/100 and 50/100 of the area, so every
region has area 4π/100.

``coverage(x)`` is the fraction of regions hit by at least one reading::

    >>> from bayescal.readings.sphere_coverage import coverage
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

Coverage of a session, independent of any calibration
------------------------------------------------------

:func:`coverage` takes directions about one centre, so its figure is only as
good as that centre: through a fit that has run off (or about a rough centre
refitted to all the readings so far) it can read 3 % for a cap that covers a
third of the sphere, and it can go *down* as readings are added.
:func:`session_coverage` (and the hit regions, :func:`session_bins`) is the
figure to report for a raw session. It uses nothing but the raw cloud and

* never decreases as readings are appended, exactly, whatever the batches;
* does not claim a still board or a small patch (no trusted centre, nothing hit).

Definition. Let ``x_1 .. x_n`` be the finite rows in order. At each boundary
``m`` in 16, 32, 64, 128 (those below ``block``) and ``block``, 2·``block``, ...
a sphere is fitted to the first ``m`` rows only (``y = x - x_1``: shifted by the
first row, so nothing depends on later ones), from running sums of the moments
of ``[|y|², y, 1]``. The fit is Pratt's algebraic one, whose residual is the
distance to the sphere: the plain linear fit ``|y|² = 2 y·c + k`` weighs each
residual by the radius, so on a small noisy patch it finds a sphere far too
small and a 10° patch reads as a 60° cap. The centre of prefix ``m`` is
*trusted* when the sphere is real, its residual is small against its radius
``R`` (``sd <= 0.15 R``: a still board is a blob, not a shell), the centre is
determined (its linearised standard error ``<= 0.05 R``: a patch too small or
too flat for its curvature to show above the noise gives none) and the prefix
is not a tiny patch (``sqrt(trace(cov)) >= 0.1 R``). Each reading is then binned with
:func:`bin_index` about two centres: the last trusted one fitted before it
arrived and the first trusted one fitted after it (once there is one). A
region is hit when some (reading, centre) pair lands in it. Everything about a
pair depends only on the rows up to the later of the two, so appending rows
only adds pairs: the hit set only grows. :class:`SessionCoverage` keeps the same
state incrementally (running sums, the hit mask, the rows since the last trusted
centre) for a live display; :func:`session_bins` is that class fed all at once.
(Rows that wait for a trusted centre beyond :data:`PENDING_LIMIT` are thinned, at
boundaries, to every other one: that too depends only on the prefix.)

Pass ``center=`` (zeros for calibrated readings or unit vectors) to bin every
row about a fixed centre instead; that is monotone too.
"""

from __future__ import annotations

import numpy as np

from bayescal.linalg import column_means, lstsq_many, row_squares

N_BINS = 100

# Regions per band, north (+z) to south. A cap holding k of the 100 regions has
# area fraction k/100 = (1 - sin(lat)) / 2, so the band edges are at these sines.
_BANDS = np.array([1, 15, 34, 34, 15, 1])
_EDGES = (0.98, 0.68, 0.0, -0.68, -0.98)
_FIRST = np.concatenate([[0], np.cumsum(_BANDS)[:-1]])  # index of each band's first region

__all__ = ["N_BINS", "coverage", "bin_counts", "bin_index", "directions", "rough_center", "gap_error",
           "session_coverage", "session_bins", "SessionCoverage"]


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


BIN_CHUNK = 16384  # directions binned at a time: the temporaries of a piece stay in the cache (10⁵: 0.8× the time)


def bin_index(directions_) -> np.ndarray:
    """The region (0 to 99) of each direction in an (n, 3) array (need not be unit length)."""
    d = np.asarray(directions_, dtype=float).reshape(-1, 3)
    if len(d) > BIN_CHUNK:
        return np.concatenate([_bin_index(d[lo:lo + BIN_CHUNK]) for lo in range(0, len(d), BIN_CHUNK)])
    return _bin_index(d)


def _bin_index(d) -> np.ndarray:
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    norm = np.sqrt(x * x + y * y + z * z)  # np.linalg.norm's sum, in its order: the same bits, without its copy
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.clip(z / norm, -1.0, 1.0)  # sin(latitude)
    lon = np.arctan2(y, x) + np.pi  # 0 .. 2π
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


# -- coverage of a session, independent of the calibration --------------------------------------------

#: Trust tests for the centre fitted to a prefix (see the module docstring).
SE_MAX = 0.05       # standard error of the centre / radius
RESIDUAL_MAX = 0.15  # sd of the geometric residual / radius
SPREAD_MIN = 0.1    # sqrt(trace(cov(prefix))) / radius
#: Rows kept waiting for the next trusted centre; beyond this they are thinned (every other one kept).
PENDING_LIMIT = 1 << 16
_FIRST_BOUNDARIES = (16, 32, 64, 128)


def session_coverage(readings, block: int = 256, center=None) -> float:
    """Fraction (0 to 1) of the 100 regions a session of raw readings covers, without any calibration.

    The regions hit by :func:`session_bins`; it never decreases as rows are appended to
    ``readings`` (see the module docstring for the definition).
    """
    return float(np.count_nonzero(session_bins(readings, block, center)) / N_BINS)


def session_bins(readings, block: int = 256, center=None) -> np.ndarray:
    """Which of the 100 regions a session hits (a bool array), about the raw cloud's own trusted centres.

    ``readings`` is an (n, 3) array in time order (rows that are not finite are
    skipped). ``block`` is the spacing of the prefixes whose sphere fit gives a
    centre; ``center`` bins every row about that fixed point instead.
    """
    if center is not None:
        return SessionCoverage(block, center).add(readings).hit.copy()
    return session_bins_many([readings], block)[0]  # SessionCoverage fed all at once, computed as for many


class SessionCoverage:
    """:func:`session_bins` kept up to date as readings arrive: ``add(rows)``, then ``hit`` or ``coverage()``.

    The result after adding the rows in any batches is the same as
    ``session_bins`` of all of them; it never decreases. Memory is the rows since
    the last trusted centre (thinned beyond :data:`PENDING_LIMIT`) and those of
    the current block.
    """

    def __init__(self, block: int = 256, center=None):
        self.block = _checked_block(block)
        self.center = None if center is None else np.asarray(center, dtype=float).reshape(3)
        self.n = 0  # finite rows seen
        self.hit = np.zeros(N_BINS, dtype=bool)
        self.centres = []  # (boundary, centre) of each trusted prefix, in raw units
        self._origin = None
        self._sums = np.zeros((5, 5))  # Σ w wᵀ, w = [|y|², y, 1], over the closed segments
        self._segment = []  # rows (y) since the last boundary
        self._pending = []  # rows (y) since the last trusted boundary
        self._pending_n = 0
        self._centre = None  # last trusted centre, in y
        self._queue = []  # directions to bin, binned together at the end of each add (one pass)

    def coverage(self) -> float:
        return float(np.count_nonzero(self.hit) / N_BINS)

    def add(self, readings):
        x = np.asarray(readings, dtype=float)
        if x.size == 0:
            return self
        x = x.reshape(-1, 3)
        x = x[np.all(np.isfinite(x), axis=1)]
        if not len(x):
            return self
        if self.center is not None:
            self._mark(x - self.center)
            self.n += len(x)
            self._flush()
            return self
        if self._origin is None:
            self._origin = x[0].copy()
        y = x - self._origin
        start = 0
        while start < len(y):
            nb = self._next_boundary()
            seg = y[start:start + nb - self.n]
            start += len(seg)
            if self._centre is not None:
                self._mark(seg - self._centre)
            self._segment.append(seg)
            self._pending.append(seg)
            self._pending_n += len(seg)
            self.n += len(seg)
            if self.n == nb:
                self._close_segment()
        self._flush()
        return self

    def _next_boundary(self) -> int:
        for b in _FIRST_BOUNDARIES:
            if self.n < b < self.block:
                return b
        return (self.n // self.block + 1) * self.block

    def _mark(self, v):
        if len(v):
            self._queue.append(v)

    def _flush(self):
        if not self._queue:
            return
        v = np.concatenate(self._queue)
        self._queue = []
        v = v[np.einsum("ij,ij->i", v, v) > 0]
        if len(v):
            self.hit[bin_index(v)] = True

    def _close_segment(self):
        seg = np.concatenate(self._segment)  # the same array however the rows arrived
        self._segment = []
        self._sums = self._sums + segment_moments(seg[None])[0]
        c = _trusted_centre(self._sums, self.n)
        if c is not None:
            self._centre = c
            self.centres.append((self.n, c + self._origin))
            self._mark(np.concatenate(self._pending) - c)
            self._pending, self._pending_n = [], 0
        elif self._pending_n > PENDING_LIMIT:
            p = np.concatenate(self._pending)[::2]
            self._pending, self._pending_n = [p], len(p)


def _trusted_centre(sums, m):
    """The centre (in the shifted frame) of the sphere fitted to ``m`` rows with moments ``sums``, or None:
    :func:`trusted_centres` of one prefix."""
    c, ok = trusted_centres(np.asarray(sums, dtype=float)[None], np.array([m]))
    return c[0] if ok[0] else None


def segment_moments(segments) -> np.ndarray:
    """``Σ w wᵀ`` (b, 5, 5) with ``w = [|y|², y, 1]`` over each of ``b`` stacked segments (b, L, 3) of rows.

    The live and the batched coverage both go through this one batched product, so a session's sums are
    the same bits whether it was computed alone or among others."""
    y = np.ascontiguousarray(segments, dtype=float)
    w = np.concatenate([np.einsum("bij,bij->bi", y, y)[..., None], y, np.ones(y.shape[:2] + (1,))], axis=-1)
    return np.swapaxes(w, 1, 2) @ w


def trusted_centres(sums, m) -> tuple[np.ndarray, np.ndarray]:
    """``(centres (b, 3), trusted (b,))`` of the spheres fitted to prefixes of ``m`` rows (b,) with moments
    ``sums`` (b, 5, 5), in the shifted frame; a centre that is not trusted is NaN.

    ``sums`` is ``Σ w wᵀ`` with ``w = [|y|², y, 1]``. The fit is Pratt's: the algebraic sphere
    ``a |y|² + b·y + d = 0`` minimising ``Σ (a |y|² + b·y + d)²`` subject to ``|b|² - 4ad = 1``,
    whose residual is the geometric distance to first order. (The plain linear fit
    ``|y|² = 2 y·c + k`` weighs each residual by the radius, so on a small noisy patch
    it picks a sphere far too small and the patch would look like a large cap.) The tests of the
    module docstring decide trust, for every prefix at once.
    """
    sums = np.asarray(sums, dtype=float).reshape(-1, 5, 5)
    m = np.broadcast_to(np.asarray(m, dtype=float), (len(sums),))
    out = np.full((len(sums), 3), np.nan)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        s0 = np.sqrt(sums[:, 0, 4] / m)  # rms |y|: a scale from the prefix itself
        ok = (m >= 10) & np.all(np.isfinite(sums), axis=(1, 2)) & (s0 > 0)
        if not np.any(ok):
            return out, ok
        scale = np.stack([s0 ** -2, 1 / s0, 1 / s0, 1 / s0, np.ones_like(s0)], axis=1)
        mom = sums * scale[:, :, None] * scale[:, None, :]  # the moments of y / s0
        mom = np.where(ok[:, None, None], mom, np.eye(5))  # a harmless matrix where the prefix is refused
        ninv = np.zeros((5, 5))  # the inverse of Pratt's constraint matrix
        ninv[1:4, 1:4] = np.eye(3)
        ninv[0, 4] = ninv[4, 0] = -0.5
        prod = ninv @ mom
        fin = np.all(np.isfinite(prod), axis=(1, 2))
        ok &= fin
        ev, vec = np.linalg.eig(np.where(fin[:, None, None], prod, np.eye(5)))
        ok &= np.all(np.isfinite(ev), axis=1)
        vec = np.real(vec)
        norm = np.sum(vec[:, 1:4] ** 2, axis=1) - 4 * vec[:, 0] * vec[:, 4]  # vᵀ N v: Pratt's constraint
        good = norm > 0
        ok &= np.any(good, axis=1)
        # vᵀ M v / vᵀ N v: the sum of squared (geometric) residuals
        cost = np.where(good, np.einsum("bij,bik,bkj->bj", vec, mom, vec) / np.where(good, norm, 1.0), np.inf)
        j = np.argmin(cost, axis=1)
        rows = np.arange(len(sums))
        vj, nj = vec[rows, :, j], np.sqrt(np.where(ok, norm[rows, j], 1.0))
        a, b = vj[:, 0] / nj, vj[:, 1:4] / nj[:, None]
        ok &= ~(np.abs(a) < 1e-9)  # a plane, or a sphere a billion times the cloud
        a = np.where(ok, a, 1.0)
        c = -b / (2 * a[:, None])
        rho = 1 / (2 * np.abs(a))  # ρ² = (|b|² - 4ad) / 4a² = 1 / 4a²
        sigma2 = np.maximum(cost[rows, j], 0.0) / (m - 4)  # geometric residual variance (units of s0)
        ok &= ~(np.sqrt(sigma2) > RESIDUAL_MAX * rho)
        # the centre's covariance, linearised: the residual |y - c| - ρ has gradient ≈ -[(y - c)/ρ, 1]
        sy, syy = mom[:, 1:4, 4], mom[:, 1:4, 1:4]
        h = np.empty((len(sums), 4, 4))
        h[:, :3, :3] = (syy - c[:, :, None] * sy[:, None, :] - sy[:, :, None] * c[:, None, :]
                        + m[:, None, None] * c[:, :, None] * c[:, None, :]) / (rho ** 2)[:, None, None]
        h[:, :3, 3] = h[:, 3, :3] = (sy - m[:, None] * c) / rho[:, None]
        h[:, 3, 3] = m
        ok &= np.all(np.isfinite(h), axis=(1, 2))
        cov = np.full_like(h, np.nan)
        live = np.flatnonzero(ok)
        try:
            cov[live] = sigma2[live, None, None] * np.linalg.inv(h[live])
        except np.linalg.LinAlgError:  # a singular one refuses that prefix alone
            for k in live:
                try:
                    cov[k] = sigma2[k] * np.linalg.inv(h[k])
                except np.linalg.LinAlgError:
                    ok[k] = False
        se = np.sqrt(np.maximum(np.trace(cov[:, :3, :3], axis1=1, axis2=2), 0.0))
        ok &= np.isfinite(se) & ~(se > SE_MAX * rho)
        mean = sy / m[:, None]
        spread = np.trace(syy, axis1=1, axis2=2) / m - np.einsum("bi,bi->b", mean, mean)
        ok &= ~(spread < (SPREAD_MIN * rho) ** 2)
    out[ok] = c[ok] * s0[ok, None]
    return out, ok


MANY_CHUNK = 256  # sessions binned together by session_bins_many (memory, and work for each thread)
PAIR_ROWS = 16384  # (row, centre) pairs binned at a time by _bins_of_equal_length, at least one segment's


def session_bins_many(sessions, block: int = 256, threads: int = 1) -> np.ndarray:
    """:func:`session_bins` of each of many sessions: a bool array (sessions, 100), each row equal to
    ``session_bins(session, block)``. Sessions of one length are computed together: their prefix
    sums (:func:`segment_moments`), trust tests (:func:`trusted_centres`) and binning are each one
    numpy call for all of them, instead of a Python loop of small calls per session; chunks of
    :data:`MANY_CHUNK` sessions run on ``threads`` threads (the fleet's :data:`bayescal.fleet.tray.THREADS`)."""
    block = _checked_block(block)
    xs = []
    for s in sessions:
        x = np.asarray(s, dtype=float).reshape(-1, 3)
        if not np.isfinite(x.sum()):  # a NaN or an infinity makes the sum not finite: only then drop rows (a copy)
            x = x[np.all(np.isfinite(x), axis=1)]
        xs.append(x)
    hit = np.zeros((len(xs), N_BINS), dtype=bool)
    groups: dict = {}
    for k, x in enumerate(xs):
        groups.setdefault(len(x), []).append(k)
    chunks = [idx[lo:lo + MANY_CHUNK] for n, idx in groups.items() if n for lo in range(0, len(idx), MANY_CHUNK)]

    def bins(idx):
        return _bins_of_equal_length(np.stack([xs[k] for k in idx]), block)

    if len(chunks) > 1 and threads > 1:  # numpy lets go of the GIL: 1000 sessions × 500 rows 0.16 s on 1, 0.09 s on 2
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(threads) as ex:
            results = list(ex.map(bins, chunks))
    else:
        results = [bins(idx) for idx in chunks]
    for idx, h in zip(chunks, results):
        hit[idx] = h
    return hit


def _checked_block(block) -> int:
    block = int(block)
    if block < 16:
        raise ValueError(f"block must be at least 16 (got {block})")
    return block


def _boundaries(n: int, block: int) -> list:
    """The prefix lengths at which a sphere is fitted, up to ``n`` (see the module docstring)."""
    out = [b for b in _FIRST_BOUNDARIES if b < block and b <= n]
    return out + list(range(block, n + 1, block))


def _bins_of_equal_length(x, block: int) -> np.ndarray:
    """The hit regions (S, 100) of S sessions of n finite rows each (x: S, n, 3); see :func:`session_bins_many`.

    Every prefix of every session at once: the segments' moments in one product per segment length,
    their running sums by ``cumsum`` (the same additions, in the same order, as the live class makes),
    one trust test for all prefixes, and one binning of every (row, centre) pair."""
    n_s, n = x.shape[:2]
    y = x - x[:, :1]
    bounds = _boundaries(n, block)
    k_n = len(bounds)
    if not k_n:  # under 16 rows: no sphere fitted, nothing hit
        return np.zeros((n_s, N_BINS), dtype=bool)
    starts = [0] + bounds[:-1]
    moments = np.empty((n_s, k_n, 5, 5))
    first = [k for k, (lo, hi) in enumerate(zip(starts, bounds)) if hi - lo != block]
    for k in first:  # the short segments of the first boundaries (16, 32, 64, 128)
        moments[:, k] = segment_moments(y[:, starts[k]:bounds[k]])
    full = [k for k in range(k_n) if k not in first]
    if full:  # the segments of ``block`` rows, all of them in one product
        lo = starts[full[0]]
        segs = y[:, lo:lo + len(full) * block].reshape(n_s * len(full), block, 3)
        moments[:, full] = segment_moments(segs).reshape(n_s, len(full), 5, 5)
    sums = np.cumsum(moments, axis=1)
    m = np.broadcast_to(np.asarray(bounds, dtype=float), (n_s, k_n))
    centres, trusted = trusted_centres(sums.reshape(-1, 5, 5), m.reshape(-1))
    centres, trusted = centres.reshape(n_s, k_n, 3), trusted.reshape(n_s, k_n)
    # each segment's centres (segment k_n: the one still open): the last trusted prefix closed before it
    # and the first trusted one at or after its end (see the module docstring); k_n (or -1) for none
    ks = np.arange(k_n + 1)
    col = np.arange(k_n)
    before = np.where(trusted[:, None, :] & (col[None, None, :] < ks[None, :, None]), col, -1).max(axis=2)
    after = np.where(trusted[:, None, :] & (col[None, None, :] >= ks[None, :, None]), col, k_n).min(axis=2)
    last = np.where(before[:, :k_n] >= 0, np.asarray(bounds)[np.maximum(before[:, :k_n], 0)], 0)
    if np.any(~trusted & (np.asarray(bounds)[None, :] - last > PENDING_LIMIT)):
        # more rows than PENDING_LIMIT waiting for a centre: the live class thins them, so it decides
        return np.stack([SessionCoverage(block).add(s).hit for s in x])
    padded = np.concatenate([centres, np.full((n_s, 1, 3), np.nan)], axis=1)  # index k_n (and -1): NaN, none
    rows = np.arange(n_s)
    spans = list(zip(starts + [bounds[-1]], bounds + [n]))
    hit = np.zeros((n_s, N_BINS), dtype=bool)

    def mark(v):  # v (S, m, 3): rows about their centres; True once every session has every region (nothing to add)
        keep = np.einsum("sij,sij->si", v, v) > 0  # False for NaN (no centre) and for a row on its centre
        if keep.all():  # the common case: no copy of the kept rows
            hit[rows[:, None], bin_index(v).reshape(keep.shape)] = True
        else:
            sid = np.broadcast_to(rows[:, None], keep.shape)[keep]
            hit[sid, bin_index(v[keep])] = True
        return hit.all()

    # each segment's rows about its centres (NaN rows: none), where some session has one, a piece at a time: the hit
    # set is a union, so once every region is hit the rest cannot change it (a fully covered 10⁵-row session: hit
    # in its first piece)
    step = max(1, PAIR_ROWS // max(n_s * block, 1))  # segments of ``block`` rows a piece
    for j in (before, after):
        used = np.any((j >= 0) & (j < k_n), axis=0)
        c = padded[rows[:, None], j]  # (S, k_n + 1, 3)
        for k in first + [k_n]:  # the short segments and the one still open, one by one
            lo, hi = spans[k]
            if hi > lo and used[k] and mark(y[:, lo:hi] - c[:, k, None, :]):
                return hit
        ks = np.asarray([k for k in full if used[k]], dtype=int)  # the segments of ``block`` rows, ``step`` at a time
        if len(ks):
            segs = y[:, starts[full[0]]:starts[full[0]] + len(full) * block].reshape(n_s, len(full), block, 3)
            for a in range(0, len(ks), step):
                part = ks[a:a + step]
                if mark((segs[:, part - full[0]] - c[:, part, None, :]).reshape(n_s, -1, 3)):
                    return hit
    return hit


def sphere_fit(readings) -> tuple[np.ndarray, float]:
    """Best sphere by linear least squares on ``|r|² = 2 r·c + (R² − |c|²)``: returns ``(centre, radius)``
    (one session of :func:`sphere_fit_many`). Readings that determine no unique sphere (all on a plane)
    get the least-norm solution, as ``np.linalg.lstsq`` gives; raises ``numpy.linalg.LinAlgError`` when the
    solution is not finite (no readings, or non-finite ones)."""
    (centre, radius), = sphere_fit_many([readings])
    if centre is None:
        raise np.linalg.LinAlgError("the sphere fit has no finite solution (no readings, or non-finite ones)")
    return centre, radius


def sphere_fit_many(readings) -> list:
    """:func:`sphere_fit` of each session (a list of n×3 arrays), sessions of one length solved as one
    batch (:func:`bayescal.linalg.lstsq_many`; a session's numbers are the same in any batch):
    ``[(centre, radius)]``, ``(None, nan)`` where the solution is not finite."""
    rs = [np.asarray(r, dtype=float) for r in readings]
    out = [None] * len(rs)
    groups: dict = {}
    for k, r in enumerate(rs):
        groups.setdefault(r.shape, []).append(k)
    for shape, idx in groups.items():
        if not shape[0]:  # no readings
            for k in idx:
                out[k] = (None, float("nan"))
            continue
        stack = np.stack([rs[k] for k in idx])
        mu = column_means(stack)  # each session's mean, the same bits as its own .mean(axis=0)
        x = stack - mu[:, None, :]
        design = np.concatenate([2 * x, np.ones(x.shape[:2] + (1,))], axis=2)
        sol = lstsq_many(design, row_squares(x))
        finite = np.isfinite(sol).all(axis=1)
        centres = mu + sol[:, :3]
        for pos, k in enumerate(idx):
            c = sol[pos, :3]  # c @ c one session at a time: a batched sum of squares can round its last bit otherwise
            radius = float(np.sqrt(max(sol[pos, 3] + c @ c, 0.0))) if finite[pos] else float("nan")
            out[k] = (centres[pos] if finite[pos] else None, radius)
    return out
