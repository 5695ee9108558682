"""One session of a store, read back as what :meth:`vtdata.Writer.add_session` takes: its sessions row
(a :class:`~vtdata.store.record.SessionRecord`), its frames (rows and shard members) and its full-rate streams.

Written to a store with another split, that session's parts are the bytes a writer given the
original inputs would have written: the rows are the stored values (Parquet keeps them exactly) and
the members the stored bytes. The Ray ingest (:mod:`vtdata.ingest.cluster`) uses it: each task
ingests one recording into a one-session store and the driver copies it into the real one.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from vtdata.store.manifest import load_manifest
from vtdata.store.reader import ShardFiles, member_index
from vtdata.store.record import SessionRecord
from vtdata.store.shard import BOOKKEEPING, Frame
from vtdata.tables import table_schema


def _table(root: Path, doc: dict, kind: str, session_id: str) -> pa.Table:
    parts = [pq.read_table(root / t["name"], schema=table_schema(kind)) for t in doc["tables"] if t["kind"] == kind]
    table = pa.concat_tables(parts) if parts else table_schema(kind).empty_table()
    return table.filter(pc.equal(table["session_id"], session_id))


def session_parts(root: str | Path, session_id: str) -> tuple[SessionRecord, Iterator[Frame], pa.Table]:
    """``(sessions row, frames, streams)`` of ``session_id`` in the store at ``root`` (a local folder).
    The frames are a generator reading one sample at a time."""
    root = Path(root)
    doc = load_manifest(root)
    if doc is None or session_id not in doc["sessions"]:
        raise KeyError(f"{root}: no session {session_id}")
    rows = _table(root, doc, "sessions", session_id).to_pylist()
    frames = _table(root, doc, "frames", session_id).sort_by("frame_index")
    streams = _table(root, doc, "streams", session_id)
    return SessionRecord.from_row(rows[0]), _frames(root, frames), streams


def _frames(root: Path, table: pa.Table) -> Iterator[Frame]:
    files, members = ShardFiles(), {}
    own = [n for n in table.schema.names if n not in BOOKKEEPING]
    try:
        for row in table.to_pylist():
            shard = str(root / row["shard"])
            if shard not in members:
                by_key: dict[str, dict[str, tuple[int, int]]] = {}
                for name, loc in member_index(shard).items():
                    key, _, ext = name.partition(".")
                    by_key.setdefault(key, {})[ext] = loc
                members[shard] = by_key
            found = members[shard].get(row["key"], {})
            yield Frame({k: row[k] for k in own}, {ext: files.read(shard, *loc) for ext, loc in found.items()})
    finally:
        files.close()
