"""Store upkeep: take sessions out, merge stores, draw a new split, migrate to the current schema.

Every operation holds the store's writer lock (a live holder is refused in one line) and is one
transaction of :class:`vtdata.Writer` (``atomic=True``): the files holding the sessions it changes are
written again under new names, the manifest is replaced once, and the files it no longer lists are
deleted after that. A kill at any moment leaves the old store or the new one, and every file it did not
have to rewrite keeps its bytes (same sha256). Local folders and object storage (``s3://``) alike.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from vtdata.store.copy import session_parts
from vtdata.store.lock import StoreLock
from vtdata.store.manifest import MANIFEST, SCHEMA_VERSION, load_manifest
from vtdata.store.parts import remove_unlisted
from vtdata.store.remote import RemoteLock, is_url, store_root
from vtdata.store.split import SPLIT_BY, assign_splits
from vtdata.store.writer import Writer
from vtdata.upkeep.plan import Rewrite, StoreIndex, plan_rewrite
from vtdata.upkeep.where import compile_where


class UpkeepError(ValueError):
    """An upkeep operation refused before writing anything; the message is one line naming the store."""


@dataclass
class Report:
    """What an operation did (or, with ``dry_run``, would do)."""

    store: str
    dry_run: bool = False
    removed: list[str] = field(default_factory=list)
    added: int = 0  # sessions written into the store from elsewhere (merge, migrate --out)
    again: int = 0  # sessions written again because a file that held them was rewritten
    moved: int = 0  # of which into the other split
    duplicates: list[str] = field(default_factory=list)
    retired: list[str] = field(default_factory=list)
    kept: int = 0  # files left as they were
    note: str = ""

    def lines(self) -> list[str]:
        would = "would " if self.dry_run else ""
        out = []
        if self.removed:
            out.append(f"{self.store}: {would}remove {len(self.removed)} session(s): {' '.join(self.removed[:20])}"
                       + (" ..." if len(self.removed) > 20 else ""))
        if self.added or self.duplicates:
            out.append(f"{self.store}: {would}add {self.added} session(s)"
                       + (f" ({len(self.duplicates)} already there or given twice, skipped)" if self.duplicates else ""))
        if self.again or self.retired:
            out.append(f"{self.store}: {would}write {self.again} session(s) again ({self.moved} into the other split), "
                       f"{would}replace {len(self.retired)} file(s); {self.kept} file(s) {'stay' if self.dry_run else 'kept'} "
                       "byte for byte")
        if self.note:
            out.append(f"{self.store}: {self.note}")
        return out or [f"{self.store}: nothing to change"]


@dataclass
class Change:
    """What a choice over a store's sessions asks for (:func:`rewrite`)."""

    remove: Collection[str] = ()
    splits: dict[str, str] | None = None
    again: Collection[str] = ()
    split_doc: dict | None = None
    note: str = ""


def _existing(root) -> tuple[str | Path, dict]:
    root = store_root(root)
    doc = load_manifest(root)
    if doc is None:
        raise UpkeepError(f"{root}: no {MANIFEST} here; not a vtdex store")
    return root, doc


def _lock(root) -> StoreLock | RemoteLock:
    """The store's lock, taken (:class:`~vtdata.store.lock.StoreLocked` naming a live holder); a local
    store's files left by a killed run (listed nowhere) are removed then, whatever follows."""
    if is_url(root):
        return RemoteLock(root).acquire()
    lock = StoreLock(root).acquire()
    doc = load_manifest(root)
    if doc is not None:
        remove_unlisted(Path(root), {e["name"] for e in (*doc["shards"], *doc["tables"])})
    return lock


def _index(root, doc: dict) -> StoreIndex:
    index = StoreIndex.read(root, doc)
    missing = [s for s in doc["sessions"] if s not in index.rows]
    if missing:
        raise UpkeepError(f"{root}: session {missing[0]} is in {MANIFEST} but has no sessions row; the store is "
                          "damaged (`vtdata validate` lists the problems)")
    return index


