"""``bayescal fit-many``: one table row per session file, fitted in vmapped batches, here or on Dask.

Exit codes: **0** when the run completed and the table was written, whatever the
verdicts: a failed board and an unreadable file are rows of the table (``pass``
false, with the ``reasons`` or the ``error``), because a tray with bad boards is
the normal outcome of a production run, not a failure of the tool; the summary on
stderr counts them. **2** when the run could not start: a bad option or limits
file, no session files found, an output that cannot be written, a Dask scheduler
that cannot be reached. **130** on Ctrl-C (nothing is written).

Without ``--scheduler`` the files are fitted on this machine: in this process
with ``--workers 1``, else in ``--workers`` local processes (default: this
process below :data:`LOCAL_PROCESSES_FROM` files, the CPU count from there; the
measurements behind this are beside it); with ``--scheduler tcp://HOST:PORT`` on
the workers of that Dask cluster.
Either way the files are cut into batches (``--batch-files``), each batch is one
:func:`bayescal.fleet.tray.fit_batch` call (vmapped), and the rows come back in the
order of the files.
"""

from __future__ import annotations

import glob
import math
import os
import sys
from pathlib import Path

SESSION_SUFFIXES = (".csv", ".txt", ".tsv", ".dat", ".log")
# Without --workers, local processes are used from this many files on. Measured on the 2-core
# machine with 500-row accelerometer files (`bayescal fit-many DIR --workers N`, wall s, turns
# interleaved, after a first run that compiled): 1000 files 6.0/6.2 (one process) against 7.3/7.9
# (two); 2000 files 7.9/8.5 against 8.6/10.3; 4000 files 13.7/15.1 against 12.1/12.7, the tables
# byte-identical. One process runs a pipeline a core (fleet.tray), so it uses both cores too; a
# worker process costs about 2 s to start (importing JAX, loading the compiled batch shapes), and
# reading the files (0.6-0.8 s a thousand, mostly Python) is what two processes do in parallel.
# (Before the pipelines, with one process's batches alone on threads, two processes won from
# 500 files.) A process pool (spawn) is used rather than a LocalCluster: same work, less overhead
# (earlier, 200 files: a 2-process LocalCluster took 6.9-8.3 s).
LOCAL_PROCESSES_FROM = 3000


def register(sub) -> None:
    p = sub.add_parser(
        "fit-many", help="calibrate a tray of boards: one table row per session file",
        description="Fit every session file (paths, folders or globs) in vmapped batches and write one row per "
                    "file: id, converged, residual %, offset, scale, misalignment, their sd, coverage, and pass/fail "
                    "with the reason for each failed limit. A file that cannot be read or fitted is a row with its "
                    "error. Exit 0 when the run completed, whatever the verdicts; 2 when it could not start.")
    p.add_argument("paths", nargs="+", metavar="PATH",
                   help="session files, folders (their *.csv/.txt/.tsv/.dat/.log files) or quoted globs ('tray/**/*.csv')")
    p.add_argument("--sensor", choices=("accel", "mag"), default=None,
                   help="accel or mag (default: from each file's column names, else accel)")
    p.add_argument("--model", choices=("triangular", "symmetric", "diagonal"), default=None,
                   help="gauge (default triangular for accel, symmetric for mag)")
    p.add_argument("--field", type=float, default=None, help="magnitude of the reference field (default 1)")
    p.add_argument("--columns", default=None, help="three columns to use in every file (as for fit)")
    p.add_argument("--skip-bad-rows", action="store_true", help="skip and count rows that cannot be parsed")
    p.add_argument("--limits", default=None, metavar="TOML", help="pass/fail limits (see bayescal.fleet.limits)")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="results table, .csv or .parquet (default: CSV on stdout)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="fit on a Dask cluster, e.g. tcp://10.0.0.5:8786 (start it with 'dask scheduler' and "
                        "'dask worker ADDRESS')")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local worker processes without --scheduler (1 = this process; default: 1 below "
                        f"{LOCAL_PROCESSES_FROM} files, else the CPU count)")
    p.add_argument("--batch-files", type=int, default=None, metavar="N",
                   help="files per batch (default: the files spread over 4 batches per worker, 16 to 256 each)")
    p.add_argument("--pool", action="store_true",
                   help="learn the lot's population (offsets, scales, misalignment) from the tray and refit each "
                        "board with it as the prior; the table gains shrinkage, outlier and the boards' own values "
                        "as unpooled_ columns (see docs/pool.md)")
    p.add_argument("--population", default=None, metavar="FILE",
                   help="with --pool: write the population (JSON), for 'bayescal fit NEW --prior-from FILE'")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_fit_many)


