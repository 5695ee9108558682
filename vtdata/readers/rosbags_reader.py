"""rosbag2 folders and storage files, through rosbags (ROS1 bags: :mod:`.ros1_reader`).

rosbag2: we never trust metadata.yaml for what to read. rosbags' directory reader matches metadata
topics to storage connections by QoS and serialization format too, and silently yields nothing when
they disagree; so every storage file is opened directly (rosbags' sqlite3 storage reader, our MCAP
walk for .mcap files), metadata.yaml is only cross-checked, and any disagreement is reported and
marked ``repaired``. Split bags are merged in time order.

Compression is found from the files, not from metadata.yaml: a ``*.db3.zstd`` / ``*.mcap.zstd`` storage file
is zstd per file (decompressed to a temporary file), and a sqlite3 payload that starts with the zstd frame
magic is zstd per message (decompressed, bounded by :data:`~vtdata.readers.rosbag2_files.MAX_UNZSTD_BYTES`, before CDR decoding). A CDR
payload cannot start with that magic (its encapsulation header starts with a zero byte).
"""

from __future__ import annotations

import contextlib
import functools
import heapq
import re
import shutil
import tempfile
import weakref
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vtdata.readers import rosbag2_files as bagfiles
from vtdata.readers.mcap_reader import McapFile
from vtdata.readers.ros1_reader import starts_with_header
from vtdata.readers.sniff import STORAGE_SUFFIXES, ZSTD_MAGIC, sniff
from vtdata.readers.source import MAX_RECORD_BYTES, RawMessage, ReadStats, Source, SourceError
from vtdata.readers.stamps import cdr_stamp
from vtdata.rosmsg import ROS2, normalize_type, typestore

# -- rosbag2 -----------------------------------------------------------------------------------------


@dataclass
class _Topic:
    msgtype: str
    fmt: str
    qos: Any = None
    count: int = 0


@dataclass
class _Storage:
    """One storage file: ``path`` is the file as stored, ``read_path`` what we open (decompressed)."""

    path: Path
    read_path: Path
    kind: str  # "sqlite3" | "mcap"
    topics: dict[str, _Topic] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    mcap: McapFile | None = None
    msgdefs: dict[str, tuple[str, str]] = field(default_factory=dict)  # msgtype -> (format, text)
    payloads: str = ""  # sqlite3: "zstd" when the first messages are zstd frames, "plain", "" when none were seen


def _split_index(p: Path) -> tuple[int, str]:
    m = re.search(r"_(\d+)\.(db3|mcap)", p.name)
    return (int(m.group(1)) if m else 0, p.name)


def _qos(text: Any) -> Any:
    from rosbags.rosbag2.metadata import parse_qos

    try:
        return parse_qos(text or [])
    except Exception:  # noqa: BLE001 (unparseable QoS is compared as text)
        return str(text).strip()


