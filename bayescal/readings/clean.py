"""Cleaning before the fit: the rows a calibration must not see, dropped and counted.

:func:`clean` is the first step of :func:`bayescal.fit`:

- a NaN, infinite or absurdly large value (beyond ±1e12) is an error naming the row;
- a reading with a component at a 16-bit ADC rail (+32767, −32767 or −32768
  counts: :data:`INT16_RAILS`) is saturated: the true value lies beyond the
  range, so the row is dropped and counted (``quality["saturated_rows"]``);
- more than ``max_rows`` rows (:data:`FIT_MAX_ROWS`) are thinned evenly to every
  k-th row (``quality["thinned"]``): the fit's cost grows with the rows and its
  accuracy stops improving long before;
- rows that repeat an earlier row exactly are counted
  (``quality["duplicate_rows"]``), and fewer than 10 distinct rows is an error.

Saturation is checked here rather than in the reader because ``apply`` must still
transform every row, and because ``bayescal.fit(array)`` deserves the same
protection as the command line. The reader says what the rails are in its units
(:meth:`bayescal.readings.formats.Readings.rails`).
"""

from __future__ import annotations

import math

import numpy as np

from bayescal.errors import CannotCalibrate, InputError
from bayescal.vocabulary import INT16_RAILS, MAX_ABS, MIN_ROWS

FIT_MAX_ROWS = 200_000
DUPLICATE_WARN = 0.10  # warn when more than this share of the rows repeat an earlier row


def clean(readings, source=None, lines=None, rails=INT16_RAILS, max_rows: int | None = FIT_MAX_ROWS):
    """``(rows to fit, info)``: see the module docstring. ``lines`` (the file line of each row) makes
    errors name the line; ``rails=None`` or ``()`` keeps rows at the rails; ``max_rows=None`` never thins."""

    r = np.asarray(readings, dtype=float)
    if r.ndim != 2 or r.shape[1] != 3:
        raise InputError(f"expected readings of shape (n, 3), got {r.shape}", path=source,
                         hint="pass one sensor's x, y, z readings, one row each")
    lines = None if lines is None or len(lines) != len(r) else np.asarray(lines)
    n_read = len(r)
    _check_values(r, source, lines)
    info: dict = {}
    if rails and n_read:
        at_rail = saturated(r, rails)
        count = int(at_rail.sum())
        if count:
            info["saturated_rows"] = count
            if lines is not None:
                info["saturated_first_line"] = int(lines[np.argmax(at_rail)])
            r = r[~at_rail]
            lines = None if lines is None else lines[~at_rail]
    if max_rows and len(r) > max_rows:
        every = math.ceil(len(r) / max_rows)
        info["thinned"] = {"rows": int(len(r)), "every": int(every)}
        r = r[::every]
        lines = None if lines is None else lines[::every]
    r = np.ascontiguousarray(r)
    dropped = f" ({info['saturated_rows']} at the ADC rails were dropped)" if "saturated_rows" in info else ""
    if len(r) < MIN_ROWS:
        raise InputError(f"only {len(r)} usable readings{dropped}; at least {MIN_ROWS} are needed", path=source,
                         hint="record more samples while turning the sensor"
                              + (", within the sensor's range" if dropped else ""))
    distinct = distinct_rows(r)
    info["duplicate_rows"] = int(len(r) - distinct)
    if distinct == 1:
        check_readings(r, source)  # "the sensor is stuck"
    if distinct < MIN_ROWS:
        raise CannotCalibrate(f"only {distinct} distinct readings among {len(r)} rows{dropped}; at least {MIN_ROWS} are needed",
                         path=source, hint="the rows repeat: record a live session while turning the sensor")
    check_readings(r, source)
    return r, info