def run_fit_many(args) -> int:
    from bayescal.errors import InputError

    limits = None
    if args.limits:
        from bayescal.fleet.limits import Limits

        limits = Limits.load(args.limits)  # a bad limits file stops the run before any fitting
    if args.field is not None and not (math.isfinite(args.field) and args.field > 0):
        raise InputError(f"--field must be a positive number, not {args.field!r}")
    if args.out:
        from bayescal.files import check_output

        if Path(args.out).suffix.lower() not in (".csv", ".parquet", ".pq"):
            raise InputError("unknown table format", path=args.out, hint="name the output .csv or .parquet")
        if Path(args.out).suffix.lower() != ".csv":
            try:
                import pyarrow  # noqa: F401
            except ImportError:
                raise InputError("writing Parquet needs pyarrow", path=args.out,
                                 hint="pip install 'bayescal[fleet]', or name the output .csv") from None
        check_output(args.out)
    files = expand_paths(args.paths, exclude=[args.out] if args.out else [])
    if args.workers is not None:
        workers = args.workers
    else:
        workers = (os.cpu_count() or 1) if len(files) >= LOCAL_PROCESSES_FROM else 1
    if workers < 1:
        raise InputError(f"--workers must be at least 1, not {workers}")
    if args.batch_files is not None and args.batch_files < 1:
        raise InputError(f"--batch-files must be at least 1, not {args.batch_files}")
    if args.population and not args.pool:
        raise InputError("--population needs --pool", hint="add --pool")
    if args.population:
        from bayescal.files import check_output

        check_output(args.population)
    options = {"sensor": args.sensor, "model": args.model, "field": args.field, "limits": limits,
               "columns": args.columns, "skip_bad_rows": args.skip_bad_rows}

    if args.pool:
        records, note = _run_pooled(files, options, args, workers)
    else:
        records, note = _run(files, options, args, workers), ""

    from bayescal.fleet.table_files import csv_text, write_table

    if args.out:
        write_table(records, args.out)
    else:
        sys.stdout.write(csv_text(records))
    passed = sum(1 for r in records if r["pass"])
    errors = sum(1 for r in records if r["error"])
    print(f"bayescal fit-many: {len(records)} files: {passed} passed, {len(records) - passed - errors} failed the "
          f"limits, {errors} could not be fitted" + note + (f"; table written to {args.out}" if args.out else ""),
          file=sys.stderr)
    return 0


def _run(files, options, args, workers, fn=None, extra=None, error_rows=None) -> list:
    """``fn`` (default :func:`bayescal.fleet.tray.fit_batch`) on every batch of ``files``, here, in local
    processes or on Dask; ``extra(batch)`` adds keyword arguments per batch; the results in file order."""
    if fn is None:
        from bayescal.fleet.tray import fit_batch as fn
    extra = extra or (lambda batch: {})
    error_rows = error_rows or _error_rows
    if args.scheduler:
        return _run_dask(files, options, args, fn, extra, error_rows)
    return _run_local(files, options, args, workers, fn, extra, error_rows)


def _run_pooled(files, options, args, workers):
    """``fit-many --pool`` (:mod:`bayescal.fleet.pool`): each board alone and summarised, on the workers; the
    population here; each board refitted under it, on the workers. ``(table rows, summary note)``."""
    from bayescal.fleet import pool

    def summary_error(batch, e):
        return [{"id": r["id"], "record": r, "summary": None} for r in _error_rows(batch, e)]

    summaries = _run(files, options, args, workers, pool.summarise_batch, error_rows=summary_error)
    ids = [str(f) for f in files]
    fits, populations, per_board = pool.plan(summaries, ids)

    def of_batch(batch):  # each batch gets the populations of its own boards
        return {"populations": {str(f): per_board[str(f)] for f in batch if str(f) in per_board}}

    refits = _run(files, options, args, workers, pool.refit_batch, extra=of_batch, error_rows=_error_rows)
    records = pool.pooled_table(summaries, refits, fits)
    if args.population:
        pool.write_population(populations, args.population)
    outliers = [r["id"] for r in records if r["outlier"]]
    pooled = sum(1 for r in refits if r)
    note = (f"; {pooled} pooled ({', '.join(f'{p['boards']} {p['sensor']} boards' for p in populations)} in the "
            f"population), {len(outliers)} outlier{'s' * (len(outliers) != 1)}"
            + (f" ({', '.join(outliers[:5])}{', ...' if len(outliers) > 5 else ''})" if outliers else "")
            + (f"; population written to {args.population}" if args.population else ""))
    return records, note


