"""The shard format, written: WebDataset samples ``{key}.{ext}`` in a plain ustar tar.

A sample's members are written in sorted extension order, each a 512-byte ustar header and its data
padded to 512 bytes; owner, mode and mtime are fixed, so the same members give the same bytes. The
frames table records where each sample's JPEG data starts (``image_offset``): readers slice it out
without parsing the tar (:mod:`vtdata.store.reader`). The end of a shard is the two zero blocks of
the tar format. Any WebDataset or tar reader reads these shards.

Written by hand rather than with ``tarfile`` or ``webdataset.TarWriter``: see :class:`SampleTar`.
"""

from __future__ import annotations

import io
import re
import tarfile
from dataclasses import dataclass
from pathlib import PurePath

import numpy as np

BLOCK = 512
SHARD_DIR = "shards"
"""The store's folder of shards."""
_SPLITS = ("train", "val")


def shard_name(split: str, n: int) -> str:
    """The store-relative name of a split's ``n``-th shard: ``shards/train-000003.tar``."""
    return f"{SHARD_DIR}/{split}-{n:06d}.tar"


def shard_temp_name(split: str, n: int, tag: str) -> str:
    """The store-relative name of :func:`shard_name`'s temporary file while a writer (``tag``: its
    ``.tmp-HOST-PID-TAG``) fills it: ``shards/.train-000003.tar.<tag>``."""
    return f"{SHARD_DIR}/.{split}-{n:06d}.tar.{tag}"


def parse_shard_name(name: str) -> str | None:
    """The split a shard's file name gives (``shards/train-000003.tar``: ``train``), None if it gives none."""
    prefix = PurePath(name).name.split("-", 1)[0]
    return prefix if prefix in _SPLITS else None


def part_name(kind: str, n: int) -> str:
    """The store-relative name of table ``kind``'s ``n``-th part: ``tables/frames/part-000003.parquet``
    (the parts of one publishing share ``n`` across the tables)."""
    return f"tables/{kind}/part-{n:06d}.parquet"


_NUMBERED = re.compile(r"^(?:shards/(train|val)-|tables/(sessions|frames|streams)/part-)(\d{6,})\.(?:tar|parquet)$")


def name_index(name: str) -> tuple[str, int] | None:
    """``(group, n)`` of a shard or table part name (group: the split of a shard, the kind of a part), None
    for any other name: :func:`shard_name` and :func:`part_name` read back."""
    m = _NUMBERED.match(name)
    return None if m is None else (m[1] or m[2], int(m[3]))


def next_index(names, group: str) -> int:
    """The first number after every ``group`` name in ``names`` (0 when none): a writer's next shard of a
    split (``group`` the split) or next publishing (``group`` ``"sessions"``). After every name, not the
    count of them: a store that lost a file to ``vtdata rm`` must not reuse a name still listed (or still
    on disk until the manifest that drops it is published). In a store that only grew the two agree."""
    found = [n for g, n in filter(None, map(name_index, names)) if g == group]
    return max(found) + 1 if found else 0


@dataclass
class Frame:
    """One training sample: its ``frames`` table row (without store bookkeeping) and its shard members.

    ``members`` maps an extension (``jpg``, ``tactile.npy``, ...) to bytes; ``jpg`` is required.
    """

    row: dict
    members: dict[str, bytes]


_NPY_HEADERS: dict[tuple[str, tuple], bytes] = {}


def npy_bytes(array: np.ndarray) -> bytes:
    """``np.save`` bytes of ``array``. The header is numpy's own, made once per (dtype, shape): a frame
    carries three small arrays, and np.save's per-call header work was 7 us of each."""
    array = np.asarray(array, order="C")
    key = (array.dtype.str, array.shape)
    header = _NPY_HEADERS.get(key)
    if header is None or array.dtype.hasobject:
        buf = io.BytesIO()
        np.save(buf, np.zeros(array.shape, array.dtype), allow_pickle=False)
        header = buf.getvalue()[: buf.tell() - array.nbytes]
        if len(_NPY_HEADERS) < 256:
            _NPY_HEADERS[key] = header
    return header + array.tobytes()


