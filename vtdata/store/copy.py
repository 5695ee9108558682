"""One session of a store, read back as what :meth:`vtdata.Writer.add_session` takes: its sessions row
(a :class:`~vtdata.store.record.SessionRecord`), its frames (rows and shard members) and its full-rate streams.

Written to a store with another split, that session's parts are the bytes a writer given the
original inputs would have written: the rows are the stored values (Parquet keeps them exactly) and
the members the stored bytes. Parts of an earlier schema version read as the current schema (the
columns added since are null), so a copy is also a migration. The Ray ingest (:mod:`vtdata.ingest.cluster`)
copies each task's one-session store into the real one; the store upkeep (:mod:`vtdata.upkeep`) copies
the sessions it keeps out of the files it rewrites.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from vtdata.store import remote
from vtdata.store.manifest import load_manifest
from vtdata.store.reader import ShardFiles, member_index
from vtdata.store.record import SessionRecord
from vtdata.store.remote import is_url
from vtdata.store.shard import BOOKKEEPING, Frame
from vtdata.tables import table_schema


def local_file(root: str | Path, entry: dict) -> Path:
    """The local path of a file the manifest of the store at ``root`` lists (``entry``): the file itself,
    or for a store on object storage its copy fetched into the cache (checked against the entry)."""
    if is_url(root):
        return remote.fetch(remote.join(root, entry["name"]), entry["sha256"], entry["bytes"])
    return Path(root) / entry["name"]


def _table(root, doc: dict, kind: str, session_id: str, parts: Collection[str] | None) -> pa.Table:
    tables = [pq.read_table(local_file(root, t), schema=table_schema(kind), filters=[("session_id", "==", session_id)])
              for t in doc["tables"] if t["kind"] == kind and (parts is None or t["name"] in parts)]
    return pa.concat_tables(tables) if tables else table_schema(kind).empty_table()


def session_parts(root: str | Path, session_id: str, doc: dict | None = None,
                  parts: Collection[str] | None = None) -> tuple[SessionRecord, Iterator[Frame], pa.Table]:
    """``(sessions row, frames, streams)`` of ``session_id`` in the store at ``root`` (a folder or a URL)
    whose manifest is ``doc`` (default: read). ``parts``: the names of the table parts that hold the
    session, when known (default: every part is looked at). The frames are a generator reading one sample
    at a time."""
    doc = load_manifest(root) if doc is None else doc
    if doc is None or session_id not in doc["sessions"]:
        raise KeyError(f"{root}: no session {session_id}")
    rows = _table(root, doc, "sessions", session_id, parts).to_pylist()
    if len(rows) != 1:
        raise ValueError(f"{root}: session {session_id} has {len(rows)} rows in the sessions table, not one "
                         "(`vtdata validate` lists the problems)")
    frames = _table(root, doc, "frames", session_id, parts).sort_by("frame_index")
    streams = _table(root, doc, "streams", session_id, parts)
    shards = {s["name"]: s for s in doc["shards"]}
    return SessionRecord.from_row(rows[0]), _frames(lambda name: str(local_file(root, shards[name])), frames), streams


def _frames(locate, table: pa.Table) -> Iterator[Frame]:
    files, members = ShardFiles(), {}
    own = [n for n in table.schema.names if n not in BOOKKEEPING]
    try:
        for row in table.to_pylist():
            if row["shard"] not in members:
                shard = locate(row["shard"])
                by_key: dict[str, dict[str, tuple[int, int]]] = {}
                for name, loc in member_index(shard).items():
                    key, _, ext = name.partition(".")
                    by_key.setdefault(key, {})[ext] = (shard, *loc)
                members[row["shard"]] = by_key
            found = members[row["shard"]].get(row["key"], {})
            yield Frame({k: row[k] for k in own}, {ext: files.read(*loc) for ext, loc in found.items()})
    finally:
        files.close()
