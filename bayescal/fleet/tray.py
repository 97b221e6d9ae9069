"""Fleet calibration: one session per board, many boards at once, one row per board.

:func:`fit_many` gives every session the calibration :func:`bayescal.fit` gives it
(the same cleaning, starts, choice of start, Laplace errors and verdicts; tested
to 1e-8 relative), with the numerical work batched over sensors by ``jax.vmap``::

    >>> from bayescal.fleet.tray import fit_many, table
    >>> rows = fit_many(["tray/b001.csv", "tray/b002.csv"], sensor="accel", limits="limits.toml")
    >>> rows[0].passed, rows[0].failures, rows[0].calibration.offset
    >>> table(rows)                                  # one flat dict per board (see COLUMNS)

How the batch runs
------------------
1. Each session is read (a path) or taken as it is (an array), then cleaned and
   checked by :func:`bayescal.readings.clean.clean`, normalised (:class:`bayescal.fitting.nlls.Normaliser`)
   and given fit's starts (``ols.closed_form_starts_many`` and ``sphere_coverage.sphere_fit_many``: the
   sessions of one gauge and length as one batch of least squares, sharing the normaliser's mean and spread
   and one sphere fit; one session is a batch of one, so each start is fit's to the bit). As in fit, each session is solved from its
   start of least radial cost, and from its other starts only when that solve does not converge
   (``nlls.solve_starts``): each solve is one (session, start) pair, the first starts of all sessions one
   pass, the others a second. A session that cannot be read, cleaned or fitted becomes a row with its error.
2. Solves are grouped by gauge and by length. Each session is padded to the next
   power of two (at least :data:`MIN_ROWS_PADDED` rows) with copies of its first
   row whose mask is 0 (a masked residual is exactly 0, so padding changes the
   array shape and nothing else), and each batch to a power of four, or to
   ``batch_size`` (copies of its first solve, discarded): every shape compiles
   once, and JAX keeps the compiled code for the next batch of the same shape.
3. The least squares: :mod:`bayescal.fleet.batch_lm`, optimistix's Levenberg–Marquardt
   written out for one sensor and ``jax.vmap``'ed over the batch (under ``vmap``
   optimistix's own damped solve costs 60–80 µs per sensor and step; written out,
   15–20 µs), the batches on :data:`THREADS` threads. A slow sensor must not hold the batch: a
   batch runs while any of its sensors is running, so after :data:`ROUNDS` steps
   the solves still running are gathered into new, smaller batches (a converged
   sensor is never computed again), up to a budget of :data:`FIRST_PASS_STEPS`
   steps. A session that runs off under partial coverage takes all
   ``nlls.MAX_STEPS`` = 256 steps, where a well-covered one converges in 5–30, and
   where it ends after 256 steps depends on every rounding on the way; so a solve
   that used up the budget is solved again, from the same start, by optimistix
   itself (vmapped, ``throw=False``) exactly as ``fit`` computes it. A solve that
   converged in batch_lm stops inside the same tolerance as optimistix's (same
   iteration; rounding moves its last accepted steps), and the Gauss–Newton polish
   that ends every converged solve (``nlls._polish``, batched in
   ``batch_lm.polish``) takes both to the same point, to about 1e-12 relative.
   Only the solve that step 4 keeps is polished: a polish moves a converged solve
   by less than 1e-9 relative, far less than separates two minima, so the choice
   of start is the same (the other starts' costs in ``quality["starts"]`` are
   LM's, unpolished).
4. ``fitting.best_solve`` picks the start as ``fit`` does; a best solve that did
   not converge is continued once (batched, as in 3) to see what runs off.
5. The Laplace covariance: ``JᵀJ`` and ``Σe²`` of the masked residual at every best solve are
   computed batched on the device (``vmap`` of ``nlls.normal_equations``, as ``nlls.laplace`` computes
   them) and ``nlls.covariances_from`` finishes the sensors of one gauge and length together; the
   delta-method Jacobian of the derived quantities and the standard errors
   (``fitting.uncertainties_from_jacobians``) are batched as well, and so is the quality
   report (``quality.reports``: the session coverage of every session in one batched call,
   ``sphere_coverage.session_bins_many``, the raw sphere fit kept from the sphere start);
   ``fitting.calibration_from`` builds each :class:`~bayescal.calibration.Calibration`.
6. :mod:`bayescal.fleet.limits` turns each calibration into pass or fail with reasons.

Steps 1–6 run as pipelines, one a thread (:data:`THREADS`): the sessions are cut into chunks of whole batches
(:func:`pipeline_chunks`: cut in the middle of a batch, both halves would be padded to a full one; at most
:data:`CHUNK_SESSIONS` sessions in work at a time, for memory), and each chunk goes through every step on its
own thread, its batches in turn. numpy and XLA let go of the GIL, so the two cores stay busy through the steps
that were serial before (cleaning, starts, choice, quality, Calibration objects): 1 000 × 500 rows 0.96 → 0.84 s
(medians of four turns, ``python -m benchmarks.bench_fleet``), against one pipeline with its batches on two
threads. A tray of one batch or less is one pipeline, its pieces of work on threads.

How the sessions are cut changes no row beyond rounding. It can change the width a batch is padded to (1, 4,
16 or 64 solves), which moves a converged session's last digits by a few units in the last place, as a tray of
another size always did; 1 000 sessions in two pipelines (512 and 488) give the same converged rows to the bit
as in one. A session that ran off is continued in batches of other sizes, so its values move by about 1e-10
and its ill-conditioned standard errors by up to 2e-5 relative (also as before: a tray of 12 sessions against
41 gives the same figures).

:func:`fit_batch` is the same for a list of paths, returning plain dicts: it is
what ``bayescal fit-many`` runs on each Dask worker.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from dataclasses import field as dc_field
from functools import lru_cache, partial

import numpy as np

from bayescal import collector
from bayescal import model as _model
from bayescal.errors import BayescalError, InputError
from bayescal.fitting import nlls, ols, quality
from bayescal.fitting.nlls import Solve
from bayescal.fitting.sensor import best_solve, calibration_from, structure_refusal, uncertainties_from_jacobians
from bayescal.fleet import batch_lm, parallel
from bayescal.fleet.limits import as_limits
from bayescal.fleet.table_columns import COLUMNS, FleetRow  # noqa: F401 - COLUMNS: tray's own name before the split
from bayescal.fleet.table_files import csv_text, write_table  # noqa: F401 - tray's own names before the split
from bayescal.readings.clean import clean_many
from bayescal.readings.formats import Readings, read_readings
from bayescal.readings.infer import infer_sensor
from bayescal.readings.sphere_coverage import sphere_fit_many
from bayescal.runtime import enable_compilation_cache, jax, jnp
from bayescal.vocabulary import DEFAULT_MODEL, PAIR, SENSORS

FIRST_PASS_STEPS = 32  # LM steps every solve gets before the stragglers are split off (see step 3)
ROUNDS = (8, 16)  # after these many steps the solves still running are re-batched (see step 3)
BATCH_SIZE = 64  # solves per batched call (measured in benchmarks/bench_fleet.py)
MIN_ROWS_PADDED = 16
THREADS = max(1, min(4, os.cpu_count() or 1))  # fit_many's pipelines (or one pipeline's batches: see the docstring)
NUMPY_CHUNK = 128  # sessions a thread's numpy batch holds (start costs, covariances: fleet.parallel.threaded)
CHUNK_SESSIONS = 1024  # sessions prepared and fitted together (memory: their padded readings and Jacobians)


_inner = threading.local()  # .threads: set on a pipeline's thread of fit_many, the threads its batches run on (1)


def _threads() -> int:
    return getattr(_inner, "threads", THREADS)


# -- the Python entry point ----------------------------------------------------------------------

def fit_many(sessions, sensor: str | None = None, model: str | None = None, field: float | None = None,
             limits=None, *, columns=None, skip_bad_rows: bool = False,
             batch_size: int = BATCH_SIZE) -> list[FleetRow]:
    """Calibrate many sessions at once; one :class:`FleetRow` per session, in order.

    ``sessions``: a sequence of paths (read with :func:`bayescal.readings.formats.read_readings`;
    ``columns`` and ``skip_bad_rows`` as there), of (n, 3) arrays, of
    :class:`~bayescal.readings.formats.Readings`, or a mapping ``id -> one of these``. ``sensor``
    (``accel`` or ``mag``): from each file's column names when None, else ``accel``;
    ``model`` and ``field`` as for :func:`bayescal.fit`. ``limits``: a
    :class:`bayescal.fleet.limits.Limits`, a path to a limits TOML file, a dict of its
    tables, or None (then a board passes when its fit converged and determined
    every parameter). A session that cannot be read or fitted is a row with
    ``error`` set; nothing here raises for one bad session.
    """

    if sensor is not None and sensor not in SENSORS:
        raise InputError(f"unknown sensor {sensor!r}", hint="choose accel or mag")
    if model is not None and model not in _model.GAUGES:
        raise InputError(f"unknown model {model!r}", hint=f"choose one of {', '.join(_model.GAUGES)}")
    field = 1.0 if field is None else float(field)
    if not np.isfinite(field) or field <= 0:
        raise InputError(f"field must be a positive number, not {field!r}", hint="pass --field F with F > 0")
    if int(batch_size) < 1:
        raise ValueError("batch_size must be at least 1")
    limits = as_limits(limits)

    items = list(sessions.items()) if isinstance(sessions, Mapping) else [(None, s) for s in sessions]
    rows = [FleetRow(str(key) if key is not None else _default_id(item, k)) for k, (key, item) in enumerate(items)]

    bounds = pipeline_chunks(len(items), int(batch_size), THREADS)
    pipelines = min(THREADS, len(bounds))

    def one_chunk(lo_hi):
        if pipelines > 1:  # the pipelines are the threads (the executor's, discarded after: nothing stays set)
            _inner.threads = 1
        lo, hi = lo_hi
        read = []
        for row, (_, item) in zip(rows[lo:hi], items[lo:hi]):
            try:
                read.append((row, read_session(item, sensor, columns, skip_bad_rows, source=row.id)))
            except Exception as e:  # noqa: BLE001 - one bad session is a row, never the end of the run
                row.error = error_message(e)
        prepared = _prepare(read, model, field)
        _add_starts(prepared)
        _fit_prepared(prepared, int(batch_size))
        for p in prepared:
            if p.row.error is None and p.row.calibration is not None:
                try:
                    p.row.failures = limits.check(p.row.calibration)
                except Exception as e:  # noqa: BLE001
                    p.row.error = error_message(e)

    with collector.paused():  # its sessions' objects live until the tray is done, and are freed by reference counting
        parallel.threaded(one_chunk, bounds, pipelines)
    return rows


def pipeline_chunks(n: int, batch_size: int, threads: int) -> list[tuple[int, int]]:
    """``[(lo, hi)]``: ``n`` sessions cut into chunks for :func:`fit_many`'s pipelines, one chunk a thread where
    there are at least that many batches of ``batch_size`` (a chunk of whole batches: cut in the middle of one,
    each half would be padded to a full batch), never more than :data:`CHUNK_SESSIONS` sessions in work at once."""
    threads = max(1, threads)
    batches = -(-n // batch_size)
    per_chunk = max(1, -(-batches // threads)) * batch_size
    most = max(1, CHUNK_SESSIONS // threads)
    size = min(per_chunk, most // batch_size * batch_size or most)
    return [(lo, min(lo + size, n)) for lo in range(0, n, size)]


def table(rows) -> list[dict]:
    """The rows as flat dicts (:data:`COLUMNS`), ready for CSV, Parquet or ``pandas.DataFrame``."""
    return [r.record() if isinstance(r, FleetRow) else dict(r) for r in rows]


def fit_batch(paths, sensor=None, model=None, field=None, limits=None, columns=None,
              skip_bad_rows: bool = False, batch_size: int = BATCH_SIZE, cache: bool = True,
              ids=None, threads: int | None = None) -> list[dict]:
    """:func:`fit_many` on ``paths`` returning table rows: the unit of work of a Dask worker.

    The worker reads the files, so ``paths`` must be visible to it (absolute paths on a
    shared folder); ``ids`` (default: the paths) name the rows. With ``cache`` JAX's
    persistent compilation cache is on (as for ``bayescal fit``), so a worker process
    does not compile a batch shape another process compiled before. ``threads``: the
    threads this process fits on (:data:`THREADS`: its pipelines), for a worker that shares the
    machine's cores with others.
    """
    global THREADS
    if threads is not None:
        THREADS = max(1, int(threads))
    if cache:
        enable_compilation_cache()
    paths = [str(p) for p in paths]
    sessions = dict(zip([str(i) for i in ids], paths)) if ids is not None else paths
    rows = fit_many(sessions, sensor=sensor, model=model, field=field, limits=limits,
                    columns=columns, skip_bad_rows=skip_bad_rows, batch_size=batch_size)
    return table(rows)


# -- preparing one session ------------------------------------------------------------------------

@dataclass
class _Prepared:
    row: FleetRow
    r: np.ndarray  # cleaned readings, as fit sees them
    sensor: str
    gauge: str
    field: float
    cleaning: dict
    norm: object  # nlls.Normaliser
    mask: np.ndarray  # one array for every session of this length (read-only)
    group: np.ndarray  # the padded readings of the sessions normalised with this one (_normalised; read-only)
    slot: int  # this session's row of ``group``
    starts: list = dc_field(default_factory=list)  # [(name, theta0 in sensor units)], by _add_starts
    start_costs: dict = dc_field(default_factory=dict)  # {name: Σe² at the start}, by _start_costs
    starts_n: np.ndarray | None = None  # the starts normalised (k, p), by _start_costs
    sphere: tuple | None = None  # (centre, radius) of the raw cloud's sphere fit, for the sphere start and the report
    tried: list = dc_field(default_factory=list)
    unpolished: list = dc_field(default_factory=list)  # converged solves in tried not yet polished
    best: object = None
    continued: object = None
    cov: np.ndarray | None = None
    sigma: float = float("nan")
    source: object = None  # what its errors name (its path, or its row's id), as fit's

    @property
    def padded(self) -> np.ndarray:
        """The normalised readings padded to a power of two (a view)."""
        return self.group[self.slot]

    @property
    def key(self):
        return self.gauge, len(self.mask)


def _default_id(item, k: int) -> str:
    if isinstance(item, (str, os.PathLike)):
        return str(item)
    path = getattr(item, "path", None)
    return str(path) if path else str(k)


def error_message(e: BaseException) -> str:
    """One line saying what went wrong with a session (a row's ``error``)."""
    text = str(e) if isinstance(e, (BayescalError, OSError)) else f"{type(e).__name__}: {e}"
    return " ".join(text.split())


def read_session(item, sensor, columns=None, skip_bad_rows: bool = False, source=None):
    """One session of a tray: ``(readings, sensor, lines, rails, source, skipped rows)`` of a path (read with
    ``columns`` and ``skip_bad_rows``), :class:`Readings` or array; ``sensor`` None: from its columns."""
    if isinstance(item, (str, os.PathLike)):
        item = read_readings(item, columns=columns, skip_bad_rows=skip_bad_rows)
    if not isinstance(item, Readings):
        return item, sensor or "accel", None, None, source, 0
    if sensor is None:
        sensor, _ = infer_sensor(item)  # named columns, or the sphere's radius
        if sensor == PAIR:
            raise InputError("accelerometer and magnetometer columns: fit-many fits one sensor a file",
                             path=item.path, hint="pass --sensor accel or --sensor mag")
    return item.data(sensor), sensor, item.lines, item.rails(sensor), item.path, item.skipped


def _prepare(read: list, model, field) -> list:
    """The sessions ``[(row, read_session's tuple)]`` cleaned (:func:`clean_many`: :func:`clean` for each) and
    normalised (:func:`_normalised`); a session that fails is its row's error."""
    cleaned = clean_many([(data, source, lines, rails) for _, (data, _, lines, rails, source, _) in read])
    ready = []
    for (row, (_, sensor, _, _, source, skipped)), res in zip(read, cleaned):
        if isinstance(res, Exception):
            row.error = error_message(res)
            continue
        r, cleaning = res
        if skipped:
            cleaning = {**cleaning, "skipped_rows": int(skipped)}
        ready.append((row, r, sensor, model or DEFAULT_MODEL[sensor], cleaning, source))
    return _normalised(ready, field)


def _normalised(ready: list, field) -> list:
    """``[_Prepared]`` of the cleaned sessions ``[(row, r, sensor, gauge, cleaning, source)]``: the sessions of one
    length normalised together (``nlls.Normaliser.of_many``, each as fit normalises it alone) and padded to a power of
    two (at least :data:`MIN_ROWS_PADDED` rows) with copies of their first row, whose mask is 0."""
    groups: dict = {}
    for k, item in enumerate(ready):
        groups.setdefault(np.shape(item[1]), []).append(k)
    out = [None] * len(ready)
    for shape, idx in groups.items():
        try:
            r = np.stack([ready[k][1] for k in idx]).astype(float, copy=False)
            norms = nlls.Normaliser.of_many(r, field)
            n = shape[0]
            size = max(MIN_ROWS_PADDED, 1 << (n - 1).bit_length())
            padded = np.empty((len(idx), size, 3))
            padded[:, :n] = (r - np.stack([x.mu for x in norms])[:, None, :]) / np.array([x.s for x in norms])[:, None, None]
            padded[:, n:] = padded[:, :1]  # a real reading: its residual is finite, and the mask makes it 0
            padded.flags.writeable = False  # shared by the sessions' views (_readings_of)
            mask = np.zeros(size)
            mask[:n] = 1.0
            mask.flags.writeable = False  # one mask for the sessions of this length
        except Exception as e:  # noqa: BLE001 - not an (n, 3) array of numbers: each row gets the error
            for k in idx:
                ready[k][0].error = error_message(e)
            continue
        for pos, k in enumerate(idx):
            row, rk, sensor, gauge, cleaning, source = ready[k]
            out[k] = _Prepared(row, rk, sensor, gauge, field, cleaning, norms[pos], mask, padded, pos, source=source)
    return [p for p in out if p is not None]


def _add_starts(prepared: list) -> None:
    """Each session's sphere (for the sphere start and the quality report: fit computes it twice, the same) and
    fit's closed-form starts, and fit's refusal of a still board (its row's error: the readings show no ellipsoid,
    :func:`bayescal.fitting.sensor.check_structure`, from the algebraic start's least squares), computed for the
    sessions of one gauge and length as batches of :data:`NUMPY_CHUNK` on threads (``fleet.parallel.threaded``; a
    session's numbers are the same as alone). Should a batch fail, its sessions are done one by one, so that one
    session's error is its row's."""
    groups: dict = {}
    for p in prepared:
        groups.setdefault((p.gauge, p.field, len(p.r)), []).append(p)

    def starts_of(chunk):
        try:
            _starts_of(chunk[1])
        except Exception:  # noqa: BLE001
            for p in chunk[1]:
                try:
                    _starts_of([p])
                except Exception as e:  # noqa: BLE001
                    p.row.error = error_message(e)

    parallel.threaded(starts_of, parallel.chunks(groups, NUMPY_CHUNK), _threads())
    prepared[:] = [p for p in prepared if p.row.error is None]


def _starts_of(group: list) -> None:
    """:func:`_add_starts` for sessions of one gauge and field."""
    for p, (centre, radius) in zip(group, sphere_fit_many([p.r for p in group])):
        p.sphere = None if centre is None else (centre, radius)
    starts, structures = ols.closed_form_starts_many([p.r for p in group], group[0].field, group[0].gauge,
                                                     [p.sphere for p in group], [p.norm for p in group], structure=True)
    for p, s, structure in zip(group, starts, structures):
        p.starts = s
        refusal = structure_refusal(float(structure), p.source)
        if refusal is not None:
            p.row.error = error_message(refusal)


# -- the batched numerical work -------------------------------------------------------------------

def _fit_prepared(prepared: list, batch_size: int) -> None:
    _solve_starts(prepared, batch_size)
    _finish(prepared, batch_size)


def _solve_starts(prepared: list, batch_size: int) -> None:
    """The multi-start least squares as fit screens it (:func:`bayescal.fitting.nlls.solve_starts`): each
    session's start of least cost, batched; then, for the sessions whose solve from it did not converge,
    their other starts, batched. Fills ``start_costs`` and ``tried`` (in the order of ``starts``)."""
    _start_costs(prepared)
    first = [(p, nlls.screened(list(p.start_costs.values()))) for p in prepared if p.starts]
    solved = {id(p): {} for p, _ in first}
    for phase in ("first", "rest"):
        picks = [(p, k) for p, order in first for k in (order[:1] if phase == "first" else order[1:])
                 if phase == "first" or not nlls.enough(solved[id(p)][order[0]])]
        jobs = [(p, p.starts[k][0], p.starts_n[k]) for p, k in picks]
        for (p, k), (_, name, _), res in zip(picks, jobs, _solve(jobs, batch_size, polish=False)):
            solved[id(p)][k] = s = _as_solve(p, name, res)
            if res[1] and not res[4]:
                p.unpolished.append(s)
    for p, _ in first:
        p.tried = [solved[id(p)][k] for k in sorted(solved[id(p)])]


def _start_costs(prepared: list) -> None:
    """Each session's ``start_costs`` (``{name: Σe²}``, :func:`bayescal.fitting.nlls.start_costs`): the sessions
    of one gauge, length and number of starts as one batch, each number the one fit computes alone."""
    groups: dict = {}
    for p in prepared:
        if p.starts:
            groups.setdefault((p.gauge, len(p.r), len(p.starts)), []).append(p)

    def costs_of(chunk):
        (gauge, n, _), group = chunk
        shift = np.stack([p.norm.shift(gauge) for p in group])[:, None, :]
        diag = np.stack([p.norm.diag(gauge) for p in group])[:, None, :]
        thetas = (np.stack([[t for _, t in p.starts] for p in group]) - shift) / diag  # each norm.to_normalised
        costs = nlls.start_costs(_readings_of(group)[:, :n], thetas, gauge)
        for p, c, t in zip(group, costs, thetas):
            p.start_costs = {name: float(x) for (name, _), x in zip(p.starts, c)}
            p.starts_n = t

    parallel.threaded(costs_of, parallel.chunks(groups, NUMPY_CHUNK), _threads())


def _finish(prepared: list, batch_size: int) -> None:
    """Choose the start, continue what did not converge, Laplace, delta method, Calibration (fit's steps)."""

    live = []
    for p in prepared:
        try:
            p.best = best_solve(p.tried, p.row.id)
            live.append(p)
        except Exception as e:  # noqa: BLE001
            p.row.error = error_message(e)
    # the chosen solve is polished as fit polishes every converged one (the others keep LM's point:
    # a polish moves a converged solve by < 1e-9 relative, far less than separates two minima)
    _polish([(p, p.best) for p in live if any(s is p.best for s in p.unpolished)], batch_size)
    # a best that did not converge is continued once, as fit does
    stuck = [p for p in live if not p.best.converged]
    jobs = [(p, "continued", p.norm.to_normalised(p.best.theta, p.gauge)) for p in stuck]
    for (p, name, _), res in zip(jobs, _solve(jobs, batch_size)):
        p.continued = _as_solve(p, name, res)
    # Laplace covariance: JᵀJ and Σe² batched on the device, then the covariances, each as nlls.laplace computes it
    thetas_n = [p.norm.to_normalised(p.best.theta, p.gauge) for p in live]
    _covariances(live, _batched(live, [(t,) for t in thetas_n], lambda g, n: _normal_equations_fn(g), batch_size,
                                with_readings=True))
    # delta-method Jacobians of the derived quantities, batched; the quality reports batched; then each Calibration
    grads = _batched(live, [(p.best.theta,) for p in live], lambda g, n: _derived_jacobian_fn(g), batch_size)
    ready = _calibrated([(p, unc) for p, unc in zip(live, _uncertainties(live, [g for (g,) in grads]))
                         if unc is not None])
    try:
        reports = quality.reports([p.r for p, *_ in ready], [c for *_, c in ready], [p.field for p, *_ in ready],
                                  [p.sphere for p, *_ in ready], threads=_threads())
    except Exception:  # noqa: BLE001 - one session's report failed: each on its own, so the others keep theirs
        reports = [None] * len(ready)
    for (p, unc, values, calibrated), q in zip(ready, reports):
        try:
            if q is None:
                q = quality.report(p.r, calibrated, p.field, p.sphere)
            p.row.calibration = calibration_from(p.r, p.sensor, p.gauge, p.field, p.tried, p.best, p.cov,
                                                 p.sigma, continued=p.continued, cleaning=p.cleaning, unc=unc,
                                                 report=q, start_costs=p.start_costs, values=values)
        except Exception as e:  # noqa: BLE001
            p.row.error = error_message(e)


def _calibrated(items) -> list:
    """``[(prepared, unc, derived values, calibrated readings)]`` of ``[(prepared, unc)]``: the sessions of one
    gauge and length as one batch (``model.derived_many``, one stacked ``model.apply``), each the numbers fit
    computes alone; should a batch fail, its sessions one by one, so that one session's error is its row's."""
    groups: dict = {}
    for p, unc in items:
        groups.setdefault((p.gauge, len(p.r)), []).append((p, unc))
    out = []
    for (gauge, _), group in groups.items():
        try:
            values = _model.derived_many(np.stack([p.best.theta for p, _ in group]), gauge)
            calibrated = ((np.stack([p.r for p, _ in group]) - values["offset"][:, None, :])
                          @ np.swapaxes(values["matrix"], 1, 2))
            keys, rows = list(values), zip(*(list(v) for v in values.values()))
            out += [(p, unc, dict(zip(keys, row)), c) for (p, unc), row, c in zip(group, rows, calibrated)]
        except Exception:  # noqa: BLE001
            for p, unc in group:
                try:
                    values = _model.derived(p.best.theta, gauge, np)
                    out.append((p, unc, values, _model.apply(p.r, values["offset"], values["matrix"])))
                except Exception as e:  # noqa: BLE001
                    p.row.error = error_message(e)
    return out


def _covariances(live, normal) -> None:
    """Each session's Laplace ``cov`` and ``sigma`` at its best solve, as ``nlls.laplace`` computes them from
    ``normal`` (each session's ``(JᵀJ, Σe²)``, ``nlls.normal_equations`` batched): the sessions of one gauge and
    length as one ``nlls.covariances_from`` (each slice the same LAPACK call as one session's alone)."""
    groups: dict = {}
    for k, p in enumerate(live):
        groups.setdefault((p.gauge, len(p.r)), []).append(k)

    def covariances_of(chunk):
        (gauge, n), idx = chunk
        jtj = np.stack([normal[k][0] for k in idx])
        sum_e2 = np.array([normal[k][1] for k in idx])
        group = [live[k] for k in idx]
        cov, sigma = nlls.covariances_from(jtj, sum_e2, [n] * len(idx), [p.field for p in group],
                                           gauge, np.stack([p.norm.diag(gauge) for p in group]))
        for p, c_, s_ in zip(group, cov, sigma):
            p.cov, p.sigma = c_, float(s_)

    parallel.threaded(covariances_of, parallel.chunks(groups, NUMPY_CHUNK), _threads())


def _uncertainties(live, grads) -> list:
    """Each session's standard errors by the delta method (``uncertainties_from_jacobians`` of the sessions
    of one gauge at once); None for a session whose numbers failed (its row gets the error)."""
    out = [None] * len(live)
    groups: dict = {}
    for k, p in enumerate(live):
        groups.setdefault(p.gauge, []).append(k)
    for gauge, idx in groups.items():
        try:
            uncs = uncertainties_from_jacobians(np.stack([grads[k] for k in idx]),
                                                np.stack([live[k].cov for k in idx]), gauge)
        except Exception:  # noqa: BLE001 - one at a time, so one session's error is its row's
            uncs = []
            for k in idx:
                try:
                    uncs.append(uncertainties_from_jacobians(grads[k][None], live[k].cov[None], gauge)[0])
                except Exception as e:  # noqa: BLE001
                    live[k].row.error = error_message(e)
                    uncs.append(None)
        for k, unc in zip(idx, uncs):
            out[k] = unc
    return out


def _readings_of(ps: list) -> np.ndarray:
    """The padded readings of the sessions ``ps`` (k, size, 3), as ``np.stack`` of them, without the Python stack of
    k arrays where they are rows of one array (:func:`_normalised`'s): a slice of it for consecutive rows, else one
    gather. Read-only either way where it is not a copy."""
    group = ps[0].group
    if any(p.group is not group for p in ps):  # one padded length, normalised in more than one group
        return np.stack([p.padded for p in ps])
    slots = [p.slot for p in ps]
    lo = slots[0]
    return group[lo:lo + len(ps)] if slots == list(range(lo, lo + len(ps))) else group[slots]


def _masks_of(ps: list) -> np.ndarray:
    """The masks of the sessions ``ps``, as ``np.stack`` of them: one (read-only) row broadcast where they share one."""
    first = ps[0].mask
    if all(p.mask is first for p in ps):
        return np.broadcast_to(first, (len(ps),) + first.shape)
    return np.stack([p.mask for p in ps])


def _as_solve(p, name, res):
    theta_n, ok, steps, cost, _ = res
    return Solve(p.norm.from_normalised(theta_n, p.gauge), bool(ok), int(steps), float(cost), name)


def _solve(jobs, batch_size: int, polish: bool = True) -> list:
    """LM for every ``(prepared, start name, theta0 normalised)``: ``(theta_n, ok, steps, cost, polished)`` each.

    First :mod:`bayescal.fleet.batch_lm` with a budget of FIRST_PASS_STEPS steps, the sensors still running
    re-batched after each of :data:`ROUNDS` (so a batch is not held by its slowest member); then the
    solves that used the budget up without converging, from the same start, with optimistix and the
    full MAX_STEPS, exactly as :func:`bayescal.fit` solves them. ``polish``: polish what batch_lm
    converged here; without it the caller polishes (:func:`_polish`) the solves it keeps.
    """

    if not jobs:
        return []
    budget = min(FIRST_PASS_STEPS, nlls.MAX_STEPS)
    out = _solve_batch_lm(jobs, budget, batch_size, polish)
    again = [i for i, res in enumerate(out) if not res[1]]
    if again:
        for i, res in zip(again, _solve_pass([jobs[i] for i in again], nlls.MAX_STEPS, batch_size)):
            out[i] = res
    return out


def _solve_batch_lm(jobs, budget: int, batch_size: int, polish: bool) -> list:
    """:mod:`bayescal.fleet.batch_lm` on every job, in rounds (see :func:`_solve`); unconverged ones come back
    with ``ok`` False, to be solved again."""

    out = [None] * len(jobs)
    groups: dict = {}
    for k, (p, _, _) in enumerate(jobs):
        groups.setdefault(p.key, []).append(k)
    for (gauge, n), idx in groups.items():
        state = batch_lm.init(jnp.asarray(np.stack([jobs[k][2] for k in idx])), n)
        state = batch_lm.State(*(np.array(x) for x in state))
        readings, masks = _readings_of([jobs[k][0] for k in idx]), _masks_of([jobs[k][0] for k in idx])
        for until in sorted({min(r, budget) for r in ROUNDS} | {budget}):
            live = np.flatnonzero(~state.done & (state.steps < until))
            for chunk, res in parallel.in_batches(live, batch_size, _threads(), lambda take: batch_lm.run(
                    *parallel.on_device(batch_lm.State(*(x[take] for x in state)), batch_lm.soa(readings[take]),
                                        masks[take]), gauge, until)):
                for field_, value in zip(state, res):
                    field_[chunk] = np.asarray(value)[:len(chunk)]
        done = np.flatnonzero(state.done)
        theta = state.y.copy()
        cost = np.sum(state.e * state.e, axis=1)
        if polish and len(done):
            theta[done], cost[done] = _polish_arrays(gauge, theta[done], readings[done], masks[done], batch_size)
        for pos, k in enumerate(idx):
            out[k] = (theta[pos], bool(state.done[pos]), int(state.steps[pos]), float(cost[pos]),
                      polish and bool(state.done[pos]))
    return out


def _polish_arrays(gauge, theta_n, readings, masks, batch_size):
    """``(theta_n, cost)`` after :func:`bayescal.fleet.batch_lm.polish`, in batches."""

    theta, cost = theta_n.copy(), np.empty(len(theta_n))
    for chunk, res in parallel.in_batches(np.arange(len(theta_n)), batch_size, _threads(), lambda take: batch_lm.polish(
            *parallel.on_device(theta_n[take], batch_lm.soa(readings[take]), masks[take]), gauge)):
        theta[chunk] = np.asarray(res[0])[:len(chunk)]
        cost[chunk] = np.asarray(res[1])[:len(chunk)]
    return theta, cost


def _polish(solves: list, batch_size: int) -> None:
    """Polish, in place, the ``(prepared, Solve)`` pairs whose solve converged in batch_lm unpolished."""

    groups: dict = {}
    for p, s in solves:
        groups.setdefault(p.key, []).append((p, s))
    for (gauge, _), items in groups.items():
        th = np.stack([p.norm.to_normalised(s.theta, gauge) for p, s in items])
        theta, cost = _polish_arrays(gauge, th, _readings_of([p for p, _ in items]), _masks_of([p for p, _ in items]),
                                     batch_size)
        for (p, s), t, c in zip(items, theta, cost):
            polished = Solve(p.norm.from_normalised(t, gauge), s.converged, s.steps, float(c), s.start)
            p.tried = [polished if t is s else t for t in p.tried]
            if p.best is s:
                p.best = polished


def _solve_pass(jobs, max_steps: int, batch_size: int) -> list:
    prepared = [p for p, _, _ in jobs]
    results = _batched(prepared, [(th0,) for _, _, th0 in jobs], lambda g, n: _solver_fn(g, max_steps),
                       batch_size, with_readings=True)
    return [(th, bool(ok), int(steps), float(cost), True) for th, ok, steps, cost in results]


def _batched(prepared: list, args: list, make_fn, batch_size: int, with_readings: bool = False) -> list:
    """Call a vmapped, jitted function on item ``k``'s ``args[k]`` (and, ``with_readings``, its padded
    readings and mask), grouped by (gauge, padded length) and cut into batches.
    Returns one tuple of numpy arrays per item, in order."""
    out = [None] * len(prepared)
    groups: dict = {}
    for k, p in enumerate(prepared):
        groups.setdefault(p.key if with_readings else (p.gauge, 0), []).append(k)
    for (gauge, n), idx in groups.items():
        fn, idx = make_fn(gauge, n), np.asarray(idx)

        def call(take, fn=fn, idx=idx):
            ks = idx[take]
            arrays = [np.stack([args[k][a] for k in ks]) for a in range(len(args[ks[0]]))]
            if with_readings:
                arrays += [_readings_of([prepared[k] for k in ks]), _masks_of([prepared[k] for k in ks])]
            return fn(*arrays)

        for chunk, result in parallel.in_batches(np.arange(len(idx)), batch_size, _threads(), call):
            rows = zip(*(list(np.asarray(x)) for x in (result if isinstance(result, tuple) else (result,))))
            for j, row in zip(chunk, rows):  # each item's tuple of its rows (views), made in C
                out[idx[j]] = row
    return out


@lru_cache(maxsize=None)
def _solver_fn(gauge: str, max_steps: int):

    return jax.jit(jax.vmap(partial(nlls.solve_normalised, gauge=gauge, max_steps=max_steps)))


@lru_cache(maxsize=None)
def _normal_equations_fn(gauge: str):

    return jax.jit(jax.vmap(partial(nlls.normal_equations, gauge=gauge)))


@lru_cache(maxsize=None)
def _derived_jacobian_fn(gauge: str):

    return jax.jit(jax.vmap(jax.jacfwd(lambda t: _model.derived_flat(t, gauge, jnp))))
