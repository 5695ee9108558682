"""Byte-level damage to written recordings, for tests of the readers' recovery paths."""

from __future__ import annotations

import os
from pathlib import Path


def truncate(path: Path, at: int | None = None, fraction: float = 0.55) -> int:
    """Cut a file at byte ``at`` (default ``fraction`` of its size), as a recorder crash does. Returns the offset."""
    size = path.stat().st_size
    at = int(size * fraction) if at is None else int(at)
    if not 0 < at < size:
        raise ValueError(f"{path}: truncation offset {at} outside the file (size {size})")
    with open(path, "r+b") as fh:
        fh.truncate(at)
    return at


def corrupt_chunk(path: Path, which: float = 0.5, nbytes: int = 64) -> tuple[int, int]:
    """Overwrite ``nbytes`` inside the compressed records of one MCAP chunk (the one at ``which`` of the
    file). Returns (chunk start offset, number of messages in that chunk)."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    if summary is None or not summary.chunk_indexes:
        raise ValueError(f"{path}: no chunk index; corrupt-chunk needs an indexed MCAP file")
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    chunk = chunks[min(int(len(chunks) * which), len(chunks) - 1)]
    # the chunk record's header: opcode(1) length(8) start(8) end(8) uncompressed_size(8) crc(4)
    # compression string (4 + n) records_length(8); corrupt the middle of the records
    start = chunk.chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4 + 4 + len(chunk.compression) + 8
    at = start + max(0, (chunk.compressed_size - nbytes) // 2)
    lost = _messages_in_chunk(path, chunk.chunk_start_offset, chunk.chunk_length)
    with open(path, "r+b") as fh:
        fh.seek(at)
        fh.write(b"\xff" * nbytes)
        fh.flush()
        os.fsync(fh.fileno())
    return chunk.chunk_start_offset, lost


def _messages_in_chunk(path: Path, offset: int, length: int) -> int:
    import io

    from mcap.exceptions import EndOfFile
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as fh:
        fh.seek(offset)
        blob = fh.read(length)
    count = 0
    try:
        for record in StreamReader(io.BytesIO(blob), skip_magic=True).records:
            count += isinstance(record, Message)
    except EndOfFile:  # the slice ends with the chunk
        pass
    return count