def clean_many(sessions, max_rows: int | None = FIT_MAX_ROWS) -> list:
    """:func:`clean` of each ``(readings, source, lines, rails)`` in ``sessions``: a list, in order, of
    ``(rows to fit, info)`` or of the error :func:`clean` raised for that session.

    Sessions of one length and one set of rails that need none of clean's repairs or errors (every value finite
    and in range, none at a rail, no thinning, no row repeated, neither stuck nor on a line or a plane) pass as
    one stack: the same tests, in one numpy call each for all of them (a tray of 1000 sessions × 500 rows:
    0.05 s against 0.18 s one by one). Every other session goes through :func:`clean` itself, so its rows,
    notes and error are exactly clean's.
    """
    out: list = [None] * len(sessions)
    arrays, groups = {}, {}
    for i, (readings, _, _, rails) in enumerate(sessions):
        try:
            r = np.asarray(readings, dtype=float)
        except (TypeError, ValueError):
            continue  # clean says what is wrong with it, below
        if r.ndim == 2 and r.shape[1] == 3 and MIN_ROWS <= len(r) and not (max_rows and len(r) > max_rows):
            arrays[i] = r
            groups.setdefault((len(r), tuple(INT16_RAILS if rails is None else rails or ())), []).append(i)
    for (n, rails), idx in groups.items():
        if len(idx) > 1:
            for i in _pass_as_stack(np.stack([arrays[i] for i in idx]), n, rails, idx):
                out[i] = (np.ascontiguousarray(arrays[i]), {"duplicate_rows": 0})
    for i, (readings, source, lines, rails) in enumerate(sessions):
        if out[i] is None:
            try:
                out[i] = clean(readings, source=source, lines=lines,
                               **({} if rails is None else {"rails": rails}), max_rows=max_rows)
            except Exception as e:  # noqa: BLE001 - the session's error, for its caller (a tray: its row)
                out[i] = _without_frames(e)
    return out


def _without_frames(e: BaseException) -> BaseException:
    """``e`` with no traceback, nor any exception it chains to: kept in a list, a traceback holds every frame up the
    stack (a tray's prepared sessions among their locals) in a cycle that only the garbage collector frees."""
    todo, seen = [e], set()
    while todo:
        x = todo.pop()
        if x is not None and id(x) not in seen:
            seen.add(id(x))
            x.__traceback__ = None
            todo += [x.__cause__, x.__context__]
    return e


def _pass_as_stack(stack, n: int, rails: tuple, idx: list) -> list:
    """The indices in ``idx`` of the sessions of ``stack`` (k, n, 3) that :func:`clean` would return unchanged
    with no repeated row: its tests, each in one call for the whole stack."""
    ok = np.isfinite(stack).all(axis=(1, 2))
    big = np.where(ok, np.maximum(stack.max(axis=(1, 2)), -stack.min(axis=(1, 2))), np.inf)  # max |r|
    ok &= big <= MAX_ABS  # _check_values
    for v in rails:  # saturated
        ok &= ~np.any(stack == v, axis=(1, 2))
    h = row_hash((stack + 0.0).view(np.uint64))  # distinct_rows; + 0.0 turns −0.0 into 0.0
    h.sort(axis=1)
    ok &= ~np.any(h[:, 1:] == h[:, :-1], axis=1)  # a tie (a repeated row, or a collision): clean counts it
    ok[ok] = _clearly_spread(stack[ok], big[ok])
    return [i for i, passed in zip(idx, ok) if passed]


