"""The shard format, read: where a sample's members lie in a store, and their bytes.

Every reader of a store comes here: the training loader (:class:`OpenShard`, memory-mapped), random
access by session and frame (:meth:`Store.session_frames` via :func:`session_locations`, and
:class:`ShardFiles`), the masks of :mod:`vtmae.analysis` and ``vtdata validate`` (:func:`member_index`).

* A sample's JPEG is found from the frames table (``image_offset``, ``image_bytes``): no tar parsing.
* Other members (``mask.png``, extra ``.npy``) are found by one pass over a shard's tar headers.
* A session's or a shard's frames rows are found from the Parquet row-group statistics
  (:class:`StatsIndex`): one row group per session, so only that row group is read.

No torch and no webdataset here: ``Dataset.image`` and ``vtdata validate`` stay light.
"""

from __future__ import annotations

import builtins
import mmap
import tarfile
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from vtdata.images import jpeg_size
from vtdata.store import remote

STRING_FIELDS = ("key", "session_id")


# -- row groups by statistics -------------------------------------------------------------------------------
class StatsIndex:
    """The row groups of Parquet files, looked up by one column's value through their min/max statistics.

    Reads only the footers. ``lookup(value)`` gives ``[(file, [row group, ...]), ...]`` that may hold
    rows with that value: the groups whose single value it is, those whose range holds it, and those
    without statistics (the caller filters their rows).
    """

    def __init__(self, files: Sequence[str], column: str):
        self.exact: dict[object, list[tuple[str, int]]] = {}
        self.ranges: list[tuple[object, object, str, int]] = []
        self.unknown: list[tuple[str, int]] = []
        for f in files:
            meta = pq.ParquetFile(f).metadata
            col = meta.schema.to_arrow_schema().get_field_index(column)
            for i in range(meta.num_row_groups):
                st = meta.row_group(i).column(col).statistics
                if st is None or not st.has_min_max:
                    self.unknown.append((f, i))
                elif st.min == st.max:
                    self.exact.setdefault(st.min, []).append((f, i))
                else:
                    self.ranges.append((st.min, st.max, f, i))

    def lookup(self, value) -> list[tuple[str, tuple[int, ...]]]:
        found = self.exact.get(value, []) + [(f, i) for lo, hi, f, i in self.ranges if lo <= value <= hi] + self.unknown
        by_file: dict[str, set[int]] = {}
        for f, i in found:
            by_file.setdefault(f, set()).add(i)
        return [(f, tuple(sorted(i))) for f, i in sorted(by_file.items())]


def read_rows(groups: Sequence[tuple[str, Sequence[int]]], columns: Sequence[str], column: str, value) -> pa.Table:
    """The rows of ``groups`` (from :meth:`StatsIndex.lookup`) whose ``column`` equals ``value``."""
    wanted = sorted({column, *columns})
    parts = [pq.ParquetFile(f).read_row_groups(list(rgs), columns=wanted) for f, rgs in groups]
    table = pa.concat_tables(parts) if parts else pa.table({c: pa.array([], pa.string()) for c in wanted})
    return table.filter(pc.equal(table[column], value))


# -- random access by session -------------------------------------------------------------------------------
@dataclass(frozen=True)
class SessionFrames:
    """Where one session's frames are: shard paths, the shard of each frame (index into ``paths``),
    the JPEG offset and size of each frame, and each frame's sample key; in frame order."""

    paths: list[str]
    shard: np.ndarray
    offset: np.ndarray
    size: np.ndarray
    keys: list[str]
    table: pa.Table

    def __len__(self) -> int:
        return len(self.offset)

    def check(self, session: str, index: int) -> None:
        if not 0 <= index < len(self):
            raise IndexError(f"session {session} has {len(self)} frames; index {index} is out of range")


