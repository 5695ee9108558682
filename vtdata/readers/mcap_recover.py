"""MCAP records out of damaged files: the framing walk, the chunks' contents, and what the summary vouches for.

The walk frames top-level records against the file size. Where the summary section is intact (its CRC
checks, or it has none), its chunk index (``ChunkIndex``: ``chunk_start_offset``, ``chunk_length``) says
where every chunk starts and how long it is. A chunk whose opcode or length field is damaged is then read
at the index's offset and length (and kept only where its CRC proves its contents), a record whose length
runs past the next indexed chunk is skipped up to that chunk, and an early DATA_END or FOOTER opcode does
not end the walk: one damaged byte costs at most one chunk, never the rest of the file. Without an index,
a record of unknown opcode that message index records follow is taken for a chunk with a damaged opcode.

Records are parsed with ``mcap.records``; chunks are decompressed here and their uncompressed CRC checked.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, Footer, Message, Schema

from vtdata.readers.source import MAX_RECORD_BYTES, ReadStats, SourceError

MAGIC = b"\x89MCAP0\r\n"
HEAD = struct.Struct("<BQ")
WANTED = {Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK, Opcode.MESSAGE_INDEX}
KNOWN = {int(op) for op in Opcode}
SKIP = -1  # a Frame's opcode for bytes skipped to resynchronise (its ``note`` says why)
_FOOTER_SIZE = HEAD.size + 8 + 8 + 4
#: what a record's parser raises on garbled bytes
GARBLED = (struct.error, UnicodeDecodeError, ValueError, OverflowError, McapError)


class BadChunk(Exception):
    pass


class Frame(NamedTuple):
    """One top-level record: its offset, opcode and body. ``note``: for a CHUNK read by the summary's chunk
    index, what is wrong with its framing; for SKIP, what was skipped. Unknown opcodes come with their body
    (when within the size limit), for a chunk whose opcode byte is damaged."""

    at: int
    opcode: int
    body: bytes
    note: str | None = None


def stream(body: bytes | memoryview) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def too_big(path: Path, what: str, size: int) -> SourceError:
    return SourceError(f"{path}: {what} of {size} bytes exceeds the reader's limit of {MAX_RECORD_BYTES} bytes; refusing to allocate it")


_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time; then the data


def message(body: memoryview | bytes) -> Message:
    """A Message record (mcap's own ``Message.read`` reads field by field through a stream object: a
    fifth of pass 1 on a 200 Hz tactile recording)."""
    if len(body) < _MESSAGE_HEAD.size:
        raise ValueError(f"message record of {len(body)} bytes, expected at least {_MESSAGE_HEAD.size}")
    channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(body, 0)
    return Message(channel_id=channel_id, log_time=log_time, data=body[_MESSAGE_HEAD.size :],
                   publish_time=publish_time, sequence=sequence)


def chunk_records(path: Path, chunk: Chunk, at: int, channels: dict[int, Channel],
                  topics: set[str] | None = None) -> list[Schema | Channel | Message]:
    """Records of a CRC-checked chunk (raises BadChunk). Messages of known ``channels`` outside ``topics``
    are skipped by their channel id before any parsing (most of a chunk is the other streams' messages)."""
    if chunk.uncompressed_size > MAX_RECORD_BYTES:
        raise too_big(path, f"chunk at byte {at} (uncompressed)", chunk.uncompressed_size)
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
            raise BadChunk(f"unsupported chunk compression {chunk.compression!r}")
    except BadChunk:
        raise
    except Exception as exc:  # noqa: BLE001 (zstd/lz4 errors on corrupt data)
        raise BadChunk(f"decompression failed ({type(exc).__name__}: {exc})") from exc
    if len(data) != chunk.uncompressed_size:
        raise BadChunk(f"decompressed to {len(data)} bytes, expected {chunk.uncompressed_size}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise BadChunk(f"CRC mismatch (stored {chunk.uncompressed_crc:#010x}, computed {zlib.crc32(data):#010x})")
    out: list[Schema | Channel | Message] = []
    view, pos = memoryview(data), 0
    try:
        while pos < len(view):
            opcode, length = HEAD.unpack_from(view, pos)
            body = view[pos + HEAD.size : pos + HEAD.size + length]
            if len(body) != length:
                raise BadChunk(f"record at chunk offset {pos} runs past the chunk end")
            if opcode == Opcode.MESSAGE:
                if topics is not None and length >= 2:
                    ch = channels.get(body[0] | body[1] << 8)
                    if ch is not None and ch.topic not in topics:
                        pos += HEAD.size + length
                        continue
                out.append(message(body))
            elif opcode == Opcode.CHANNEL:
                out.append(Channel.read(stream(body)))
            elif opcode == Opcode.SCHEMA:
                out.append(Schema.read(stream(body)))
            pos += HEAD.size + length
    except GARBLED as exc:
        raise BadChunk(f"records inside the chunk are garbled ({exc})") from exc
    return out


class Damage:
    """What the walks of one file meet: chunks recovered or skipped (warned, counted, ``stats.repaired``), and
    repairs made for good (a copy replaced, a summary not used) that every later read reports again."""

    def __init__(self, path: Path, stats: ReadStats):
        self.path, self.stats = path, stats
        self.repairs: list[str] = []

    def repair(self, text: str) -> None:
        if text not in self.repairs:
            self.repairs.append(text)
        self.stats.warn(text)
        self.stats.repaired = True

    def replay(self) -> None:
        """At the start of a walk (whose stats restart from what opening found)."""
        for text in self.repairs:
            self.stats.warn(text)
        self.stats.repaired |= bool(self.repairs)

    def skipped(self, fr: Frame) -> None:
        self.stats.repaired = True
        self.stats.warn(f"{self.path}: {fr.note}")

    def chunk(self, fr: Frame, channels: dict[int, Channel], topics: set[str] | None,
              ci: ChunkIndex | None = None) -> tuple[list[Any], bool] | None:
        """(records, CRC-checked) of a chunk, or None when it is skipped. A chunk whose framing is damaged
        (``fr.note``), or whose header disagrees with its entry ``ci`` of the summary's chunk index (then
        read by the index), is kept only where its CRC proves its contents."""
        note = fr.note
        try:
            chunk, differs = reconcile(fr.body, ci)
            note = "; ".join(n for n in (note, differs) if n) or None
            if note is not None and not chunk.uncompressed_crc:
                raise BadChunk("it has no CRC to prove its contents")
            records = chunk_records(self.path, chunk, fr.at, channels, topics)
        except (BadChunk, *GARBLED) as exc:
            self.stats.chunks_skipped += 1
            self.stats.repaired = True
            why = exc if isinstance(exc, BadChunk) else f"its header is garbled ({type(exc).__name__}: {exc})"
            self.stats.warn(f"{self.path}: chunk at byte {fr.at} is damaged: {note + '; ' if note else ''}{why}; skipped")
            return None
        if note is not None:
            self.stats.repaired = True
            self.stats.warn(f"{self.path}: chunk at byte {fr.at} is damaged: {note}; its CRC checks: recovered")
        return records, bool(chunk.uncompressed_crc)

    def learn(self, rec: Schema | Channel, at: int, verified: bool, schemas: dict[int, Schema], channels: dict[int, Channel],
              summary_ids: set[tuple[str, int]]) -> bool:
        """Keep a Schema or Channel record met in the walk. One that differs from the copy known so far (the
        summary's, while ``summary_ids`` lists it) replaces it only from a CRC-checked chunk (``verified``);
        True when it did (decoders built from the other copy are stale)."""
        kind, table = ("schema", schemas) if isinstance(rec, Schema) else ("channel", channels)
        old = table.get(rec.id)
        if old is None or old == rec:
            table[rec.id] = rec  # type: ignore[index]
            return False
        origin = "the summary's copy" if (kind, rec.id) in summary_ids else "an earlier copy"
        if not verified:
            self.stats.warn(f"{self.path}: {kind} record {rec.id} at byte {at} differs from {origin} ({label(old)}: "
                            f"{difference(old, rec)}) and is not CRC-checked; {origin} is kept")
            return False
        table[rec.id] = rec  # type: ignore[index]
        summary_ids.discard((kind, rec.id))
        self.repair(f"{self.path}: {origin} of {kind} record {rec.id} ({label(old)}) differs from the CRC-checked copy "
                    f"inside the chunk at byte {at} ({difference(old, rec)}); the chunk's copy is used")
        return True

    def lost(self, lost: list[int] | None) -> None:
        """After the message index records of a skipped chunk ([offset, messages they list])."""
        if lost is None:
            return
        if lost[1]:
            self.stats.warn(f"{self.path}: the skipped chunk at byte {lost[0]} held {lost[1]} messages "
                            "(by its message index records); they are lost")
        else:
            self.stats.warn(f"{self.path}: the skipped chunk at byte {lost[0]} has no message index; how many messages it held is unknown")

    def ended(self, state: dict, recovered: int, topics: set[str] | None) -> None:
        """After a walk: a file that ends without a DATA_END/FOOTER record is truncated."""
        if state.get("end") == "ok":
            return
        self.stats.truncated = True
        where = "inside a record" if state.get("end") == "cut" else "at a record boundary"
        # ``recovered`` counts the messages of the topics this read asked for (ingest's camera pass asks
        # for two of them), not the file's: say which, so it is not mistaken for probe's count of all
        what = "on all topics" if topics is None else f"on the {len(topics)} topic{'s' if len(topics) != 1 else ''} read ({', '.join(sorted(topics))})"
        self.stats.warn(
            f"{self.path}: the recording ends at byte {state.get('at')} {where}, without a footer "
            f"(truncated, e.g. by a recorder crash); recovered {recovered} complete messages {what} before the cut"
        )


# -- the footer and the summary ----------------------------------------------------------------------------
def footer(fh: Any, size: int) -> Footer | None:
    """The Footer record before the closing magic, or None."""
    if size < len(MAGIC) * 2 + _FOOTER_SIZE:
        return None
    fh.seek(size - len(MAGIC) - _FOOTER_SIZE)
    raw = fh.read(_FOOTER_SIZE)
    if HEAD.unpack_from(raw) != (Opcode.FOOTER, _FOOTER_SIZE - HEAD.size):
        return None
    return Footer.read(stream(raw[HEAD.size :]))


def summary_crc_mismatch(fh: Any, size: int, foot: Footer) -> tuple[int, int] | None:
    """(stored, computed) when the summary section fails the footer's CRC; None when it checks or has none.
    The CRC covers the summary section and the footer's fields up to the CRC itself."""
    end = size - len(MAGIC) - _FOOTER_SIZE + HEAD.size + 16
    if not foot.summary_crc or not foot.summary_start:
        return None
    if not len(MAGIC) <= foot.summary_start < end:
        return foot.summary_crc, 0
    fh.seek(foot.summary_start)
    crc, left = 0, end - foot.summary_start
    while left > 0 and (block := fh.read(min(left, 1 << 20))):
        crc, left = zlib.crc32(block, crc), left - len(block)
    return None if crc == foot.summary_crc else (foot.summary_crc, crc)


def chunk_index(chunk_indexes: list[ChunkIndex], limit: int) -> tuple[dict[int, ChunkIndex], str | None]:
    """{chunk start offset: ChunkIndex} of the summary's chunk index, or ({}, why not) when its chunks
    overlap or lie outside the data section (a damaged index resynchronises nothing)."""
    index: dict[int, ChunkIndex] = {}
    end = len(MAGIC)
    for ci in sorted(chunk_indexes, key=lambda c: c.chunk_start_offset):
        if ci.chunk_start_offset < end or ci.chunk_length < HEAD.size or ci.chunk_start_offset + ci.chunk_length > limit:
            return {}, (f"its chunk index lists a chunk at byte {ci.chunk_start_offset} of {ci.chunk_length} bytes, "
                        f"overlapping another or outside the data section (which ends at byte {limit})")
        index[ci.chunk_start_offset] = ci
        end = ci.chunk_start_offset + ci.chunk_length
    return index, None


def reconcile(body: bytes, ci: ChunkIndex | None) -> tuple[Chunk, str | None]:
    """The Chunk record in ``body``, where the summary's chunk index entry ``ci`` says otherwise with the
    header fields the index also holds (compression, compressed and uncompressed size) taken from the
    index, and what differed (None: nothing)."""
    try:
        chunk = Chunk.read(stream(body))
    except GARBLED as exc:
        if ci is None:
            raise
        chunk, differs = None, [f"its header is garbled ({type(exc).__name__})"]
    else:
        if ci is None:
            return chunk, None
        differs = [f"its {name} field says {value!r}" for name, value, want in (
            ("compression", chunk.compression, ci.compression), ("uncompressed size", chunk.uncompressed_size, ci.uncompressed_size),
            ("records length", len(chunk.data), ci.compressed_size)) if value != want]
        if not differs:
            return chunk, None
    start = 8 + 8 + 8 + 4 + 4 + len(ci.compression.encode()) + 8  # times, size, crc, compression, records length
    (crc,) = struct.unpack_from("<I", body, 24) if len(body) >= 28 else (0,)
    chunk = Chunk(compression=ci.compression, data=body[start : start + ci.compressed_size], uncompressed_crc=crc,
                  message_start_time=ci.message_start_time, message_end_time=ci.message_end_time,
                  uncompressed_size=ci.uncompressed_size)
    return chunk, " and ".join(differs) + ", where the summary's chunk index differs; read by the index"


def disagreements(summary: Any, schemas: dict[int, Schema], channels: dict[int, Channel]) -> list[str]:
    """How the summary's Schema and Channel records differ from those read inside the chunks."""
    out = []
    for kind, theirs, ours in (("schema", summary.schemas, schemas), ("channel", summary.channels, channels)):
        for rid, rec in sorted(theirs.items()):
            other = ours.get(rid)
            if other != rec:
                out.append(f"its {kind} record {rid} ({label(rec)}) " + ("has no copy inside the chunks" if other is None else
                           f"differs from the copy inside the chunks ({difference(rec, other)})"))
    return out


def label(rec: Schema | Channel) -> str:
    return repr(rec.name) if isinstance(rec, Schema) else f"{rec.topic!r}, schema {rec.schema_id}"


def difference(old: Schema | Channel, new: Schema | Channel) -> str:
    """What differs between two copies of a record, in words."""
    out = []
    for name in ("name", "encoding", "topic", "message_encoding", "schema_id", "metadata", "data"):
        a, b = getattr(old, name, None), getattr(new, name, None)
        if a == b:
            continue
        if isinstance(a, bytes | memoryview) and isinstance(b, bytes | memoryview):
            a, b = bytes(a), bytes(b)
            at = next((i for i, (x, y) in enumerate(zip(a, b, strict=False)) if x != y), min(len(a), len(b)))
            out.append(f"{'its message definition' if isinstance(old, Schema) else 'data'} differs from byte {at} "
                       f"({a[at:at + 12]!r} where the chunks have {b[at:at + 12]!r})")
        else:
            out.append(f"{name} {a!r} where the chunks have {b!r}")
    return "; ".join(out)


# -- the walk ---------------------------------------------------------------------------------------------
def _framing(opcode: int | None, length: int | None, want: int) -> str:
    if opcode is None:
        return "its record header is cut short"
    what = []
    if opcode != Opcode.CHUNK:
        what.append(f"its opcode byte is {opcode:#04x}, not a chunk's {int(Opcode.CHUNK):#04x}")
    if length != want - HEAD.size:
        what.append(f"its length field says {length} bytes where the summary's chunk index says {want - HEAD.size}")
    return " and ".join(what)


def walk(fh: Any, size: int, path: Path, index: dict[int, ChunkIndex], limit: int | None, state: dict) -> Iterator[Frame]:
    """The top-level records we use, in file order; sets state['end'] ("ok", "cut" or "eof") and state['at'].
    ``index``: {start: length} of the chunks the summary lists; ``limit``: where the data section ends (the
    summary's start), both only from an intact summary."""
    starts, k = sorted(index), 0
    pos, here = len(MAGIC), 0
    while True:
        if limit is not None and pos >= limit:
            state.update(end="ok", at=pos)
            return
        while k < len(starts) and starts[k] < pos:
            k += 1
        nxt = starts[k] if k < len(starts) else None
        if here != pos:
            fh.seek(pos)
        head = fh.read(HEAD.size)
        opcode, length = HEAD.unpack(head) if len(head) == HEAD.size else (None, None)
        want = index[pos].chunk_length if nxt == pos else 0
        if want and (opcode != Opcode.CHUNK or length != want - HEAD.size):
            if want - HEAD.size > MAX_RECORD_BYTES:
                raise too_big(path, f"chunk at byte {pos} (by the summary's chunk index)", want - HEAD.size)
            fh.seek(pos + HEAD.size)
            body = fh.read(want - HEAD.size)
            yield Frame(pos, Opcode.CHUNK, body, _framing(opcode, length, want))
            pos, here = pos + want, pos + HEAD.size + len(body)
            continue
        if opcode is None or length is None:
            state.update(end="cut" if head else "eof", at=pos)
            return
        end = pos + HEAD.size + length
        bound = limit if nxt is None else None if nxt == pos else nxt  # at an indexed chunk: its length checked
        if bound is not None and end > bound:
            where = f"the chunk at byte {nxt} that the summary's chunk index lists" if nxt is not None else f"the summary section at byte {limit}"
            yield Frame(pos, SKIP, b"", f"the record at byte {pos} (opcode {opcode:#04x}) claims {length} bytes, running into {where}; "
                        f"its length is damaged and the {bound - pos} bytes up to {'that chunk' if nxt is not None else 'the summary'} are skipped")
            if nxt is None:
                state.update(end="ok", at=pos)
                return
            pos, here = nxt, pos + HEAD.size
            continue
        if end > size:
            state.update(end="cut", at=pos)
            return
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            if nxt is None:
                state.update(end="ok", at=pos)
                return
            yield Frame(pos, SKIP, b"", f"a {Opcode(opcode).name} record at byte {pos} comes before the chunk at byte {nxt} "
                        "that the summary's chunk index lists (a damaged opcode byte); the walk goes on at that chunk")
            pos, here = nxt, pos + HEAD.size
            continue
        if opcode in WANTED or (opcode not in KNOWN and length <= MAX_RECORD_BYTES):
            if length > MAX_RECORD_BYTES:
                raise too_big(path, f"record at byte {pos} ({Opcode(opcode).name})", length)
            yield Frame(pos, opcode, fh.read(length))
            here = end
        else:
            here = pos + HEAD.size
        pos = end