def _clearly_spread(stack, big) -> np.ndarray:
    """Whether each session of ``stack`` (k, n, 3 finite) passes :func:`check_readings`' tests on its singular
    values with room to spare: ``σ² = eig(ΣuuᵀI/n − ū ūᵀ)`` (``u = [r, 1]``, one product for all, three times faster
    than a batched SVD), each eigenvalue taken at the worst end of a bound on its rounding (n·10⁻¹⁴ of the
    second moment, a hundred times the product's); a session near a threshold is False and goes to :func:`clean`,
    whose SVD decides it exactly."""
    n = stack.shape[1]
    u = np.concatenate([stack, np.ones(stack.shape[:2] + (1,))], axis=2)
    m = np.swapaxes(u, 1, 2) @ u / n  # the moments: [[Σrrᵀ, Σr], [Σrᵀ, n]] / n
    mean = m[:, :3, 3]
    w = np.linalg.eigvalsh(m[:, :3, :3] - mean[:, :, None] * mean[:, None, :])  # ascending
    err = n * 1e-14 * np.trace(m[:, :3, :3], axis1=1, axis2=2)
    lo, top = w - err[:, None], w[:, 2] + err
    span = np.maximum(big, 1e-300)
    return (lo[:, 2] > (1e-9 * span) ** 2 * (1 + 1e-6)) & (lo[:, 1] >= 0.05 ** 2 * top * (1 + 1e-6)) & (
        lo[:, 0] >= 0.05 ** 2 * top * (1 + 1e-6))


def distinct_rows(r: np.ndarray) -> int:
    """How many different rows ``r`` (n, 3 finite floats) holds, as ``len(np.unique(r, axis=0))``
    counts them (−0.0 equals 0.0): one 64-bit hash of each row's bit patterns (:func:`row_hash`), one
    sort of the hashes, and the rows compared where two hashes tie (a repeated row, or a collision). Should
    two different rows share a hash, the rows are sorted lexicographically instead: the count is exact
    either way. About 8× faster than the lexicographic sort at 10⁵ rows, which is 10× faster than
    ``np.unique``."""
    if len(r) == 0:
        return 0
    bits = np.ascontiguousarray(np.asarray(r, dtype=float) + 0.0).view(np.uint64)  # + 0.0 turns −0.0 into 0.0
    h = row_hash(bits)
    order = np.argsort(h)
    hs = h[order]
    ties = np.flatnonzero(hs[1:] == hs[:-1])
    if len(ties) and np.any(bits[order[ties]] != bits[order[ties + 1]]):
        return _distinct_sorted(bits)  # two different rows with one hash
    return len(r) - len(ties)


def row_hash(bits: np.ndarray) -> np.ndarray:
    """A 64-bit hash of each row of ``bits`` (…, n, k uint64): MurmurHash3's finaliser chained over the columns."""
    with np.errstate(over="ignore"):
        h = _fmix64(bits[..., 0])
        for j in range(1, bits.shape[-1]):
            h = _fmix64(h ^ bits[..., j])
    return h


def _fmix64(h):
    h = h ^ (h >> np.uint64(33))
    h = h * np.uint64(0xFF51AFD7ED558CCD)
    h = h ^ (h >> np.uint64(33))
    h = h * np.uint64(0xC4CEB9FE1A85EC53)
    return h ^ (h >> np.uint64(33))


def _distinct_sorted(bits) -> int:
    """The distinct rows of ``bits`` by a lexicographic sort (exact whatever the hashes)."""
    s = bits[np.lexsort(bits.T[::-1])]
    return 1 + int(np.count_nonzero(np.any(s[1:] != s[:-1], axis=1)))


def saturated(readings, rails=INT16_RAILS) -> np.ndarray:
    """A bool mask of the rows with a component at one of the ADC ``rails`` (none when ``rails`` is empty):
    the rows :func:`clean` drops. For callers that must drop the same rows from paired data first
    (:func:`bayescal.pair.joint.fit_pair` averages static poses before the fit sees them)."""
    r = np.asarray(readings, dtype=float)
    at_rail = np.zeros(len(r), dtype=bool)
    if not r.size:
        return at_rail
    lo, hi = float(r.min()), float(r.max())  # a rail outside the readings' range cannot be hit: no pass for it
    every = not (np.isfinite(lo) and np.isfinite(hi))  # NaN rows: the range says nothing, test every rail
    for v in rails or ():
        if every or lo <= v <= hi:
            at_rail |= np.any(r == v, axis=1)
    return at_rail


