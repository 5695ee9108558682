"""Which files of a store hold which sessions, and what a change of some sessions rewrites.

A store's files are shared: a shard holds the samples of several sessions, a table part the rows of
every session of one publishing. Taking a session out (or moving it to the other split) rewrites every
file that holds it, and so moves the other sessions of those files too, and the files that hold *them*:
the unit of a rewrite is a connected group of sessions and files (:func:`plan_rewrite`). For a store
written by :class:`vtdata.Writer` a group is one shard and its publishing's parts. Everything outside
the affected groups keeps its files, byte for byte.
"""

from __future__ import annotations

import copy
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.parquet as pq

from vtdata.store.copy import local_file
from vtdata.tables import table_schema


@dataclass
class StoreIndex:
    """The sessions rows of a store and the sessions each of its files holds."""

    root: str | Path
    doc: dict
    rows: dict[str, dict]  # session id -> its sessions row
    holds: dict[str, set[str]]  # file name -> session ids
    old: set[str] = field(default_factory=set)  # table parts not at the current schema

    @classmethod
    def read(cls, root: str | Path, doc: dict) -> StoreIndex:
        """Reads the sessions table, and the ``session_id`` (and ``shard``) columns of the other tables."""
        rows: dict[str, dict] = {}
        holds: dict[str, set[str]] = {s["name"]: set(s.get("sessions") or ()) for s in doc["shards"]}
        old = set()
        for t in doc["tables"]:
            path = local_file(root, t)
            if not pq.read_schema(path).remove_metadata().equals(table_schema(t["kind"]).remove_metadata()):
                old.add(t["name"])
            if t["kind"] == "sessions":
                table = pq.read_table(path, schema=table_schema("sessions"))
                for row in table.to_pylist():
                    rows[row["session_id"]] = row
                holds[t["name"]] = set(table["session_id"].to_pylist())
                continue
            columns = ["session_id", "shard"] if t["kind"] == "frames" else ["session_id"]
            table = pq.read_table(path, columns=columns)
            holds[t["name"]] = set(table["session_id"].unique().to_pylist())
            if t["kind"] == "frames":
                pairs = table.group_by(["shard", "session_id"]).aggregate([])
                for shard, sid in zip(pairs["shard"].to_pylist(), pairs["session_id"].to_pylist()):
                    holds.setdefault(shard, set()).add(sid)
        return cls(root, doc, rows, holds, old)

    def parts_of(self, session_id: str) -> set[str]:
        """The names of the table parts that hold ``session_id``."""
        return {n for n, sids in self.holds.items() if n.startswith("tables/") and session_id in sids}

    def groups(self) -> list[tuple[set[str], set[str]]]:
        """``(sessions, files)`` of each connected group, in the manifest's order of sessions."""
        parent: dict[str, str] = {sid: sid for sid in self.doc["sessions"]}

        def find(x: str) -> str:
            while parent[x] != x:
                parent[x] = parent[parent[x]]
                x = parent[x]
            return x

        for sids in self.holds.values():
            known = [s for s in sids if s in parent]
            for s in known[1:]:
                parent[find(s)] = find(known[0])
        by_root: dict[str, tuple[set[str], set[str]]] = {}
        for sid in self.doc["sessions"]:
            by_root.setdefault(find(sid), (set(), set()))[0].add(sid)
        for name, sids in self.holds.items():
            for s in sids:
                if s in parent:
                    by_root[find(s)][1].add(name)
        return list(by_root.values())


@dataclass
class Rewrite:
    """What a change rewrites: the manifest a transaction starts from (the store without the affected
    groups), the sessions it writes again (in the manifest's order, with their split), the files it
    retires and the sessions that go."""

    start: dict
    again: list[tuple[str, str]] = field(default_factory=list)  # (session id, split)
    parts: dict[str, set[str]] = field(default_factory=dict)  # session id -> the table parts that hold it
    retired: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)
    moved: int = 0  # sessions written again into the other split

    @property
    def changes(self) -> bool:
        return bool(self.removed or self.moved or self.retired)


def plan_rewrite(index: StoreIndex, remove: Collection[str] = (), splits: Mapping[str, str] | None = None,
                 again: Collection[str] = ()) -> Rewrite:
    """The rewrite that takes ``remove`` out, gives the sessions of ``splits`` their split there, and
    writes the sessions of ``again`` again (a migration: those in parts of an earlier schema)."""
    doc, splits, remove = index.doc, splits or {}, set(remove)
    changing = remove | set(again) | {
        sid for sid, split in splits.items() if sid in index.rows and index.rows[sid]["split"] != split}
    start = copy.deepcopy(doc)
    plan = Rewrite(start)
    out: set[str] = set()
    for sessions, files in index.groups():
        if not sessions & changing:
            continue
        out |= sessions
        plan.retired.extend(sorted(files))
        tables = {n for n in files if n.startswith("tables/")}
        for sid in sessions:
            plan.parts[sid] = tables
    retired = set(plan.retired)
    start["shards"] = [s for s in doc["shards"] if s["name"] not in retired]
    start["tables"] = [t for t in doc["tables"] if t["name"] not in retired]
    start["sessions"] = [s for s in doc["sessions"] if s not in out]
    start["counts"] = {**doc.get("counts", {}), "sessions": len(start["sessions"]),
                       "frames": sum(int(index.rows[s]["n_frames"]) for s in start["sessions"])}
    for sid in doc["sessions"]:
        if sid not in out:
            continue
        if sid in remove:
            plan.removed.append(sid)
            continue
        split = splits.get(sid, index.rows[sid]["split"])
        plan.moved += split != index.rows[sid]["split"]
        plan.again.append((sid, split))
    return plan
