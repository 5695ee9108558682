"""MCAP files: our own record walk (bounded allocations, CRC-checked chunks, truncation recovery).

Why not ``make_reader``: on a file cut by a recorder crash it fails or reads garbage, and the stream
reader turns a short read into a short record instead of an error. We frame records ourselves
against the file size (:mod:`.mcap_recover`: resynchronised by an intact summary's chunk index), parse
them with ``mcap.records``, decompress each chunk and check its uncompressed CRC, and skip (and count)
what is damaged; a summary that fails its CRC is not used, and a summary's Schema or Channel record
that differs from the CRC-checked copy inside a chunk gives way to it. Damage worked around sets
``stats.repaired``, a file without a footer ``stats.truncated``. Decoding: mcap_ros2 for cdr/ros2msg channels,
mcap_ros1 for ros1 channels, ``json`` for JSON channels, mcap_protobuf for protobuf channels.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import io
import json
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, Message, MessageIndex, Schema

from vtdata.readers.fastcdr import fast_decoder, same_message
from vtdata.readers.mcap_recover import (
    GARBLED,
    MAGIC,
    SKIP,
    WANTED,
    Damage,
    Frame,
    chunk_index,
    disagreements,
    footer,
    message,
    stream,
    summary_crc_mismatch,
    walk,
)
from vtdata.readers.source import RawMessage, ReadStats, Source, SourceError
from vtdata.readers.stamps import first_field_is_header, stamp_reader
from vtdata.rosmsg import normalize_type


@dataclass
class McapInfo:
    """Topics, counts and time range of one MCAP file (from its summary, or from a scan)."""

    topics: dict[str, str] = field(default_factory=dict)
    encodings: dict[str, str] = field(default_factory=dict)  # topic -> message encoding
    counts: dict[str, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    from_summary: bool = False


def _checked_once(fast: Callable[[Any], Any], slow: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """The hand decoder, once its first message decodes exactly as rosbags decodes it (else rosbags)."""
    state: dict[str, Callable[[Any], Any]] = {}

    def decode(data: Any) -> Any:
        fn = state.get("fn")
        if fn is fast:
            try:
                return fast(data)
            except (ValueError, IndexError, struct.error, UnicodeDecodeError):
                return slow(data)  # bytes the hand decoder does not take (rosbags raises if they are bad)
        if fn is not None:
            return fn(data)
        ref = slow(data)
        try:
            ok = same_message(fast(data), ref)
        except (ValueError, IndexError, struct.error, UnicodeDecodeError):
            ok = False
        state["fn"] = fast if ok else slow
        return ref

    return decode


def _bytes_first(fn: Callable[[bytes], Any]) -> Callable[[Any], Any]:
    return lambda data: fn(bytes(data))


@functools.lru_cache(maxsize=256)
def _cdr_typestore(name: str, schema: bytes) -> Any:
    """A rosbags typestore for one schema text, shared by every file that carries the same text: building
    one and generating its deserialisers took ~0.1 s, paid again for every session of a run."""
    try:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        store = get_typestore(Stores.EMPTY)  # one per schema text: files may define a type differently
        store.register(get_types_from_msg(schema.decode(), name))
    except Exception:  # noqa: BLE001 (schemas rosbags cannot parse fall back to mcap_ros2)
        return None
    return store


class McapFile:
    """One MCAP file. ``messages`` walks it start to end; damage goes into ``stats``."""

    def __init__(self, path: Path, stats: ReadStats):
        self.path = Path(path)
        self.stats = stats
        self.size = self.path.stat().st_size
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        self._decoders: dict[int, Callable[[bytes], Any] | None] = {}
        self._peeks: dict[int, Callable[[bytes], int] | None] = {}
        self._factories: list[Any] | None = None
        self.chunk_index: dict[int, ChunkIndex] = {}  # {start: entry} of the chunks an intact summary lists
        self.data_limit: int | None = None  # where an intact summary starts
        self.damage = Damage(self.path, stats)
        self._summary_ids: set[tuple[str, int]] = set()  # ("schema" | "channel", id) still the summary's copy
        self._suspect: Any = None  # a summary that fails its CRC, compared with the chunks' records by a scan
        with open(self.path, "rb") as fh:
            head = fh.read(8)
        if head != MAGIC:
            raise SourceError(f"{self.path}: not an MCAP file (starts with {head[:8]!r}, expected {MAGIC!r})")

    # -- summary ------------------------------------------------------------------------------------
    def summary_info(self) -> McapInfo | None:
        """Counts from the summary section, or None when the file has no usable footer/statistics or its
        summary fails its CRC (then a scan compares the summary's schemas and channels with the chunks')."""
        if self.size < 2 * len(MAGIC) + 9:
            return None
        with open(self.path, "rb") as fh:
            fh.seek(-len(MAGIC), io.SEEK_END)
            if fh.read(len(MAGIC)) != MAGIC:
                return None
            foot = footer(fh, self.size)
            bad = None if foot is None else summary_crc_mismatch(fh, self.size, foot)
            fails = "" if bad is None else f"fails its CRC (stored {bad[0]:#010x}, computed {bad[1]:#010x})"
            try:
                from mcap.reader import make_reader

                fh.seek(0)
                summary = make_reader(fh).get_summary()
            except Exception as exc:  # noqa: BLE001 (a damaged summary fails in many ways)
                if bad is None:
                    self.stats.warn(f"{self.path}: the MCAP summary is unreadable ({type(exc).__name__}: {exc}); counts come from a scan")
                else:
                    self.damage.repair(f"{self.path}: the MCAP summary section {fails} and is unreadable ({type(exc).__name__}: "
                                       f"{exc}); topics, schemas and counts come from a scan of the chunks")
                return None
        if summary is None or foot is None:
            return None
        if bad is not None:
            self._suspect = summary
            self.damage.repair(f"{self.path}: the MCAP summary section {fails}; it is not used: topics, schemas and counts "
                               "come from a scan of the chunks")
            return None
        self.data_limit = foot.summary_start
        self.chunk_index, why = chunk_index(summary.chunk_indexes, foot.summary_start)
        if why:
            self.stats.warn(f"{self.path}: the MCAP summary's {why}; it is not used to resynchronise after damage")
        if summary.statistics is None:
            return None
        self._summary_ids = {("schema", i) for i in summary.schemas} | {("channel", i) for i in summary.channels}
        info = McapInfo(from_summary=True)
        self.schemas.update(summary.schemas)
        for cid, ch in summary.channels.items():
            self.channels[cid] = ch
            info.topics[ch.topic] = self.type_of(ch)
            info.encodings[ch.topic] = ch.message_encoding
            info.counts.setdefault(ch.topic, 0)
        for cid, n in summary.statistics.channel_message_counts.items():
            ch = summary.channels.get(cid)
            if ch is not None:
                info.counts[ch.topic] += n
        if summary.statistics.message_count:
            info.start_ns = summary.statistics.message_start_time
            info.end_ns = summary.statistics.message_end_time
        return info

    def scan_info(self) -> McapInfo:
        """Topics and counts by walking the file (no decoding)."""
        info = McapInfo()
        for raw in self.messages(None):
            info.counts[raw.topic] = info.counts.get(raw.topic, 0) + 1
            info.start_ns = raw.log_ns if info.start_ns is None else min(info.start_ns, raw.log_ns)
            info.end_ns = raw.log_ns if info.end_ns is None else max(info.end_ns, raw.log_ns)
        for ch in self.channels.values():
            info.topics[ch.topic] = self.type_of(ch)
            info.encodings[ch.topic] = ch.message_encoding
            info.counts.setdefault(ch.topic, 0)
        if self._suspect is not None:
            for text in disagreements(self._suspect, self.schemas, self.channels):
                self.damage.repair(f"{self.path}: in the MCAP summary that fails its CRC, {text}; the chunks' records are used")
            self._suspect = None
        return info

    def type_of(self, ch: Channel) -> str:
        schema = self.schemas.get(ch.schema_id)
        return normalize_type(schema.name) if schema is not None and schema.name else f"({ch.message_encoding})"

    # -- decoding -----------------------------------------------------------------------------------
    def decodable(self, ch: Channel) -> bool:
        return self._decoder(ch) is not None

    def _rosbags_cdr_decoder(self, ch: Channel) -> Callable[[bytes], Any] | None:
        """CDR with a ros2msg schema through rosbags' generated deserialisers: a few times faster than
        mcap_ros2's per-element reads on arrays (JointState, tactile). None when rosbags cannot parse
        the schema, and mcap_ros2 decodes instead."""
        schema = self.schemas.get(ch.schema_id)
        if ch.message_encoding != "cdr" or schema is None or schema.encoding != "ros2msg" or not schema.name:
            return None
        name = normalize_type(schema.name)
        store = _cdr_typestore(name, bytes(schema.data))
        if store is None:
            return None
        slow = functools.partial(store.deserialize_cdr, typename=name)
        fast = fast_decoder(name, schema.data.decode("utf-8", "replace"))
        return slow if fast is None else _checked_once(fast, slow)

    def _decoder(self, ch: Channel) -> Callable[[bytes], Any] | None:
        if ch.id in self._decoders:
            return self._decoders[ch.id]
        fn: Callable[[bytes], Any] | None = None
        if ch.message_encoding == "json":
            fn = _bytes_first(json.loads)
        elif (fn := self._rosbags_cdr_decoder(ch)) is not None:
            pass
        else:
            if self._factories is None:
                from mcap_ros1.decoder import DecoderFactory as Ros1Factory
                from mcap_ros2.decoder import DecoderFactory as Ros2Factory

                self._factories = [Ros2Factory(), Ros1Factory()]
                try:  # protobuf channels (Foxglove's schemas, written without ROS)
                    from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory

                    self._factories.append(ProtobufFactory())
                except ImportError:
                    pass
            schema = self.schemas.get(ch.schema_id)
            for factory in self._factories:
                try:
                    # mcap_ros2's vendored parser prints its errors; they reach the warnings instead
                    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
                        fn = factory.decoder_for(ch.message_encoding, schema)
                except Exception as exc:  # noqa: BLE001 (schema text the generators cannot parse)
                    self.stats.warn(f"{self.path}: schema of {ch.topic} ({self.type_of(ch)}) cannot be parsed: {exc}")
                    fn = None
                    break
                if fn is not None:
                    fn = _bytes_first(fn)  # mcap_ros1/ros2 decoders take bytes; records hold views of the chunk
                    break
        self._decoders[ch.id] = fn
        return fn

    def _raw(self, msg: Message) -> RawMessage | None:
        ch = self.channels.get(msg.channel_id)
        if ch is None:
            self.stats.undecodable += 1
            self.stats.warn(f"{self.path}: message on unknown channel id {msg.channel_id}; skipped")
            return None
        data = msg.data

        def decode(ch: Channel = ch) -> Any:
            fn = self._decoder(ch)
            if fn is None:
                raise SourceError(
                    f"no decoder for message encoding {ch.message_encoding!r} (schema {self.type_of(ch)}); "
                    "expected cdr with ros2msg, ros1 with ros1msg, or json"
                )
            return fn(data)

        peek = self._stamp_peek(ch)
        return RawMessage(ch.topic, int(msg.log_time), decode, None if peek is None else functools.partial(peek, data))

    def _stamp_peek(self, ch: Channel) -> Callable[[bytes], int] | None:
        if ch.id not in self._peeks:
            schema = self.schemas.get(ch.schema_id)
            ok = schema is not None and schema.encoding in ("ros2msg", "ros1msg") and first_field_is_header(
                schema.data.decode("utf-8", "replace"))
            self._peeks[ch.id] = stamp_reader(ch.message_encoding) if ok else None
        return self._peeks[ch.id]

    # -- the walk -----------------------------------------------------------------------------------
    def _learn(self, rec: Schema | Channel, at: int, verified: bool) -> None:
        """A Schema or Channel record met in the walk; a replaced copy's decoders are dropped."""
        if self.damage.learn(rec, at, verified, self.schemas, self.channels, self._summary_ids):
            for cid, ch in self.channels.items():
                if cid == rec.id if isinstance(rec, Channel) else ch.schema_id == rec.id:
                    self._decoders.pop(cid, None)
                    self._peeks.pop(cid, None)

    def messages(self, topics: set[str] | None) -> Iterator[RawMessage]:
        """Every complete, intact message of ``topics`` (None: all) in file order."""
        stats, damage = self.stats, self.damage
        damage.replay()
        state: dict = {}
        recovered = 0
        lost: list[int] | None = None  # [offset, messages] of a skipped chunk, its message index records following
        unknown: Frame | None = None  # a record of unknown opcode: a chunk with a damaged opcode if message indexes follow
        with open(self.path, "rb") as fh:
            for fr in walk(fh, self.size, self.path, self.chunk_index, self.data_limit, state):
                got, at = None, fr.at
                if fr.opcode == Opcode.MESSAGE_INDEX:
                    if unknown is not None:
                        at = unknown.at
                        got = damage.chunk(unknown._replace(opcode=Opcode.CHUNK, note=(
                            f"its opcode byte is {unknown.opcode:#04x}, not a chunk's {int(Opcode.CHUNK):#04x}, and message "
                            "index records follow it; read as a chunk")), self.channels, topics)
                        lost, unknown = (None if got else [unknown.at, 0]), None
                    if lost is not None:
                        try:
                            n = len(MessageIndex.read(stream(fr.body)).records)
                        except GARBLED:
                            n = 0
                        stats.messages_lost += n
                        lost[1] += n
                    if got is None:
                        continue
                else:
                    damage.lost(lost)
                    lost, unknown = None, None
                    if fr.opcode == SKIP:
                        damage.skipped(fr)
                        continue
                    if fr.opcode not in WANTED:
                        unknown = fr
                        continue
                    if fr.opcode == Opcode.CHUNK:
                        if (got := damage.chunk(fr, self.channels, topics, self.chunk_index.get(fr.at))) is None:
                            lost = [fr.at, 0]
                            continue
                    else:
                        try:
                            got = ([message(fr.body)] if fr.opcode == Opcode.MESSAGE else
                                   [(Channel if fr.opcode == Opcode.CHANNEL else Schema).read(stream(fr.body))]), False
                        except GARBLED as exc:
                            stats.warn(f"{self.path}: record at byte {fr.at} is garbled ({exc}); skipped")
                            continue
                records, verified = got
                for rec in records:
                    if isinstance(rec, Message):
                        ch = self.channels.get(rec.channel_id)
                        if topics is not None and (ch is None or ch.topic not in topics):
                            continue
                        raw = self._raw(rec)
                        if raw is not None:
                            recovered += 1
                            yield raw
                    else:
                        self._learn(rec, at, verified)
        damage.lost(lost)
        damage.ended(state, recovered, topics)