def session_locations(store, index: StatsIndex, session: str, columns: Sequence[str] = ()) -> SessionFrames:
    """:class:`SessionFrames` of ``session`` from ``store``'s frames ``index`` (by ``session_id``), with
    any further frames ``columns`` in ``.table``. Reads that session's row group only. ``store`` has
    ``path(name)`` (:class:`vtdata.dataset.Store`); its shard paths are URLs for a remote store."""
    cols = ["frame_index", "shard", "image_offset", "image_bytes", "key", *columns]
    t = read_rows(index.lookup(session), cols, "session_id", session).sort_by("frame_index")
    if t.num_rows == 0:
        raise KeyError(f"session {session} has no frames")
    shards = t["shard"].to_pylist()
    names = sorted(set(shards))
    pos = {n: k for k, n in enumerate(names)}
    return SessionFrames([store.path(n) for n in names], np.array([pos[s] for s in shards]),
                         t["image_offset"].to_numpy(), t["image_bytes"].to_numpy(), t["key"].to_pylist(), t)


def member_index(path: str) -> dict[str, tuple[int, int]]:
    """``{member name: (data offset, size)}`` of a shard, from one pass over its tar headers (of a URL:
    read through the remote filesystem, headers only). Raises ``tarfile.TarError`` / ``OSError`` when
    the shard is not a readable tar."""
    if remote.is_url(path):
        fs, inner = remote.filesystem(path)
        try:
            with fs.open(inner, "rb", block_size=1 << 16) as fh, tarfile.open(fileobj=fh, mode="r:") as tar:
                return {m.name: (m.offset_data, m.size) for m in tar if m.isfile()}
        except tarfile.TarError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise remote.explain(path, "reading its tar headers", exc) from None
    with tarfile.open(path, "r:") as tar:
        return {m.name: (m.offset_data, m.size) for m in tar if m.isfile()}


class ShardFiles:
    """Byte ranges of shards by seek and read, files kept open (and member indexes kept) until :meth:`close`."""

    def __init__(self) -> None:
        self._files: dict[str, object] = {}
        self._members: dict[str, dict[str, tuple[int, int]]] = {}

    def read(self, path: str, offset: int, size: int) -> bytes:
        if remote.is_url(path):  # one ranged read, never the whole shard
            return remote.cat(path, int(offset), int(offset) + int(size))
        fh = self._files.get(path)
        if fh is None:
            fh = self._files[path] = builtins.open(path, "rb")  # noqa: SIM115 (kept open; see close())
        fh.seek(int(offset))
        return fh.read(int(size))

    def member(self, path: str, name: str) -> bytes | None:
        """Bytes of member ``name`` (``{key}.{ext}``) of shard ``path``, None if the shard has none."""
        if path not in self._members:
            self._members[path] = member_index(path)
        entry = self._members[path].get(name)
        return None if entry is None else self.read(path, *entry)

    def close(self) -> None:
        for fh in self._files.values():
            fh.close()
        self._files.clear()


# -- the training loader's view of a shard --------------------------------------------------------------------
@dataclass(frozen=True)
class ShardSource:
    """A shard and the ``frames`` row groups that describe its samples (found once, from Parquet
    statistics). ``path`` is a URL for a remote store's shard: :meth:`local` fetches it whole into the
    cache (checked against the manifest's ``sha256`` and ``bytes``)."""

    path: str
    name: str
    samples: int
    row_groups: tuple[tuple[str, tuple[int, ...]], ...]
    sha256: str = ""
    bytes: int = 0

    def local(self) -> str:
        """A local file with the shard's bytes."""
        return str(remote.fetch(self.path, self.sha256, self.bytes)) if remote.is_url(self.path) else self.path

    def open(self):
        """``(local path, open file)`` of the shard; a cached copy that another process evicted between its
        fetch and this opening is fetched again (a bounded cache shared by loader workers)."""
        for attempt in range(3):
            path = self.local()
            try:
                return path, builtins.open(path, "rb")
            except FileNotFoundError:
                if attempt == 2 or not remote.is_url(self.path):
                    raise
        raise AssertionError("unreachable")

    def first_image_size(self) -> tuple[int, int]:
        """(height, width) of the shard's first stored frame, from its JPEG header."""
        f, rgs = self.row_groups[0]
        t = pq.ParquetFile(f).read_row_group(rgs[0], columns=["image_offset", "image_bytes"]).slice(0, 1).to_pylist()[0]
        if t["image_bytes"] == 0:
            raise ValueError(f"{self.path}: stored without an image (a store without camera); leave 'image' out of fields")
        if remote.is_url(self.path):
            return jpeg_size(remote.cat(self.path, t["image_offset"], t["image_offset"] + t["image_bytes"]))
        with open(self.path, "rb") as fh:
            fh.seek(t["image_offset"])
            return jpeg_size(fh.read(t["image_bytes"]))

    def frames_schema(self) -> pa.Schema | None:
        return pq.ParquetFile(self.row_groups[0][0]).schema_arrow if self.row_groups else None