def expand_paths(paths, exclude=()) -> list[str]:
    """Files in the order given: a folder gives its session files (sorted, not recursive), a glob its
    matches (sorted; ``**`` recurses), anything else is taken as a file (a missing one becomes an error
    row). Duplicates are dropped, and so are, from folders and globs, ``exclude`` (the ``--out`` table)
    and any results table fit-many wrote before. No file at all is an :class:`InputError`."""
    from bayescal.errors import InputError

    out, seen, empty = [], {os.path.realpath(e) for e in exclude}, []
    for p in paths:
        p = str(p)
        if any(ch in p for ch in "*?["):
            found = sorted(m for m in glob.glob(p, recursive=True) if os.path.isfile(m))
        elif os.path.isdir(p):
            found = sorted(str(f) for f in Path(p).iterdir() if f.is_file() and f.suffix.lower() in SESSION_SUFFIXES)
        else:
            found = [p]
        listed = found is not None and found != [p]
        if listed:
            found = [f for f in found if not _is_results_table(f)]
        if not found:
            empty.append(p)
        for f in found:
            if os.path.realpath(f) not in seen:
                seen.add(os.path.realpath(f))
                out.append(f)
    if not out:
        raise InputError(f"no session files in {', '.join(paths)}",
                         hint=f"give files, folders holding {'/'.join(SESSION_SUFFIXES)} files, or a glob")
    for p in empty:
        print(f"bayescal fit-many: warning: {p}: no session files", file=sys.stderr)
    return out


def _is_results_table(path) -> bool:
    """A table fit-many wrote (its header is the table's columns), not a session."""
    from bayescal.fleet.table_columns import COLUMNS, POOL_COLUMNS

    try:
        with open(path, "rb") as f:
            first = f.readline(16384).decode("utf-8", "replace").strip()
    except OSError:
        return False
    return first in (",".join(COLUMNS), ",".join(POOL_COLUMNS))


def batches(files: list, workers: int, batch_files: int | None) -> list[list]:
    size = batch_files or min(256, max(16, math.ceil(len(files) / (4 * max(workers, 1)))))
    return [files[i:i + size] for i in range(0, len(files), size)]


def _error_rows(batch, e) -> list[dict]:
    from bayescal.fleet.tray import FleetRow

    text = " ".join(f"{type(e).__name__}: {e}".split())
    return [FleetRow(str(f), error=f"the worker failed: {text}").record() for f in batch]


def _progress(total: int, args):
    from tqdm import tqdm

    return tqdm(total=total, unit="file", desc="fit-many", file=sys.stderr, disable=True if args.no_progress else None)


def _run_local(files, options, args, workers: int, fn, extra, error_rows) -> list:
    parts = batches(files, workers, args.batch_files)
    results = [None] * len(parts)
    with _progress(len(files), args) as bar:
        if workers == 1 or len(parts) == 1:
            from bayescal.runtime import enable_compilation_cache

            enable_compilation_cache()
            for k, batch in enumerate(parts):
                results[k] = fn(batch, **options, **extra(batch), cache=False)
                bar.update(len(batch))
        else:
            import concurrent.futures as cf
            import multiprocessing

            # spawn, not fork: a forked JAX runtime can deadlock
            n_proc = min(workers, len(parts))
            threads = max(1, (os.cpu_count() or 1) // n_proc)  # the cores shared out: no oversubscription
            with cf.ProcessPoolExecutor(max_workers=n_proc, mp_context=multiprocessing.get_context("spawn")) as pool:
                futures = {pool.submit(fn, batch, **options, **extra(batch), threads=threads): k
                           for k, batch in enumerate(parts)}
                for fut in cf.as_completed(futures):
                    k = futures[fut]
                    try:
                        results[k] = fut.result()
                    except Exception as e:  # noqa: BLE001 - a lost worker is rows with its error
                        results[k] = error_rows(parts[k], e)
                    bar.update(len(parts[k]))
    return [row for part in results for row in part]


def _run_dask(files, options, args, fn, extra, error_rows) -> list:
    from bayescal.errors import InputError

    try:
        from distributed import Client, as_completed
    except ImportError:
        raise InputError("--scheduler needs dask.distributed", hint="pip install 'bayescal[fleet]'") from None
    try:
        client = Client(args.scheduler, timeout=_timeout())
    except (OSError, TimeoutError, ValueError) as e:
        raise InputError(f"cannot reach the Dask scheduler at {args.scheduler} ({' '.join(str(e).split())})",
                         hint="start one with 'dask scheduler' and workers with 'dask worker ADDRESS'") from None
    try:
        n_workers = max(1, len(client.nthreads()))
        parts = batches(files, n_workers, args.batch_files)
        results = [None] * len(parts)
        # the workers read the files: absolute paths, so a worker in another folder finds them
        futures = [client.submit(fn, [os.path.abspath(f) for f in batch], **options, **extra(batch), ids=batch,
                                 pure=False) for batch in parts]
        index = {f.key: k for k, f in enumerate(futures)}
        with _progress(len(files), args) as bar:
            for fut in as_completed(futures):
                k = index[fut.key]
                try:
                    results[k] = fut.result()
                except Exception as e:  # noqa: BLE001 - a lost worker is rows with its error
                    results[k] = error_rows(parts[k], e)
                bar.update(len(parts[k]))
    finally:
        client.close()
    return [row for part in results for row in part]


def _timeout() -> float:
    try:
        return float(os.environ.get("BAYESCAL_DASK_TIMEOUT", "10"))
    except ValueError:
        return 10.0
