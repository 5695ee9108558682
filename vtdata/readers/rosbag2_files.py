"""rosbag2's own files, read without rosbags: ``metadata.yaml`` (safely, bounded) and zstd payloads (bounded).

A rosbag2 folder may be zstd-compressed per message (each serialized payload a zstd frame) or per file
(``*.db3.zstd``); both are decompressed here with zstandard's streaming decompressor and a size limit,
because a frame's declared size is the file's word, not a fact (:func:`unzstd`). Used by
:mod:`vtdata.readers.rosbags_reader`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vtdata.readers.source import MAX_RECORD_BYTES, SourceError
from vtdata.readers.stamps import cdr_stamp

MAX_UNZSTD_BYTES = MAX_RECORD_BYTES
"""Largest size a zstd-compressed message (rosbag2's ``compression_mode: message``) may decompress to. A
frame that declares more is refused unread; one that declares no size is decompressed in bounded steps and
refused once past it: a declared size is never allocated as such."""

MIN_FREE_AFTER_UNZSTD = 1 << 30
"""Free space a decompressed storage file (``*.db3.zstd``, written to a temporary folder) must leave on that
disk; decompression that would take more is refused (a zstd file of a few KB can stand for terabytes)."""


def zstd_declared(data: bytes) -> int:
    """The content size a zstd frame declares; -1 when it declares none or the header is unreadable."""
    import zstandard

    try:
        return zstandard.frame_content_size(data)
    except zstandard.ZstdError:
        return -1


def unzstd(data: bytes, limit: int, what: str, head: int | None = None) -> bytes:
    """A zstd frame's content through zstandard's streaming decompressor, at most ``limit`` bytes (or only
    its first ``head`` bytes): SourceError naming ``what`` past the limit, ValueError for a damaged frame.
    Each step allocates the declared size bounded by 1 MiB, never more."""
    import zstandard

    declared = zstd_declared(data)
    step = 1 << 20 if declared < 0 else max(64, min(declared + 1, 1 << 20))
    want = limit + 1 if head is None else head
    out = bytearray()
    try:
        with zstandard.ZstdDecompressor().stream_reader(data) as reader:
            while len(out) < want and (chunk := reader.read(min(step, want - len(out)))):
                out += chunk
    except zstandard.ZstdError as exc:
        raise ValueError(f"zstd payload does not decompress ({exc})") from None
    if head is None and len(out) > limit:
        raise SourceError(f"{what} decompresses (zstd) to more than {limit} bytes, the limit; refused")
    return bytes(out)


def zstd_stamp(data: bytes) -> int:
    """The header stamp of a zstd-compressed CDR message: only its first bytes are decompressed."""
    return cdr_stamp(unzstd(data, MAX_UNZSTD_BYTES, "", head=64))


MAX_METADATA_BYTES = 16 << 20
"""Largest metadata.yaml read (rosbag2 writes a few KB; thousands of topics stay far below)."""


def load_metadata_yaml(path: Path) -> Any:
    """A rosbag2 ``metadata.yaml``, parsed safely and without YAML aliases: rosbag2 never writes them, and
    a 400-byte file of nested aliases ("billion laughs") stands for billions of nodes that any walk over
    the document would visit. Raises ValueError (an alias, a file over :data:`MAX_METADATA_BYTES`) and
    ruamel's YAML errors; the caller names the file."""
    from ruamel.yaml import YAML
    from ruamel.yaml.composer import Composer
    from ruamel.yaml.events import AliasEvent

    class NoAliases(Composer):
        def compose_node(self, parent: Any, index: Any) -> Any:
            if self.parser.check_event(AliasEvent):
                event = self.parser.peek_event()
                raise ValueError(f"YAML alias *{event.anchor} at line {event.start_mark.line + 1}; aliases are not "
                                 "accepted in metadata.yaml")
            return super().compose_node(parent, index)

    with open(path, "rb") as fh:
        data = fh.read(MAX_METADATA_BYTES + 1)
    if len(data) > MAX_METADATA_BYTES:
        raise ValueError(f"larger than {MAX_METADATA_BYTES >> 20} MB, not a rosbag2 metadata file")
    yaml = YAML(typ="safe", pure=True)  # the pure-Python composer: the C one cannot be told to refuse aliases
    yaml.Composer = NoAliases
    return yaml.load(data.decode("utf-8"))