def rewrite(root, choose: Callable[[StoreIndex], Change], dry_run: bool = False,
            shard_bytes: int = 256 << 20) -> Report:
    """The one transaction behind :func:`remove_sessions`, :func:`resplit` and :func:`migrate`: ``choose``
    looks at the store's sessions (under its lock) and says what changes."""
    root, _ = _existing(root)
    lock = _lock(root)
    try:
        doc = load_manifest(root)
        index = _index(root, doc)
        change = choose(index)
        plan = plan_rewrite(index, change.remove, change.splits, change.again)
        if change.split_doc is not None:
            plan.start["split"] = change.split_doc
        report = _report(root, plan, doc, dry_run, change.note)
        if dry_run or not (plan.changes or plan.start.get("split") != doc.get("split")
                           or doc["schema_version"] < SCHEMA_VERSION):
            return report
        with Writer(root, lock=lock, atomic=True, start=plan.start, shard_bytes=shard_bytes, layout=doc["layout"],
                    layout_doc=doc.get("layout_doc"), image_size=doc.get("image_size")) as w:
            for sid, split in plan.again:
                record, frames, streams = session_parts(root, sid, doc=doc, parts=plan.parts[sid])
                record.split = split
                w.add_session(record, frames, streams)
        return report
    finally:
        lock.release()


def _report(root, plan: Rewrite, doc: dict, dry_run: bool, note: str) -> Report:
    files = len(doc["shards"]) + len(doc["tables"])
    return Report(str(root), dry_run, removed=plan.removed, again=len(plan.again), moved=plan.moved,
                  retired=plan.retired, kept=files - len(plan.retired), note=note)


# -- the operations -------------------------------------------------------------------------------------
def remove_sessions(store, sessions: Sequence[str] = (), where: str | None = None, dry_run: bool = False,
                    shard_bytes: int = 256 << 20) -> Report:
    """Take ``sessions`` (ids) and those matching ``where`` (:mod:`vtdata.upkeep.where`) out of ``store``.
    An id that is not in the store is refused (:class:`UpkeepError`) and nothing is removed."""
    if not sessions and not where:
        raise UpkeepError(f"{store}: name the sessions to remove (ids, or --where)")

    def choose(index: StoreIndex) -> Change:
        unknown = [s for s in sessions if s not in index.rows]
        if unknown:
            raise UpkeepError(f"{index.root}: no session {unknown[0]} in this store"
                              + (f" (and {len(unknown) - 1} more ids not found)" if len(unknown) > 1 else "")
                              + "; nothing removed (`vtdata info` lists the sessions)")
        chosen = set(sessions)
        if where:
            match = compile_where(where, next(iter(index.rows.values())).keys() if index.rows else ())
            chosen |= {sid for sid, row in index.rows.items() if match(row)}
        return Change(remove=chosen)

    return rewrite(store, choose, dry_run, shard_bytes)


def _split_key(by: str) -> Callable[[dict], str]:
    if by not in SPLIT_BY:
        raise UpkeepError(f"--by {by!r}: expected one of {', '.join(SPLIT_BY)}")
    return lambda row: row["session_id"] if by == "session" else f"{by}:{row[by]}"


def _split_change(rows: dict[str, dict], val_fraction: float, split_seed: int, by: str) -> Change:
    if not 0 <= val_fraction <= 1:
        raise UpkeepError(f"--val-fraction {val_fraction}: expected a fraction in [0, 1]")
    key = _split_key(by)
    splits = assign_splits({sid: key(row) for sid, row in rows.items()}, split_seed, val_fraction)
    val = sum(1 for s in splits.values() if s == "val")
    return Change(splits=splits, split_doc={"by": by, "val_fraction": float(val_fraction), "split_seed": int(split_seed)},
                  note=f"split by {by}: {len(splits) - val} train, {val} val session(s)")


def resplit(store, val_fraction: float, split_seed: int = 0, by: str = "session", dry_run: bool = False,
            shard_bytes: int = 256 << 20) -> Report:
    """A new train/val split of ``store``'s sessions (whole tasks or subjects together with ``by``),
    recorded in its manifest (``split``); the sessions that change split move to that split's shards."""
    _split_key(by)
    return rewrite(store, lambda index: _split_change(index.rows, val_fraction, split_seed, by), dry_run, shard_bytes)