class McapSource(Source):
    """A single MCAP file (ROS2 CDR, ROS1 or JSON channels)."""

    format = "mcap"

    def __init__(self, path: Path):
        super().__init__(path)
        self._file = McapFile(self.path, self.stats)
        info = self._file.summary_info()
        base = None
        if info is None:
            if not self._file.damage.repairs:  # (else: the summary fails its CRC, and says so)
                self.stats.warn(f"{self.path}: no summary section; topics and counts come from a scan of the file")
            base = copy.deepcopy(self.stats)  # what a read re-derives (truncation, skipped chunks) stays out
            info = self._file.scan_info()
            if self.stats.truncated and not sum(info.counts.values()):
                raise SourceError(f"{self.path}: MCAP file is truncated before its first complete message ({self._file.size} bytes)")
        self.topics, self.counts = info.topics, info.counts
        self.start_ns, self.end_ns = info.start_ns, info.end_ns
        for text in check_decodable(self.path, self._file, info):
            self.stats.warn(text)
            if base is not None:
                base.warn(text)
        self._opened(base)

    def _messages(self, topics: set[str] | None) -> Iterator[RawMessage]:
        return self._file.messages(topics)


SUPPORTED_ENCODINGS = ("cdr", "ros1", "json")


def check_decodable(path: Path, file: McapFile, info: McapInfo) -> list[str]:
    """Warnings for topics no decoder reads. A recording where every topic with messages has an
    unsupported message encoding (not a schema we fail to parse) is refused."""
    bad, unsupported = {}, set()
    for ch in file.channels.values():
        if info.counts.get(ch.topic) and not file.decodable(ch):
            bad[ch.topic] = ch.message_encoding
            if ch.message_encoding not in SUPPORTED_ENCODINGS:
                unsupported.add(ch.topic)
    if not bad:
        return []
    desc = ", ".join(f"{t} (encoding {e!r})" for t, e in sorted(bad.items()))
    if len(unsupported) == sum(1 for n in info.counts.values() if n):
        raise SourceError(
            f"{path}: no topic can be decoded: {desc}; expected message encoding cdr (ros2msg schemas), ros1 (ros1msg) or json"
        )
    return [f"{path}: messages of {desc} cannot be decoded and will count as undecodable"]