def shard_sources(stores: Sequence, split: str) -> list[ShardSource]:
    """One :class:`ShardSource` per shard of ``split`` over ``stores``. Reads only Parquet footers."""
    out = []
    for store in stores:
        index = StatsIndex(store.files("frames"), "shard")
        for s in store.shards(split):
            out.append(ShardSource(s["path"], s["name"], s["samples"], tuple(index.lookup(s["name"])), s["sha256"], s["bytes"]))
    return sorted(out, key=lambda s: s.path)


class OpenShard:
    """A shard opened by a loader worker: its tar memory-mapped, its rows' requested columns as arrays
    (in stored order), and the data offsets of the requested non-JPEG members."""

    def __init__(self, src: ShardSource, columns: Sequence[str], members: Sequence[str]):
        self.src = src
        table = read_rows(src.row_groups, ["image_offset", "image_bytes", "key", *columns], "shard", src.name)
        table = table.sort_by("image_offset")  # stored order
        self.n = table.num_rows
        if self.n != src.samples:
            raise ValueError(f"{src.path}: the manifest lists {src.samples} samples, the frames table has {self.n} rows for it")
        self.offset = table["image_offset"].to_numpy()
        self.size = table["image_bytes"].to_numpy()
        self.keys = table["key"].to_pylist()
        self.columns = {c: batch_column(table, c) for c in columns}
        self.local, fh = src.open()
        with fh:
            self.mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        bad = (self.offset < 0) | (self.offset + self.size > len(self.mm))
        if bad.any():
            k = int(np.argmax(bad))
            raise ValueError(f"{src.path}: the frames table puts sample {self.keys[k]} at bytes {self.offset[k]}+{self.size[k]}, "
                             f"past the shard's {len(self.mm)} bytes (store damaged? `vtdata validate` lists the problems)")
        self.members = self._member_rows(members) if members else {}

    def _member_rows(self, exts: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """(offset, size) per row of each member extension."""
        row_of = {k: i for i, k in enumerate(self.keys)}
        found = {e: (np.full(self.n, -1, np.int64), np.zeros(self.n, np.int64)) for e in exts}
        self.mm.seek(0)
        with tarfile.open(fileobj=self.mm, mode="r:") as tar:  # the mapped file itself: no copy, no second open
            index = {m.name: (m.offset_data, m.size) for m in tar if m.isfile()}
        for name, (off, size) in index.items():
            key, _, ext = name.partition(".")
            if ext in found and key in row_of:
                found[ext][0][row_of[key]], found[ext][1][row_of[key]] = off, size
        for ext, (off, _) in found.items():
            if (off < 0).any():
                raise KeyError(f"{self.src.path}: sample {self.keys[int(np.argmax(off < 0))]} has no member {ext!r}")
        return found

    def member(self, ext: str, row: int) -> memoryview:
        off, size = self.members[ext]
        return memoryview(self.mm)[off[row]: off[row] + size[row]]

    def jpeg(self, row: int) -> np.ndarray:
        return np.frombuffer(self.mm, np.uint8, count=int(self.size[row]), offset=int(self.offset[row]))


def batch_column(table: pa.Table, name: str):
    """A frames column ready to batch: a list for strings, (n, width) float32 for list columns, an array
    otherwise; None where the column is null (the loader names the field when it is asked for)."""
    col = table[name].combine_chunks()
    if name in STRING_FIELDS:
        return col.to_pylist()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
        if col.null_count:
            return None
        lengths = pc.list_value_length(col).to_numpy()
        if len(lengths) and (lengths != lengths[0]).any():
            raise ValueError(f"frames column {name!r} has rows of different lengths ({sorted(set(lengths.tolist()))[:5]}); cannot batch it")
        width = int(lengths[0]) if len(lengths) else 0
        return np.asarray(col.flatten().to_numpy(zero_copy_only=False), np.float32).reshape(-1, width)
    if name == "task_id":
        return col.fill_null(-1).to_numpy()
    return None if col.null_count else col.to_numpy(zero_copy_only=False)