def migrate(store, out=None, dry_run: bool = False, shard_bytes: int = 256 << 20) -> Report:
    """``store`` rewritten at the current schema version, in place or into ``out`` (a new store)."""
    if out is not None:
        return merge_stores([store], out, dry_run=dry_run, shard_bytes=shard_bytes)

    def choose(index: StoreIndex) -> Change:
        version = index.doc["schema_version"]
        if version >= SCHEMA_VERSION:
            return Change(note=f"already at schema version {version}")
        again = set().union(*(index.holds[name] for name in index.old))
        return Change(again=again, note=f"schema version {version} -> {SCHEMA_VERSION} ({len(index.old)} table part(s) "
                      "of an earlier schema)")

    return rewrite(store, choose, dry_run, shard_bytes)


def merge_stores(stores: Sequence, out, resplit_as: dict | None = None, dry_run: bool = False,
                 shard_bytes: int = 256 << 20) -> Report:
    """The sessions of ``stores`` written into ``out`` (created, or a store they are added to), in the
    order given, each session once (by id: the first store's copy). The stores must have the same layout
    and image size; with ``resplit_as`` (``{"val_fraction", "split_seed", "by"}``) the merged sessions get
    a new split, else each keeps its own."""
    if not stores:
        raise UpkeepError("merge: no store given")
    sources = [_existing(s) for s in stores]
    out = store_root(out)
    first_root, first = sources[0]
    for root, doc in sources[1:]:
        _check_same(first_root, first, root, doc)
    target = load_manifest(out)
    if target is not None:
        _check_same(first_root, first, out, target)
        if resplit_as and target["sessions"]:
            raise UpkeepError(f"{out}: --resplit draws the split of a new store; this one holds sessions already "
                              "(merge, then `vtdata resplit` it)")
    indexes = [_index(root, doc) for root, doc in sources]
    rows: dict[str, dict] = {}
    duplicates = []
    for index in indexes:
        for sid in index.doc["sessions"]:
            if sid in rows or (target and sid in target["sessions"]):
                duplicates.append(sid)
            else:
                rows[sid] = index.rows[sid]
    change = _split_change(rows, resplit_as["val_fraction"], resplit_as["split_seed"], resplit_as.get("by", "session")) \
        if resplit_as else Change()
    report = Report(str(out), dry_run, added=len(rows), duplicates=duplicates, note=change.note,
                    kept=len(target["shards"]) + len(target["tables"]) if target else 0)
    if dry_run:
        return report
    lock = _lock(out)
    try:
        if not rows:
            return report
        with Writer(out, lock=lock, atomic=True, shard_bytes=shard_bytes, layout=first["layout"],
                    layout_doc=first.get("layout_doc"), image_size=first.get("image_size"),
                    created_by="vtdata merge") as w:
            if change.split_doc:
                w.manifest["split"] = change.split_doc
            for index in indexes:
                for sid in index.doc["sessions"]:
                    if w.has_session(sid) or rows.get(sid) is not index.rows[sid]:
                        continue  # a duplicate
                    record, frames, streams = session_parts(index.root, sid, doc=index.doc, parts=index.parts_of(sid))
                    if change.splits:
                        record.split = change.splits[sid]
                    w.add_session(record, frames, streams)
    finally:
        lock.release()
    return report


def _check_same(root_a, a: dict, root_b, b: dict) -> None:
    """Refuse (one line naming both stores and the difference) stores whose sessions cannot share one."""
    for what, key in (("layout", "layout"), ("image size", "image_size")):
        if a.get(key) != b.get(key) and (key != "image_size" or (a.get(key) and b.get(key))):
            raise UpkeepError(f"{root_b}: {what} {b.get(key)} differs from {root_a}'s {a.get(key)}; "
                              "stores of one layout and image size merge")
    if (a.get("layout_doc") or None) != (b.get("layout_doc") or None):
        raise UpkeepError(f"{root_b}: its layout {b['layout']!r} is another file than {root_a}'s (sensors or "
                          "thresholds differ)")
