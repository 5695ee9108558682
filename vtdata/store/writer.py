"""``vtdata.Writer``: append sessions to a store, atomically and deterministically.

Layout of a store::

    manifest.json                         every visible session, table part and shard (sha256, sizes)
    tables/{sessions,frames,streams}/part-NNNNNN.parquet   one row group per session
    shards/{train,val}-NNNNNN.tar         WebDataset samples {key}.jpg, {key}.tactile.npy, ...

Shards are written under a temporary name and close only at session boundaries (a long session can
make a shard larger than the target). When a shard closes, it is renamed into place, the sessions it
holds get their Parquet parts, and the manifest is replaced last: a crash at any point leaves the
previous manifest, which lists only complete sessions. Names derive from counters in the manifest,
so the same inputs in the same order give byte-identical stores. A session's streams may wait for
their part staged on disk (``stage_streams``): the same bytes, less memory.

A writer made with ``atomic=True`` is a transaction (``vtdata rm``, ``merge``, ``resplit``, ``migrate``): it
starts from a given manifest (the stored one without some sessions and files), writes its parts under
names that no stored manifest lists, publishes the manifest once, at :meth:`close`, and then deletes the
files that the stored manifest listed and the new one does not: a kill at any moment leaves the old store
or the new one, and files of neither (unlisted; removed by the next transaction).

One writer at a time: a Writer holds the store's lock (:mod:`vtdata.store.lock`) from its creation to
the end of its ``with`` block, and its temporary files carry its run, so that the clean-up of a killed
run's temporaries never touches a live run's. Appending frames of another image size than the
manifest's, or of another layout, is refused (:class:`StoreMismatch`) before anything is written.

Longer than ~400 lines on purpose: the publishing protocol (open shards, rewinds, parts, manifest,
transactions and every failure path back to the manifest on disk) is one state machine whose invariants
are easier to check in one file; the table parts' format is :mod:`vtdata.store.parts`.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import io
import itertools
import os
import shutil
import threading
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa

from vtdata.jsonio import write_json
from vtdata.names import check_session_id
from vtdata.store.files import STORE_JSON, atomic_write_json, fsync_dir, sha256_file
from vtdata.store.lock import StoreLock, stale_temporary
from vtdata.store.manifest import MANIFEST, SCHEMA_VERSION, empty_manifest, load_manifest, validate_manifest
from vtdata.store.parts import STREAM_ROWS, remove_unlisted, write_part
from vtdata.store.record import SessionRecord
from vtdata.store.remote import Publisher, RemoteLock, fault, is_url, staging_folder, store_root
from vtdata.store.remote import join as remote_join
from vtdata.store.remote import remove as remote_remove
from vtdata.store.rows import FrameRows, session_table
from vtdata.store.shard import (
    BOOKKEEPING,
    SHARD_DIR,
    Frame,
    SampleTar,
    check_row,
    next_index,
    shard_name,
    shard_temp_name,
    write_sample,
)
from vtdata.store.staged import StagedTable, stage_table
from vtdata.tables import table_schema


@dataclass
class _OpenShard:
    name: str
    tmp: Path
    fh: io.BufferedWriter
    tar: SampleTar
    pos: int = 0
    samples: int = 0
    sessions: list[str] = field(default_factory=list)


class StoreMismatch(ValueError):
    """The store holds data of another layout or image size than the writer was asked to append."""


@dataclass
class _Pending:
    session: dict
    row: pa.Table  # ``session`` as the one-row sessions table (checked when the session was added)
    frames: pa.Table
    streams: pa.Table | StagedTable | None


@functools.cache
def _frame_fields() -> frozenset:
    return frozenset(n for n in table_schema("frames").names if n not in BOOKKEEPING)


class Writer:
    """Append sessions to the store at ``root`` (created if missing). Use as a context manager.

    The store's lock is taken here (:class:`~vtdata.store.lock.StoreLocked` if another run holds it)
    and released at the end of the ``with`` block (or by :meth:`close` of a writer used without one);
    a caller that holds the lock already passes it as ``lock`` and releases it itself. ``image_size``
    other than the manifest's (a store's frames are all of one size), or another ``layout``, raises
    :class:`StoreMismatch` before anything is written.

    ``root`` may be a URL (``s3://bucket/store``): the writer stages its parts in a local folder and
    uploads each publishing's parts before the manifest (:mod:`vtdata.store.remote`); its lock is then
    a :class:`~vtdata.store.remote.RemoteLock`."""

    def __init__(self, root: str | Path, shard_bytes: int = 256 << 20, layout: str = "glove20",
                 created_by: str = "vtdata", image_size: tuple[int, int] | None = None,
                 lock: StoreLock | RemoteLock | None = None, layout_doc: dict | None = None,
                 atomic: bool = False, start: dict | None = None):
        if start is not None and not atomic:
            raise ValueError("Writer: start= is a transaction's first manifest; pass atomic=True with it")
        self.atomic = atomic
        self.url = store_root(root) if is_url(root) else None
        self.where = self.url or str(root)  # what messages name
        self.shard_bytes = int(shard_bytes)
        self._own_lock = lock is None
        self._on_publish = None
        if self.url:
            self._lock = RemoteLock(self.url).acquire() if lock is None else lock
        self._in_with = False
        try:
            if self.url:
                published = load_manifest(self.url)
                self.root = staging_folder(self.url)
                if published:
                    write_json(self.root / MANIFEST, published, **STORE_JSON)
                self._on_publish = Publisher(self.url, self.root, published or {"shards": [], "tables": []})
            else:
                self.root = Path(root)
                self._lock = StoreLock(self.root).acquire() if lock is None else lock
        except BaseException:
            if self.url:
                self.release()
            raise
        try:
            stored = load_manifest(self.root)
            self._stored = {e["name"] for e in (*stored["shards"], *stored["tables"])} if stored else set()
            if start is not None:
                missing = {e["name"] for e in (*start["shards"], *start["tables"])} - self._stored
                if missing:
                    raise ValueError(f"{self.where}: a transaction's start lists files the store does not: {sorted(missing)[:3]}")
                self.manifest = copy.deepcopy(start)
            else:
                self.manifest = stored or empty_manifest(layout, created_by, image_size, layout_doc)
            self._check_matches(layout, image_size, layout_doc)
            (self.root / SHARD_DIR).mkdir(parents=True, exist_ok=True)
            for t in ("sessions", "frames", "streams"):
                (self.root / "tables" / t).mkdir(parents=True, exist_ok=True)
            self._remove_stale_temporaries()
        except BaseException:
            self.release()
            raise
        self._temp = self._lock.run.temp_suffix()
        self._known = set(self.manifest["sessions"])
        self._open: dict[str, _OpenShard] = {}
        self._pending: dict[str, list[_Pending]] = {}
        self._staged: set[Path] = set()  # staged streams not yet published or discarded
        self._staged_lock = threading.Lock()  # stage_streams runs in the ingest's planner thread
        self._staged_names = itertools.count()

    def _check_matches(self, layout: str, image_size: tuple[int, int] | None, layout_doc: dict | None = None) -> None:
        if self.manifest["layout"] != layout:
            raise StoreMismatch(f"{self.where}: store layout is {self.manifest['layout']!r}, not {layout!r}")
        if (self.manifest.get("layout_doc") or None) != (layout_doc or None):
            raise StoreMismatch(f"{self.where}: the store's layout {layout!r} is another file than the one given "
                                "(sensors or thresholds differ); ingest into another --out")
        stored = self.manifest.get("image_size")
        if image_size and stored and list(image_size) != list(stored):
            h, w = stored
            raise StoreMismatch(f"{self.where}: the store holds {h}x{w} images, not {image_size[0]}x{image_size[1]}: "
                                "frames of another size are not appended (a store's images are all of one size)")

    def _remove_stale_temporaries(self) -> None:
        """Temporary files of a killed run: never visible (not in the manifest), safe to delete. Only
        those whose run is gone (or this lock holder's): see :func:`~vtdata.store.lock.stale_temporary`."""
        for folder in [self.root / SHARD_DIR, *(self.root / "tables").iterdir()]:
            for tmp in folder.glob(".*.tmp*"):
                if stale_temporary(tmp.name, self._lock.run):
                    tmp.unlink(missing_ok=True)
        if not self.url:
            remove_unlisted(self.root, self._stored)

    def release(self) -> None:
        """Release the store's lock (if this writer took it); :meth:`close` first, or what is unpublished is
        lost. A remote store's writer also removes its staging folder."""
        if self.url and getattr(self, "root", None) is not None:
            shutil.rmtree(self.root, ignore_errors=True)
        if self._own_lock:
            self._lock.release()

    # -- public -------------------------------------------------------------------------------------
    def has_session(self, session_id: str) -> bool:
        return session_id in self._known

    def stage_streams(self, streams: pa.Table) -> StagedTable:
        """Move a session's full-rate streams to a temporary file until they are published (pass the
        result to :meth:`add_session`). Safe to call from another thread."""
        with self._staged_lock:
            path = self.root / "tables" / "streams" / f".staged-{next(self._staged_names):06d}.arrow.{self._temp}"
            self._staged.add(path)
        return stage_table(streams, path, STREAM_ROWS)

    def discard_staged(self, staged: StagedTable) -> None:
        with self._staged_lock:
            self._staged.discard(staged.path)
        staged.path.unlink(missing_ok=True)

    def add_session(self, session: SessionRecord, frames: Iterable[Frame],
                    streams: pa.Table | StagedTable | None = None) -> int:
        """Write one session; ``frames`` may be a generator (samples stream to the shard).

        ``session`` is its ``sessions`` row as a :class:`~vtdata.store.record.SessionRecord`. Its
        :meth:`~vtdata.store.record.SessionRecord.row` is taken (and checked against the schema) after
        ``frames`` is exhausted, so a producer can fill in its counts while it yields. Returns the number
        of frames written. Staged ``streams`` are discarded if it fails.
        """
        if not isinstance(session, SessionRecord):
            raise TypeError(f"Writer.add_session takes a vtdata.store.record.SessionRecord, not {type(session).__name__}")
        sid, split = session.session_id, session.split
        check_session_id(sid, f"{self.where}: a new session")
        if sid in self._known:
            raise ValueError(f"session {sid} is already in {self.where} (ingest skips it unless --force)")
        shard = self._shard(split)
        start_pos, start_samples = shard.pos, shard.samples
        rows = FrameRows()
        try:
            for i, frame in enumerate(frames):
                rows.append(self._write_sample(shard, sid, split, i, frame))
            table = rows.table()  # inside: a Ctrl-C here must not leave the samples in a shard to publish
            row = dict(session.row(), n_frames=table.num_rows)
            check_row(row, frozenset(table_schema("sessions").names), f"session {sid}", "sessions")
            row_table = session_table(row, sid)  # here, not at publishing: a bad row must fail its session alone
        except BaseException:
            self._rewind(split, start_pos, start_samples)
            if isinstance(streams, StagedTable):
                self.discard_staged(streams)
            raise
        return self._session_written(row, row_table, shard, split, table, streams)

    def _session_written(self, row: dict, row_table: pa.Table, shard: _OpenShard, split: str, frames: pa.Table,
                         streams: pa.Table | None) -> int:
        sid = row["session_id"]
        shard.sessions.append(sid)
        self._known.add(sid)
        self._pending.setdefault(split, []).append(_Pending(row, row_table, frames, streams))
        if shard.pos >= self.shard_bytes:
            self._close_shard(split)
        return frames.num_rows

    def close(self) -> None:
        """Close open shards and publish everything written (if publishing fails, what is left is
        dropped as in :meth:`abort`: the previous manifest stays valid). Outside a ``with`` block this
        also releases the lock; inside one, sessions can still be added until the block ends."""
        try:
            for split in sorted(self._open):
                self._close_shard(split)
            if self.atomic:
                self._commit()
        except BaseException:
            self.abort()
            if self.atomic:
                self._drop_unlisted()
            raise
        finally:
            self._discard_all_staged()  # staged for sessions that were never added
            if not self._in_with:
                self.release()

    def abort(self) -> None:
        """Drop the open shards' unpublished sessions (they are redone by the next run) and their
        temporary files, also when the disk refuses every further byte."""
        for shard in self._open.values():
            _drop_file(shard)
        self._open.clear()
        self._pending.clear()
        self._discard_all_staged()

    def _discard_all_staged(self) -> None:
        with self._staged_lock:
            paths, self._staged = self._staged, set()
        for path in paths:
            path.unlink(missing_ok=True)

    def __enter__(self) -> Writer:
        self._in_with = True
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # Complete sessions are published, also on Ctrl-C or an error in a later session: a failed
        # add_session has already cut its samples off the shard (or given up the shard's sessions).
        self._in_with = False
        if self.atomic and exc_type is not None:  # a transaction that failed publishes nothing
            self.abort()
            self._drop_unlisted()
            self.release()
            return
        self.close()

    # -- samples --------------------------------------------------------------------------------------
    def _write_sample(self, shard: _OpenShard, sid: str, split: str, index: int, frame: Frame) -> dict:
        row = write_sample(shard.tar, shard.pos, sid, index, frame, _frame_fields())
        shard.pos += row.pop("_bytes")
        shard.samples += 1
        return {**row, "split": split, "shard": shard.name}

    def _shard(self, split: str) -> _OpenShard:
        if split not in self._open:
            n = next_index(self._names(), split)
            name = shard_name(split, n)
            tmp = self.root / shard_temp_name(split, n, self._temp)
            fh = open(tmp, "wb")  # noqa: SIM115 (owned by the shard; closed in _close_shard)
            tar = SampleTar(fh)
            self._open[split] = _OpenShard(name, tmp, fh, tar)
        return self._open[split]

    def _rewind(self, split: str, pos: int, samples: int) -> None:
        """Cut a failed session's samples off the open shard (or drop the shard if it is all there was)."""
        shard = self._open.pop(split)
        try:
            self._finish_file(shard)
            if pos == 0:
                shard.tmp.unlink(missing_ok=True)
                return
            with open(shard.tmp, "r+b") as fh:
                fh.truncate(pos)
        except BaseException:
            self._pending.pop(split, None)  # their samples are in a shard that cannot be cut: never published
            _drop_file(shard)
            raise
        # reopen for appending further sessions
        fh = open(shard.tmp, "ab")  # noqa: SIM115
        tar = SampleTar(fh)
        self._open[split] = _OpenShard(shard.name, shard.tmp, fh, tar, pos, samples, shard.sessions)

    @staticmethod
    def _finish_file(shard: _OpenShard) -> None:
        shard.tar.close()  # writes the end-of-archive blocks
        shard.fh.flush()
        os.fsync(shard.fh.fileno())
        shard.fh.close()

    def _close_shard(self, split: str) -> None:
        shard = self._open.pop(split)
        pending = self._pending.pop(split, [])
        try:
            self._finish_file(shard)
        except BaseException:  # e.g. a full disk: the shard and its sessions are given up, its file removed
            _drop_file(shard)
            raise
        if shard.samples == 0:
            shard.tmp.unlink(missing_ok=True)
            if not pending:
                return
        before = copy.deepcopy(self.manifest)
        try:
            final = self.root / shard.name
            if shard.samples:
                os.replace(shard.tmp, final)
                fsync_dir(final.parent)
                self.manifest["shards"].append({"name": shard.name, "split": split, "samples": shard.samples,
                                                "bytes": final.stat().st_size, "sha256": sha256_file(final),
                                                "sessions": list(shard.sessions)})
            self._publish(pending)
        except BaseException:
            self._unpublished(before, shard)
            raise

    def _unpublished(self, before: dict, shard: _OpenShard) -> None:
        """Publishing failed (a full disk, an I/O error): remove the files this publishing made that the
        manifest on disk does not list, and go back to that manifest (the one written, if the failure
        came after it was replaced)."""
        shard.tmp.unlink(missing_ok=True)
        # vtdata.store.files.atomic_write_bytes's temporary name, left behind when the manifest's write failed
        (self.root / f".{MANIFEST}.tmp-{os.getpid()}").unlink(missing_ok=True)
        try:  # a remote store's truth is its manifest there (its PUT may have landed before the failure)
            on_disk = load_manifest(self.url or self.root) or before
        except Exception:  # noqa: BLE001 (unreadable now: what this writer last published is what holds)
            on_disk = before
        listed = {e["name"] for e in (*on_disk["shards"], *on_disk["tables"])}
        for name in {shard.name, *(e["name"] for e in (*self.manifest["shards"], *self.manifest["tables"]))} - listed:
            (self.root / name).unlink(missing_ok=True)  # names come from the manifest's counts: none is listed
        self.manifest = on_disk

    # -- tables and manifest ------------------------------------------------------------------------------
    def _names(self) -> set[str]:
        """The names this writer must not reuse: the manifest's and (a transaction's) the stored one's."""
        return {e["name"] for e in (*self.manifest["shards"], *self.manifest["tables"])} | self._stored

    def _publish(self, pending: list[_Pending]) -> None:
        names = self._names()
        n = max(next_index(names, kind) for kind in ("sessions", "frames", "streams"))
        self._write_table("sessions", n, [p.row for p in pending])
        self._write_table("frames", n, [p.frames for p in pending])
        streams = [p.streams for p in pending if p.streams is not None and p.streams.num_rows]
        if streams:
            self._write_table("streams", n, streams)
        self.manifest["sessions"].extend(p.session["session_id"] for p in pending)
        counts = self.manifest.setdefault("counts", {})
        counts["sessions"] = len(self.manifest["sessions"])
        counts["frames"] = counts.get("frames", 0) + sum(p.frames.num_rows for p in pending)
        self.manifest["schema_version"] = SCHEMA_VERSION  # parts of earlier versions stay readable as they are
        validate_manifest(self.manifest, source=str(self.root / MANIFEST))
        if self.atomic:  # a transaction publishes at close; a remote one uploads its parts as they come
            if self._on_publish is not None:
                self._on_publish.upload_parts(self.manifest)
        else:
            self._write_manifest()
        for p in pending:
            if isinstance(p.streams, StagedTable):
                self.discard_staged(p.streams)

    def _write_manifest(self) -> None:
        if self._on_publish is not None:  # a remote store: its parts, then its manifest, uploaded first
            self._on_publish(self.manifest)
        atomic_write_json(self.root / MANIFEST, self.manifest)

    def _commit(self) -> None:
        """A transaction's one publishing, then the removal of the files it retired (a kill in between
        leaves them unlisted: the new store is whole)."""
        self.manifest["counts"] = {**self.manifest.get("counts", {}), "sessions": len(self.manifest["sessions"])}
        self.manifest["schema_version"] = SCHEMA_VERSION
        validate_manifest(self.manifest, source=str(self.root / MANIFEST))
        fault("before-commit")
        self._write_manifest()
        fault("after-commit")
        listed = {e["name"] for e in (*self.manifest["shards"], *self.manifest["tables"])}
        retired, self._stored = self._stored - listed, listed
        for name in sorted(retired):
            if self.url:
                remote_remove(remote_join(self.url, name))
            else:
                (self.root / name).unlink(missing_ok=True)

    def _drop_unlisted(self) -> None:
        """A failed transaction: remove the files it wrote (listed in its manifest, not in the stored one)."""
        for name in self._names() - self._stored:
            (self.root / name).unlink(missing_ok=True)
            if self.url:
                with contextlib.suppress(OSError):
                    remote_remove(remote_join(self.url, name))

    def _write_table(self, kind: str, n: int, tables: list[pa.Table | StagedTable]) -> None:
        self.manifest["tables"].append(write_part(self.root, kind, n, tables, self._temp))


def _drop_file(shard: _OpenShard) -> None:
    """Close a shard's temporary file without writing what is still buffered (a full disk refuses it
    again) and delete it."""
    with contextlib.suppress(OSError):  # a buffered writer whose raw file is closed closes without flushing
        getattr(shard.fh, "raw", shard.fh).close()
    shard.tmp.unlink(missing_ok=True)