class Rosbag2Source(Source):
    """A rosbag2 folder (sqlite3 or mcap storage, split or not, with or without metadata.yaml) or one
    bare .db3 storage file. ``compression`` says what was found: "none", or e.g. "zstd per message
    (detected; no metadata.yaml)"."""

    def __init__(self, path: Path):
        super().__init__(path)
        self._base = ReadStats()
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._cleanup: Any = None
        self._meta_mode = ""  # compression_mode in metadata.yaml ("file", "message"; "" for none)
        meta = self._load_metadata()
        self._storages = [self._open_storage(p, meta) for p in self._storage_paths(meta)]
        self.compression = self._compression(meta)
        kinds = {s.kind for s in self._storages}
        self.format = "ros2-mcap" if kinds == {"mcap"} else "ros2-sqlite3"
        merged: dict[str, _Topic] = {}
        for s in self._storages:
            for name, t in s.topics.items():
                m = merged.setdefault(name, _Topic(t.msgtype, t.fmt, t.qos))
                m.count += t.count
            if s.start_ns is not None:
                self.start_ns = s.start_ns if self.start_ns is None else min(self.start_ns, s.start_ns)
                self.end_ns = s.end_ns if self.end_ns is None else max(self.end_ns or 0, s.end_ns or 0)
        self.topics = {n: normalize_type(t.msgtype) for n, t in merged.items()}
        self.counts = {n: t.count for n, t in merged.items()}
        if meta is not None:
            self._reconcile(meta, merged)
        bad = {n: t.fmt for n, t in merged.items() if t.fmt != "cdr" and t.count}
        if bad:
            desc = ", ".join(f"{n} ({f!r})" for n, f in sorted(bad.items()))
            if len(bad) == sum(1 for t in merged.values() if t.count):
                self.close()
                raise SourceError(f"{self.path}: the storage declares serialization formats that cannot be decoded: {desc}; expected cdr")
            self._note(f"{self.path}: messages of {desc} cannot be decoded (expected cdr) and will count as undecodable")
        self._typestore: Any = None
        self._opened(self._base)

    # -- opening ------------------------------------------------------------------------------------
    def _note(self, text: str, repaired: bool = False) -> None:
        """A finding of opening: goes into the stats now and into every read's baseline."""
        for stats in (self.stats, self._base):
            stats.warn(text)
            stats.repaired |= repaired

    def _load_metadata(self) -> dict | None:
        # Without metadata.yaml nothing is repaired: rosbag2 keeps topics, types and messages in the storage
        # itself (the .db3's tables, the MCAP's channels), which is what is read in any case.
        kind = "database" if self.path.suffix == ".db3" or any(self.path.glob("*.db3*")) else "storage file"
        if self.path.is_file():
            self._note(f"{self.path}: a bare rosbag2 storage file without metadata.yaml; topics and types were read from "
                       f"the {kind} itself")
            return None
        yaml_path = self.path / "metadata.yaml"
        if not yaml_path.is_file():
            self._note(f"{self.path}: no metadata.yaml; topics and types were read from the {kind} itself")
            return None
        try:
            doc = bagfiles.load_metadata_yaml(yaml_path)
            meta = doc["rosbag2_bagfile_information"]
            if not isinstance(meta, dict):
                raise TypeError("rosbag2_bagfile_information is not a mapping")
        except Exception as exc:  # noqa: BLE001 (YAML, encoding and shape errors)
            self._note(f"{yaml_path}: unreadable ({type(exc).__name__}: {exc}); the storage files are read directly", repaired=True)
            return None
        mode = str(meta.get("compression_mode") or "").lower()
        fmt = str(meta.get("compression_format") or "").lower()
        if mode and mode != "none":
            if fmt != "zstd":
                raise SourceError(f"{self.path}: compression format {fmt!r} ({mode} mode) is not supported, expected zstd")
            self._meta_mode = mode
        return meta

    def _storage_paths(self, meta: dict | None) -> list[Path]:
        if self.path.is_file():
            return [self.path]
        present = sorted((p for p in self.path.iterdir() if p.is_file() and p.name.endswith(STORAGE_SUFFIXES)), key=_split_index)
        if meta is None:
            paths = present
        else:
            listed = [self.path / Path(str(x)).name for x in meta.get("relative_file_paths") or []]
            missing = [p.name for p in listed if not p.is_file()]
            extra = [p for p in present if p not in listed]
            if missing:
                self._note(f"{self.path}: metadata.yaml lists storage files that are missing: {', '.join(missing)}", repaired=True)
            if extra:
                self._note(f"{self.path}: storage files not listed in metadata.yaml are read too: {', '.join(p.name for p in extra)}", repaired=True)
            paths = sorted([p for p in listed if p.is_file()] + extra, key=_split_index)
        if not paths:
            raise SourceError(f"{self.path}: rosbag2 folder without storage files (expected *.db3 or *.mcap)")
        if meta is None and len(paths) > 1:
            index = [_split_index(p)[0] for p in paths]
            gaps = sorted(set(range(index[0], index[-1] + 1)) - set(index))
            self._note(f"{self.path}: {len(paths)} storage files read as the splits of one recording, in the order of "
                       f"their _N index ({paths[0].name} .. {paths[-1].name})"
                       + (f"; split {', '.join(map(str, gaps))} missing" if gaps else ""))
        return paths

    def _compression(self, meta: dict | None) -> str:
        """What ``vtdata probe`` says of compression: found in the files, and whether metadata.yaml said so."""
        seen = {s.payloads for s in self._storages} - {""}
        if meta is not None and seen and (self._meta_mode == "message") != ("zstd" in seen):
            self._note(f"{self.path}: metadata.yaml says compression_mode {self._meta_mode or 'none'!r}, but the messages "
                       f"are {'zstd frames' if 'zstd' in seen else 'not compressed'}; each message is read as stored",
                       repaired=True)
        kinds = [k for k, on in (("file", any(s.path.name.endswith(".zstd") for s in self._storages)),
                                 ("message", "zstd" in seen or (not seen and self._meta_mode == "message"))) if on]
        if not kinds:
            return "none"
        found = "zstd per " + " and per ".join(kinds)
        if meta is None:
            return f"{found} (detected; no metadata.yaml)"
        if self._meta_mode in kinds:
            return f"{found} (metadata.yaml)"
        return f"{found} (detected; metadata.yaml says compression_mode {self._meta_mode or 'none'!r})"

    def _decompressed(self, path: Path) -> Path:
        import zstandard

        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="vtdata-bag-")
            self._cleanup = weakref.finalize(self, self._tmp.cleanup)
        out = Path(self._tmp.name) / path.name.removesuffix(".zstd")
        room, written = 0, 0
        try:
            with open(path, "rb") as src, zstandard.ZstdDecompressor().stream_reader(src) as reader, open(out, "wb") as dst:
                while block := reader.read(1 << 20):
                    if len(block) > room:  # free space is looked at every 256 MiB, not trusted from the file
                        room = shutil.disk_usage(self._tmp.name).free - bagfiles.MIN_FREE_AFTER_UNZSTD
                        if len(block) > room:
                            out.unlink(missing_ok=True)
                            raise SourceError(
                                f"{path}: decompressing it (zstd; {written} bytes so far) would leave less than "
                                f"{bagfiles.MIN_FREE_AFTER_UNZSTD >> 20} MiB free in {self._tmp.name}; refused")
                        room = min(room, 256 << 20)
                    dst.write(block)
                    room -= len(block)
                    written += len(block)
        except zstandard.ZstdError as exc:
            raise SourceError(f"{path}: zstd decompression failed ({exc})") from None
        return out

    def _open_storage(self, path: Path, meta: dict | None) -> _Storage:
        read_path = path
        if path.name.endswith(".zstd"):
            read_path = self._decompressed(path)
        kind = sniff(read_path)
        if kind == "sqlite3":
            storage = _Storage(path, read_path, "sqlite3")
            self._sqlite_info(storage)
        elif kind == "mcap":
            storage = _Storage(path, read_path, "mcap", mcap=McapFile(read_path, self.stats))
            self._mcap_info(storage)
        else:
            raise SourceError(f"{path}: storage file of kind {kind!r}, expected a sqlite3 (.db3) or MCAP file")
        return storage

    def _sqlite_info(self, s: _Storage) -> None:
        from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

        reader = Sqlite3Reader(s.read_path)
        try:
            reader.open()
        except Exception as exc:  # noqa: BLE001 (apsw and rosbags errors)
            raise SourceError(f"{s.path}: cannot be read as rosbag2 sqlite3 storage ({type(exc).__name__}: {exc})") from None
        try:
            for conn in reader.connections:
                t = s.topics.setdefault(conn.topic, _Topic(conn.msgtype, conn.ext.serialization_format, conn.ext.offered_qos_profiles))
                t.count += conn.msgcount
                if conn.msgdef.format.name != "NONE":
                    s.msgdefs[conn.msgtype] = (conn.msgdef.format.name, conn.msgdef.data)
            if reader.metadata.message_count:
                s.start_ns, s.end_ns = reader.metadata.start_time, reader.metadata.end_time - 1
        finally:
            reader.close()
        s.payloads = self._payload_kind(s)

    @staticmethod
    def _payload_kind(s: _Storage) -> str:
        """"zstd" when the first stored messages are zstd frames (rosbag2's per-message compression), "plain"
        when they are not, "" when there are none to look at (or the table cannot be read: the read says why)."""
        import apsw

        try:
            db = apsw.Connection(f"file:{s.read_path}?immutable=1", flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI)
            try:
                heads = [bytes(h or b"") for (h,) in db.execute("SELECT substr(data, 1, 4) FROM messages ORDER BY id LIMIT 8")]
            finally:
                db.close()
        except apsw.Error:
            return ""
        return "" if not heads else "zstd" if any(h == ZSTD_MAGIC for h in heads) else "plain"

    def _mcap_info(self, s: _Storage) -> None:
        assert s.mcap is not None
        info = s.mcap.summary_info() or s.mcap.scan_info()
        qos = {ch.topic: _qos(ch.metadata.get("offered_qos_profiles", "")) for ch in s.mcap.channels.values()}
        for name, msgtype in info.topics.items():
            s.topics[name] = _Topic(msgtype, info.encodings.get(name, ""), qos.get(name), info.counts.get(name, 0))
        s.start_ns, s.end_ns = info.start_ns, info.end_ns

    def _reconcile(self, meta: dict, merged: dict[str, _Topic]) -> None:
        """Compare metadata.yaml with what the storage files hold; the storage wins."""
        diffs = []
        declared = {}
        for entry in meta.get("topics_with_message_count") or []:
            tm = entry.get("topic_metadata") or {}
            declared[tm.get("name")] = (tm, int(entry.get("message_count") or 0))
        for name, (tm, count) in sorted(declared.items(), key=lambda kv: str(kv[0])):
            have = merged.get(name)
            if have is None:
                diffs.append(f"{name}: declared, not in storage")
                continue
            if normalize_type(str(tm.get("type", ""))) != normalize_type(have.msgtype):
                diffs.append(f"{name}: type {tm.get('type')!r} vs {have.msgtype!r}")
            if tm.get("serialization_format", "cdr") != have.fmt:
                diffs.append(f"{name}: serialization format {tm.get('serialization_format')!r} vs {have.fmt!r}")
            if count != have.count:
                diffs.append(f"{name}: {count} messages declared, {have.count} stored")
            if "offered_qos_profiles" in tm and have.qos is not None and _qos(tm["offered_qos_profiles"]) != have.qos:
                diffs.append(f"{name}: offered QoS differs")
        for name in sorted(set(merged) - set(declared)):
            diffs.append(f"{name}: stored, not declared")
        if diffs:
            self._note(
                f"{self.path}: metadata.yaml disagrees with the storage files ({'; '.join(diffs)}); "
                "counts and topics come from the storage files, read directly",
                repaired=True,
            )

    # -- reading ------------------------------------------------------------------------------------
    def files(self) -> list[Path]:
        return [s.path for s in self._storages]

    def _store(self) -> Any:
        """A type store: standard ROS2 + ours, overridden by the definitions the bag carries."""
        if self._typestore is None:
            from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

            types = dict(typestore(ROS2).fielddefs)
            for s in self._storages:
                for msgtype, (fmt, text) in s.msgdefs.items():
                    try:
                        types.update(get_types_from_msg(text, msgtype) if fmt == "MSG" else get_types_from_idl(text))
                    except Exception as exc:  # noqa: BLE001 (definition text rosbags cannot parse)
                        self.stats.warn(f"{s.path}: the stored definition of {msgtype} cannot be parsed ({exc})")
            store = get_typestore(Stores.EMPTY)
            store.register(types)
            self._typestore = store
        return self._typestore

    def _sqlite_messages(self, s: _Storage, topics: set[str] | None) -> Iterator[RawMessage]:
        import apsw

        db = apsw.Connection(f"file:{s.read_path}?immutable=1", flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI)
        try:
            ids = {tid: (name, typ) for tid, name, typ in db.execute("SELECT id, name, type FROM topics")
                   if topics is None or name in topics}
            if not ids:
                return
            store = self._store()
            heads = {tid: starts_with_header(store, typ) for tid, (_, typ) in ids.items()}
            query = (f"SELECT topic_id, timestamp, CASE WHEN length(data) <= {MAX_RECORD_BYTES} THEN data END, length(data) "
                     f"FROM messages WHERE topic_id IN ({','.join('?' * len(ids))}) ORDER BY id")
            rows, done = db.execute(query, tuple(ids)), 0
            while True:
                try:
                    tid, t, data, size = next(rows)
                except StopIteration:
                    break
                except apsw.Error as exc:  # a damaged database page: what follows is lost
                    expected = sum(s.topics[n].count for n, _ in ids.values() if n in s.topics)
                    self._stop_damaged(exc, expected - done, s.path)
                    break
                name, typ = ids[tid]
                if data is None and size:
                    raise SourceError(f"{s.path}: a message on {name} of {size} bytes exceeds the limit of {MAX_RECORD_BYTES}")
                done += 1
                data = bytes(data or b"")
                zst = data[:4] == ZSTD_MAGIC  # rosbag2's per-message compression, with or without metadata.yaml
                if zst:
                    declared = bagfiles.zstd_declared(data)
                    if declared > bagfiles.MAX_UNZSTD_BYTES:
                        raise SourceError(f"{s.path}: a message on {name} decompresses (zstd) to {declared} bytes, more "
                                          f"than the limit of {bagfiles.MAX_UNZSTD_BYTES}; refused")
                    if declared < 0:  # no declared size: decompressed here, so that the bound refuses the recording
                        with contextlib.suppress(ValueError):  # a damaged frame: counted as undecodable when decoded
                            data, zst = bagfiles.unzstd(data, bagfiles.MAX_UNZSTD_BYTES, f"{s.path}: a message on {name}"), False
                stamp = None if not heads[tid] else functools.partial(bagfiles.zstd_stamp if zst else cdr_stamp, data)
                yield RawMessage(name, int(t), functools.partial(self._decode_cdr, store, data, typ, zst, s.path), stamp)
        except apsw.Error as exc:
            raise SourceError(f"{s.path}: cannot be read as rosbag2 sqlite3 storage ({type(exc).__name__}: {exc})") from None
        finally:
            db.close()

    def _decode_cdr(self, store: Any, data: bytes, msgtype: str, zst: bool = False, where: Path | None = None) -> Any:
        if zst:
            data = bagfiles.unzstd(data, bagfiles.MAX_UNZSTD_BYTES, f"{where or self.path}: a {msgtype} message")
        if normalize_type(msgtype) not in store.types:
            raise SourceError(f"no definition of {msgtype} in the bag or the standard/vtdex types")
        return store.deserialize_cdr(data, normalize_type(msgtype))

    def _file_messages(self, s: _Storage, topics: set[str] | None) -> Iterator[RawMessage]:
        if s.kind == "sqlite3":
            return self._sqlite_messages(s, topics)
        assert s.mcap is not None
        s.mcap.stats = self.stats
        return s.mcap.messages(topics)

    def _messages(self, topics: set[str] | None) -> Iterator[RawMessage]:
        streams = [self._file_messages(s, topics) for s in self._storages]
        if len(streams) == 1:
            yield from streams[0]
        else:  # split bags: one time-ordered stream over all files
            yield from heapq.merge(*streams, key=lambda m: m.log_ns)

    def close(self) -> None:
        if self._cleanup is not None:
            self._cleanup()

