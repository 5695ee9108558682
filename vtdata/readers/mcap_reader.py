"""MCAP files: our own record walk (bounded allocations, CRC-checked chunks, truncation recovery).

Why not ``make_reader``: on a file cut by a recorder crash it fails or reads garbage, and the stream
reader turns a short read into a short record instead of an error. We frame records ourselves
against the file size, parse them with ``mcap.records``, decompress each chunk and check its
uncompressed CRC, and skip (and count) what is damaged. Decoding: mcap_ros2 for cdr/ros2msg channels,
mcap_ros1 for ros1 channels, ``json`` for JSON channels.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import io
import json
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, MessageIndex, Schema

from vtdata.readers.fastcdr import fast_decoder, same_message
from vtdata.readers.source import MAX_RECORD_BYTES, RawMessage, ReadStats, Source, SourceError
from vtdata.readers.stamps import first_field_is_header, stamp_reader
from vtdata.rosmsg import normalize_type

MAGIC = b"\x89MCAP0\r\n"
_HEAD = struct.Struct("<BQ")
_WANTED = {Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK, Opcode.MESSAGE_INDEX}


class _BadChunk(Exception):
    pass


def _stream(body: bytes | memoryview) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def _too_big(path: Path, what: str, size: int) -> SourceError:
    return SourceError(f"{path}: {what} of {size} bytes exceeds the reader's limit of {MAX_RECORD_BYTES} bytes; refusing to allocate it")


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


_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time; then the data


def _message(body: memoryview) -> Message:
    """A Message record (mcap's own ``Message.read`` reads field by field through a stream object: a
    fifth of pass 1 on a 200 Hz tactile recording)."""
    if len(body) < _MESSAGE_HEAD.size:
        raise ValueError(f"message record of {len(body)} bytes, expected at least {_MESSAGE_HEAD.size}")
    channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(body, 0)
    return Message(channel_id=channel_id, log_time=log_time, data=body[_MESSAGE_HEAD.size :],
                   publish_time=publish_time, sequence=sequence)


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
        with open(self.path, "rb") as fh:
            head = fh.read(8)
        if head != MAGIC:
            raise SourceError(f"{self.path}: not an MCAP file (starts with {head[:8]!r}, expected {MAGIC!r})")

    # -- summary ------------------------------------------------------------------------------------
    def summary_info(self) -> McapInfo | None:
        """Counts from the summary section, or None when the file has no usable footer/statistics."""
        if self.size < 2 * len(MAGIC) + 9:
            return None
        with open(self.path, "rb") as fh:
            fh.seek(-len(MAGIC), io.SEEK_END)
            if fh.read(len(MAGIC)) != MAGIC:
                return None
            try:
                from mcap.reader import make_reader

                fh.seek(0)
                summary = make_reader(fh).get_summary()
            except Exception as exc:  # noqa: BLE001 (a damaged summary fails in many ways)
                self.stats.warn(f"{self.path}: the MCAP summary is unreadable ({type(exc).__name__}: {exc}); counts come from a scan")
                return None
        if summary is None or summary.statistics is None:
            return None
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
    def _frames(self, fh: io.BufferedReader, state: dict) -> Iterator[tuple[int, int, bytes]]:
        """(offset, opcode, body) of the top-level records we use; sets state['end'] on how it ended."""
        pos = len(MAGIC)
        fh.seek(pos)
        while True:
            head = fh.read(_HEAD.size)
            if len(head) < _HEAD.size:
                state.update(end="cut" if head else "eof", at=pos)
                return
            opcode, length = _HEAD.unpack(head)
            if pos + _HEAD.size + length > self.size:
                state.update(end="cut", at=pos)
                return
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                state.update(end="ok", at=pos)
                return
            if opcode in _WANTED:
                if length > MAX_RECORD_BYTES:
                    raise _too_big(self.path, f"record at byte {pos} ({Opcode(opcode).name})", length)
                body = fh.read(length)
                yield pos, opcode, body
            else:
                fh.seek(length, io.SEEK_CUR)
            pos += _HEAD.size + length

    def _chunk_records(self, chunk: Chunk, at: int, topics: set[str] | None = None) -> list[Schema | Channel | Message]:
        """Records of a CRC-checked chunk. Messages of known channels outside ``topics`` are skipped by their
        channel id before any parsing (most of a chunk is the other streams' messages)."""
        if chunk.uncompressed_size > MAX_RECORD_BYTES:
            raise _too_big(self.path, f"chunk at byte {at} (uncompressed)", chunk.uncompressed_size)
        try:
            if chunk.compression == "zstd":
                import zstandard

                data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
            elif chunk.compression == "lz4":
                import lz4.frame

                data = lz4.frame.decompress(chunk.data)
            elif chunk.compression == "":
                data = chunk.data
            else:
                raise _BadChunk(f"unsupported chunk compression {chunk.compression!r}")
        except _BadChunk:
            raise
        except Exception as exc:  # noqa: BLE001 (zstd/lz4 errors on corrupt data)
            raise _BadChunk(f"decompression failed ({type(exc).__name__}: {exc})") from exc
        if len(data) != chunk.uncompressed_size:
            raise _BadChunk(f"decompressed to {len(data)} bytes, expected {chunk.uncompressed_size}")
        if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
            raise _BadChunk(f"CRC mismatch (stored {chunk.uncompressed_crc:#010x}, computed {zlib.crc32(data):#010x})")
        out: list[Schema | Channel | Message] = []
        view, pos = memoryview(data), 0
        try:
            while pos < len(view):
                opcode, length = _HEAD.unpack_from(view, pos)
                body = view[pos + _HEAD.size : pos + _HEAD.size + length]
                if len(body) != length:
                    raise _BadChunk(f"record at chunk offset {pos} runs past the chunk end")
                if opcode == Opcode.MESSAGE:
                    if topics is not None and length >= 2:
                        ch = self.channels.get(body[0] | body[1] << 8)
                        if ch is not None and ch.topic not in topics:
                            pos += _HEAD.size + length
                            continue
                    out.append(_message(body))
                elif opcode == Opcode.CHANNEL:
                    out.append(Channel.read(_stream(body)))
                elif opcode == Opcode.SCHEMA:
                    out.append(Schema.read(_stream(body)))
                pos += _HEAD.size + length
        except (struct.error, UnicodeDecodeError, ValueError, McapError) as exc:
            raise _BadChunk(f"records inside the chunk are garbled ({exc})") from exc
        return out

    def messages(self, topics: set[str] | None) -> Iterator[RawMessage]:
        """Every complete, intact message of ``topics`` (None: all) in file order."""
        stats = self.stats
        state: dict = {}
        recovered = 0
        lost_pending: int | None = None  # counting the message index records after a skipped chunk
        with open(self.path, "rb") as fh:
            for at, opcode, body in self._frames(fh, state):
                if opcode == Opcode.MESSAGE_INDEX:
                    if lost_pending is not None:
                        try:
                            n = len(MessageIndex.read(_stream(body)).records)
                        except (struct.error, ValueError, McapError):
                            n = 0
                        stats.messages_lost += n
                        lost_pending += n
                    continue
                if lost_pending == 0:
                    stats.warn(f"{self.path}: the skipped chunk has no message index; how many messages it held is unknown")
                lost_pending = None
                try:
                    if opcode == Opcode.CHUNK:
                        try:
                            records = self._chunk_records(Chunk.read(_stream(body)), at, topics)
                        except _BadChunk as exc:
                            stats.chunks_skipped += 1
                            stats.warn(f"{self.path}: chunk at byte {at} is damaged: {exc}; skipped")
                            lost_pending = 0
                            continue
                    elif opcode == Opcode.MESSAGE:
                        records = [_message(body)]
                    elif opcode == Opcode.CHANNEL:
                        records = [Channel.read(_stream(body))]
                    else:
                        records = [Schema.read(_stream(body))]
                except (struct.error, UnicodeDecodeError, ValueError, McapError) as exc:
                    stats.warn(f"{self.path}: record at byte {at} is garbled ({exc}); skipped")
                    continue
                for rec in records:
                    if isinstance(rec, Message):
                        ch = self.channels.get(rec.channel_id)
                        if topics is not None and (ch is None or ch.topic not in topics):
                            continue
                        raw = self._raw(rec)
                        if raw is not None:
                            recovered += 1
                            yield raw
                    elif isinstance(rec, Channel):
                        self.channels[rec.id] = rec
                    else:
                        self.schemas[rec.id] = rec
        if lost_pending == 0:
            stats.warn(f"{self.path}: the skipped chunk has no message index; how many messages it held is unknown")
        if state.get("end") != "ok":
            stats.truncated = True
            where = "inside a record" if state.get("end") == "cut" else "at a record boundary"
            # ``recovered`` counts the messages of the topics this read asked for (ingest's camera pass asks
            # for two of them), not the file's: say which, so it is not mistaken for probe's count of all
            what = "on all topics" if topics is None else f"on the {len(topics)} topic{'s' if len(topics) != 1 else ''} read ({', '.join(sorted(topics))})"
            stats.warn(
                f"{self.path}: the recording ends at byte {state.get('at')} {where}, without a footer "
                f"(truncated, e.g. by a recorder crash); recovered {recovered} complete messages {what} before the cut"
            )


class McapSource(Source):
    """A single MCAP file (ROS2 CDR, ROS1 or JSON channels)."""

    format = "mcap"

    def __init__(self, path: Path):
        super().__init__(path)
        self._file = McapFile(self.path, self.stats)
        info = self._file.summary_info()
        base = None
        if info is None:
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