class SampleTar:
    """WebDataset samples into a tar: members ``{key}.{ext}`` in sorted order, fixed owner, mode and
    mtime (reproducible bytes), plain ustar headers.

    Headers are the standard library's ``TarInfo.tobuf`` (ustar) for the first member of each name
    length and size field, then patched: ``tarfile.addfile`` spent ~25 us a member (copying the
    TarInfo, rebuilding every field), a third of a frame's writing. A test holds the patched headers
    equal to tarfile's. Not ``webdataset.TarWriter``: importing webdataset imports torch (half a
    gigabyte in every ingest worker), and its TarWriter ignores its ``format`` argument.
    """

    def __init__(self, fh):
        self.fh = fh

    def write(self, key: str, members: dict[str, bytes]) -> None:
        parts = []
        for ext in sorted(members):
            data = members[ext]
            parts += [ustar_header(f"{key}.{ext}", len(data)), data, b"\0" * (-len(data) % BLOCK)]
        self.fh.write(b"".join(parts))

    def close(self) -> None:
        self.fh.write(b"\0" * (2 * BLOCK))  # the end-of-archive blocks; the file object stays open


def ustar_header(name: str, size: int) -> bytes:
    """The 512-byte ustar header tarfile writes for a regular file (mode 0444, uid/gid 0, mtime 0)."""
    raw = name.encode("utf-8")
    if len(raw) > 100 or size >= 8**11:
        return _tarfile_header(name, size)
    head = bytearray(_USTAR_TEMPLATE)
    head[0 : len(raw)] = raw
    head[124:136] = b"%011o\0" % size
    head[148:156] = b"%06o\0 " % sum(head)  # the checksum counts its own field as spaces (as in the template)
    return bytes(head)


def _tarfile_header(name: str, size: int) -> bytes:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode, info.uname, info.gname = size, 0, 0o444, "", ""
    return info.tobuf(tarfile.USTAR_FORMAT, "utf-8", "surrogateescape")


def _ustar_template() -> bytes:
    head = bytearray(_tarfile_header("", 0))
    head[124:136] = b"\0" * 12  # size: filled per member
    head[148:156] = b" " * 8  # checksum: computed per member
    return bytes(head)


_USTAR_TEMPLATE = _ustar_template()


def member_bytes(size: int) -> int:
    return BLOCK + -(-size // BLOCK) * BLOCK


BOOKKEEPING = ("session_id", "frame_index", "key", "image_offset", "image_bytes", "split", "shard")
"""Frames columns the writer fills in; a frame's own row holds the others."""
_KNOWN_ROWS: set[frozenset] = set()


def check_row(row: dict, allowed: frozenset, where: str, table: str) -> None:
    """Refuse keys the table has no column for (pyarrow would drop them silently). Cached per key set."""
    keys = frozenset(row)
    if keys in _KNOWN_ROWS:
        return
    unknown = sorted(keys - allowed)
    if unknown:
        raise ValueError(f"{where}: unknown {table} field(s) {unknown}; schemas/tables/{table}.json has "
                         f"{', '.join(sorted(allowed))}")
    if len(_KNOWN_ROWS) < 1024:
        _KNOWN_ROWS.add(keys)


def write_sample(tar: SampleTar, pos: int, sid: str, index: int, frame: Frame, allowed: frozenset | None = None) -> dict:
    """Write frame ``index`` of session ``sid`` at byte ``pos`` of ``tar``; its frames row (without split
    and shard), with ``_bytes``: how far the tar advanced.

    A sample without a ``jpg`` member (a store without camera) records ``image_bytes`` 0 and, as
    ``image_offset``, where its first member's data starts (the stored order stays the offsets' order)."""
    members = frame.members
    if not members:
        raise ValueError(f"session {sid} frame {index}: a sample needs at least one member ('jpg', 'tactile.npy', ...)")
    if allowed is not None:
        check_row(frame.row, allowed, f"session {sid} frame {index}", "frames")
    key = f"{sid}_{index:06d}"
    image_offset, size = pos + BLOCK, 0
    for name in sorted(members):  # members in sorted order: header, then data
        if name == "jpg":
            image_offset = pos + size + BLOCK
        size += member_bytes(len(members[name]))
    tar.write(key, members)
    return {**frame.row, "session_id": sid, "frame_index": index, "key": key, "image_offset": image_offset,
            "image_bytes": len(members.get("jpg", b"")), "_bytes": size}
