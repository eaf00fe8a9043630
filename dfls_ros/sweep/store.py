"""The campaign table: Parquet part files written atomically, one per completed batch.

``OUT/parts/part-<time ns>-<batch>.parquet`` is written as a temporary file and renamed (a
crash leaves either the whole part or none); ``OUT/results.parquet`` is the compacted table
written at the end of a campaign. Reading takes both and keeps one row per ``run_key`` (the
newest: parts sort by their time prefix, after the compacted table), so a batch written twice
or a crash between compaction and removing the parts never duplicates a run, and a failed run
re-done with ``--retry-failed`` replaces its old row.
"""

from __future__ import annotations

import os
import time
import uuid
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

__all__ = ["RESULTS", "compact", "done_keys", "read_table", "write_part"]

RESULTS = "results.parquet"
PARTS = "parts"


def _atomic_write(table: pa.Table, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        pq.write_table(table, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_part(out: str | Path, name: str, rows: list[dict[str, Any]]) -> Path:
    """Write one batch's rows as ``parts/part-<time ns>-<name>.parquet`` (atomically)."""
    d = Path(out) / PARTS
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"part-{time.time_ns():020d}-{name}.parquet"
    _atomic_write(pa.Table.from_pylist(rows), path)
    return path


def _files(out: Path) -> list[Path]:
    files = [out / RESULTS] if (out / RESULTS).is_file() else []
    if (out / PARTS).is_dir():
        files += sorted((out / PARTS).glob("part-*.parquet"))
    return files


def _newest_per_key(files: list[Path]) -> pa.Table | None:
    tables = [t for t in (pq.read_table(f) for f in files) if t.num_rows]
    if not tables:
        return None
    table = pa.concat_tables(tables, promote_options="permissive")
    last: dict[str, int] = {}
    for i, k in enumerate(table.column("run_key").to_pylist()):
        last[k] = i
    return table.take(sorted(last.values())).sort_by("run_key")


def read_table(out: str | Path) -> pa.Table | None:
    """Every run of the campaign, one row per ``run_key``, sorted by it (None if none)."""
    return _newest_per_key(_files(Path(out)))


def done_keys(out: str | Path, retry_failed: bool = False) -> set[str]:
    """Run keys already in the table (with ``retry_failed``: only the runs without an error)."""
    table = read_table(out)
    if table is None:
        return set()
    keys = table.column("run_key").to_pylist()
    if not retry_failed:
        return set(keys)
    errors = table.column("error").to_pylist()
    return {k for k, e in zip(keys, errors, strict=True) if e is None}


def compact(out: str | Path) -> Path | None:
    """Write the deduplicated table as ``results.parquet`` (atomically), then drop the parts."""
    out = Path(out)
    files = _files(out)
    table = _newest_per_key(files)
    if table is None:
        return None
    _atomic_write(table, out / RESULTS)
    for f in files:
        if f.name != RESULTS:
            f.unlink(missing_ok=True)
    return out / RESULTS
