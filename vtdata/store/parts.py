"""The store's table parts: one Parquet file per table and publishing, written under a temporary name
and renamed into place (:func:`write_part`); and the clean-up of files that no manifest lists
(:func:`remove_unlisted`). Used by :class:`vtdata.store.writer.Writer` only."""

from __future__ import annotations

import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from vtdata.store.files import sha256_file
from vtdata.store.shard import SHARD_DIR, name_index, part_name
from vtdata.store.staged import StagedTable, record_batches
from vtdata.tables import table_schema

STREAM_ROWS = 65_536
"""Rows per row group of the full-rate streams (and per staged record batch)."""


def write_part(root: Path, kind: str, n: int, tables: list[pa.Table | StagedTable], temp: str) -> dict:
    """Table ``kind``'s ``n``-th part in the store at ``root`` from ``tables`` (``temp``: the writer's
    temporary suffix); returns its manifest entry. Sessions and frames: one row group per session (each
    input table is one). Full-rate streams in row groups of at most STREAM_ROWS (each within one session,
    so the statistics still pick a session's rows): the writer buffers a whole row group, and a 30-minute
    session's streams in one were the peak of an ingest's memory."""
    schema = table_schema(kind)
    name = part_name(kind, n)
    final = root / name
    tmp = final.with_name(f".{final.name}.{temp}")
    # dictionaries only for strings: on numbers they cost memory, time and bytes (streams 38 -> 31 MB)
    strings = [f.name for f in schema if pa.types.is_string(f.type)]
    try:
        with pq.ParquetWriter(tmp, schema, compression="zstd", write_statistics=True, use_dictionary=strings) as w:
            for t in tables:
                groups = (pa.Table.from_batches([b]) for b in record_batches(t, STREAM_ROWS)) if kind == "streams" else [t]
                for g in groups:
                    g = g if g.schema.equals(schema, check_metadata=True) else g.cast(schema)
                    w.write_table(g, row_group_size=max(g.num_rows, 1))
        os.replace(tmp, final)
        return {"name": name, "kind": kind, "bytes": final.stat().st_size, "sha256": sha256_file(final),
                "rows": sum(t.num_rows for t in tables)}
    except BaseException:  # neither file is listed yet (the part's name comes after every listed one)
        tmp.unlink(missing_ok=True)
        final.unlink(missing_ok=True)
        raise


def remove_unlisted(root: Path, listed: set[str]) -> list[str]:
    """Delete the files of the local store at ``root`` that are named as its shards and table parts but
    that its manifest (``listed``: the names it lists) does not list: left by a run killed after it wrote
    them and before its manifest was published (or, a transaction, after it and before it removed the
    files it retired). Never visible to a reader; call it holding the store's lock. Returns their names."""
    gone = []
    for folder in [root / SHARD_DIR, *(p for p in (root / "tables").glob("*") if p.is_dir())]:
        for f in sorted(folder.glob("*")):
            name = f.relative_to(root).as_posix()
            if name_index(name) and name not in listed:
                f.unlink(missing_ok=True)
                gone.append(name)
    return gone