def _check_values(r: np.ndarray, source, lines) -> None:
    finite = np.isfinite(r).all(axis=1)
    if not finite.all():
        i = int(np.argmin(finite))
        raise InputError(f"reading {i} is NaN or infinite", path=source, line=None if lines is None else int(lines[i]),
                         hint="drop non-finite rows first")
    if len(r) and max(float(r.max()), -float(r.min())) > MAX_ABS:
        i = int(np.argmax(np.abs(r).max(axis=1) > MAX_ABS))
        raise InputError(f"reading {i} holds {r[i][np.argmax(np.abs(r[i]))]:.3g}, beyond any sensor's range "
                         f"(|value| > {MAX_ABS:.0e})", path=source, line=None if lines is None else int(lines[i]),
                         hint="check the columns and the units")


def notes(quality: dict, n: int | None = None, warnings_only: bool = False) -> list[str]:
    """One sentence per cleaning step that changed the data, for the report; ``warnings_only`` leaves out
    the thinning (information, not a problem) for the CLI's warnings."""
    out = []
    if quality.get("saturated_rows"):
        first = quality.get("saturated_first_line")
        out.append(f"{quality['saturated_rows']} readings at the ADC rails (+32767/-32768) dropped"
                   + (f", the first at line {first}" if first else "")
                   + ": keep the sensor within its range (choose a wider range or move more gently)")
    if quality.get("thinned") and not warnings_only:
        t = quality["thinned"]
        out.append(f"{t['rows']:,} readings thinned to every {t['every']}th for the fit")
    dup = quality.get("duplicate_rows", 0)
    if dup and n and dup > DUPLICATE_WARN * n:
        out.append(f"{dup} of {n} readings repeat an earlier reading exactly: if the logger wrote samples twice, "
                   "drop the repeats (the standard errors assume independent readings)")
    return out


def check_readings(readings, source=None) -> np.ndarray:
    """An (n, 3) float array of usable readings, or an :class:`InputError` saying what is wrong. The line, plane
    and stuck tests are on the centred readings' singular values; readings clear of all three by the moments'
    eigenvalues and their rounding bound (:func:`_clearly_spread`) pass without the SVD, which decides the rest."""
    r = np.asarray(readings, dtype=float)
    if r.ndim != 2 or r.shape[1] != 3:
        raise InputError(f"expected readings of shape (n, 3), got {r.shape}", path=source)
    if not np.all(np.isfinite(r)):
        bad = int(np.argmax(~np.all(np.isfinite(r), axis=1)))
        raise InputError(f"reading {bad} is NaN or infinite", path=source, hint="drop non-finite rows first")
    if len(r) < MIN_ROWS:
        raise InputError(f"only {len(r)} usable readings; at least {MIN_ROWS} are needed", path=source,
                         hint="record more samples while turning the sensor")
    big = max(float(r.max()), -float(r.min()))  # max |r|
    if _clearly_spread(r[None], np.array([big]))[0]:  # clear of every threshold below (1 ms against the SVD's 6 at 10⁵)
        return r
    centred = r - r.mean(axis=0)
    sv = np.linalg.svd(centred / np.sqrt(len(r)), compute_uv=False)
    span = max(big, 1e-300)
    if sv[0] <= 1e-9 * span:
        raise CannotCalibrate("all readings are identical: the sensor is stuck or not being read", path=source,
                         hint="check the wiring and that the sketch prints live values")
    if sv[1] < 0.05 * sv[0]:
        raise InputError("the readings lie on a line", path=source,
                         hint="turn the sensor through many orientations, not along one axis")
    if sv[2] < 0.05 * sv[0]:
        raise InputError("the readings lie on a plane: rotate the sensor about a second axis", path=source,
                         hint="a rotation about one axis only cannot calibrate three axes")
    return r
