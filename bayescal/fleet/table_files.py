"""The fleet's table on disk: CSV (text) or Parquet (pyarrow), written atomically, with the columns of
:mod:`bayescal.fleet.table_columns` (``fit-many``'s rows, or ``fit-many --pool``'s)."""

from __future__ import annotations

from pathlib import Path

from bayescal.errors import InputError
from bayescal.files import write_atomic, write_atomic_with
from bayescal.fleet.table_columns import COLUMNS, POOL_COLUMNS


def write_table(records: list[dict], path) -> Path:
    """Write table rows to ``path``: ``.csv`` (text, numbers as Python writes them: 17 significant
    digits, ``inf`` for an undetermined sd, empty for none) or ``.parquet`` (pyarrow), atomically.
    The columns are :data:`COLUMNS`, or ``POOL_COLUMNS`` for the rows of ``fit-many --pool``."""

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return _write_csv(records, path)
    if suffix in (".parquet", ".pq"):
        return _write_parquet(records, path)
    raise InputError(f"unknown table format {path.suffix or '(no suffix)'!r}", path=path,
                     hint="name the output .csv or .parquet")


def csv_text(records: list[dict]) -> str:
    import csv
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_columns(records), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for rec in records:
        w.writerow({k: ("" if v is None else repr(v) if isinstance(v, float) else v) for k, v in rec.items()})
    return buf.getvalue()


def _columns(records) -> tuple:
    return POOL_COLUMNS if records and "outlier" in records[0] else tuple(COLUMNS)


def _write_csv(records, path: Path) -> Path:
    return write_atomic(path, csv_text(records))


def _write_parquet(records, path: Path) -> Path:

    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise InputError("writing Parquet needs pyarrow", path=path,
                         hint="pip install 'bayescal[fleet]', or name the output .csv") from None
    types = {"id": pa.string(), "sensor": pa.string(), "model": pa.string(), "n": pa.int64(),
             "converged": pa.bool_(), "undetermined": pa.string(), "pass": pa.bool_(),
             "reasons": pa.string(), "error": pa.string(), "outlier": pa.bool_(), "outlier_reason": pa.string()}
    columns = _columns(records)
    schema = pa.schema([(c, types.get(c, pa.float64())) for c in columns])
    tbl = pa.Table.from_pylist([{c: rec.get(c) for c in columns} for rec in records], schema=schema)
    return write_atomic_with(path, lambda tmp: pq.write_table(tbl, tmp))
