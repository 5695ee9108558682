"""``vtdata validate --deep``: every byte of a store read and compared (:mod:`vtdata.store.validate` runs it).

Every column of every table (each row group read whole: a damaged page fails there) and every member of
every sample: each JPEG and PNG decoded, its declared size checked first; each ``.npy`` member and the
``json`` member compared with the sample's frames row; per-session frame indices, splits, timestamps and
contacts checked against the sessions table and the manifest. What a flipped bit whose checksum was written
again afterwards leaves, the fast checks cannot see; these can. At most :data:`MAX_PER_SHARD` problems are
listed per shard or table, the rest counted.
"""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from vtdata.images import declared_size, decode_rgb, jpeg_size
from vtdata.store.reader import ShardFiles, member_index
from vtdata.tables import schema_known

MAX_PER_SHARD = 10
"""Problems listed per shard (and per table) by ``--deep``; the rest are counted in one line."""
MAX_DEEP_PIXELS = 40_000_000
"""Largest image a ``--deep`` check decodes when the store does not say the size (``orig.jpg``)."""


class _Capped:
    """Problems of one part (a shard, a table), at most :data:`MAX_PER_SHARD` listed, the rest counted."""

    def __init__(self, part: str, problems: list[str]):
        self.part, self.problems, self.n = part, problems, 0

    def add(self, text: str) -> None:
        self.n += 1
        if self.n <= MAX_PER_SHARD:
            self.problems.append(f"{self.part}: {text}")

    def close(self) -> None:
        if self.n > MAX_PER_SHARD:
            self.problems.append(f"{self.part}: ... and {self.n - MAX_PER_SHARD} more problems")


def validate_deep(root: Path, doc: dict, sessions: dict[str, dict], problems: list[str]) -> None:
    """Every column of every table, every member of every sample: the problems found are appended to
    ``problems``. ``doc`` is the store's manifest, ``sessions`` the sessions table's rows by session
    (:func:`vtdata.store.validate.validate_store` has read and checked both)."""
    shard_split = {s["name"]: s["split"] for s in doc["shards"]}
    by_shard: dict[str, list[dict]] = {}
    unread: set[str] = set()  # sessions whose frames rows cannot be read: their samples are not compared
    for entry in doc["tables"]:
        capped = _Capped(entry["name"], problems)
        try:
            pf = pq.ParquetFile(root / entry["name"])
        except (OSError, pa.ArrowException):
            continue  # reported by validate_store
        if not schema_known(pf.schema_arrow, entry["kind"], doc["schema_version"]):
            continue  # reported by validate_store: its columns are not the ones compared here
        for g in range(pf.num_row_groups):
            try:
                table = pf.read_row_group(g)  # every column, every page: a damaged one fails here
            except (OSError, pa.ArrowException) as exc:
                capped.add(f"row group {g} cannot be read ({type(exc).__name__}: {exc})")
                try:
                    unread.update(pf.read_row_group(g, columns=["session_id"]).column(0).to_pylist())
                except (OSError, pa.ArrowException, KeyError):
                    unread.add("*")
                continue
            if entry["kind"] == "frames":
                for r in _frames_rows(table, capped, g, sessions, shard_split):
                    by_shard.setdefault(r["shard"], []).append(r)
            elif entry["kind"] == "streams":
                unknown = set(table["session_id"].to_pylist()) - set(sessions)
                if unknown:
                    capped.add(f"row group {g}: streams of sessions not in the sessions table: {sorted(unknown)[:3]}")
        capped.close()
    size = doc.get("image_size")
    for entry in doc["shards"]:
        _deep_shard(root, entry["name"], by_shard.get(entry["name"], []), sessions, size, unread, problems)


def _frames_rows(table: pa.Table, capped: _Capped, g: int, sessions: dict[str, dict],
                 shard_split: dict[str, str]) -> list[dict]:
    """The rows of one frames row group (one session), checked against the sessions table and the
    manifest: the session's split, frame indices 0..n-1 in order, contacts 0/1, finite raw values."""
    rows = table.to_pylist()
    if not rows:
        return rows
    sid = rows[0]["session_id"]
    s = sessions.get(sid)
    where = f"row group {g} (session {sid})"
    if s is None:
        capped.add(f"{where}: the session is not in the sessions table")
    if len({r["session_id"] for r in rows}) != 1:
        capped.add(f"{where}: rows of {len({r['session_id'] for r in rows})} sessions in one row group")
    if [r["frame_index"] for r in rows] != list(range(len(rows))):
        capped.add(f"{where}: frame_index is not 0..{len(rows) - 1} in order")
    splits = {r["split"] for r in rows}
    if s is not None and splits != {s["split"]}:
        capped.add(f"{where}: split {sorted(splits)} in the frames table, {s['split']} in the sessions table")
    shard_splits = {shard_split.get(r["shard"]) for r in rows}
    if s is not None and shard_splits - {s["split"], None}:
        capped.add(f"{where}: the manifest lists its shards as {sorted(shard_splits - {None})}, the session is "
                   f"{s['split']}")
    stamps = np.array([r["timestamp_ns"] for r in rows], np.int64)
    if (np.diff(stamps) < 0).any():
        capped.add(f"{where}: timestamp_ns goes backwards at frame {int(np.argmax(np.diff(stamps) < 0)) + 1}")
    touch = [r["tactile"] is not None for r in rows]
    if any(touch) and not all(touch):
        capped.add(f"{where}: tactile is null in some frames only (a session has touch in every frame or in none)")
    tactile = np.asarray([r["tactile"] for r in rows if r["tactile"] is not None])
    if tactile.size and ((tactile != 0) & (tactile != 1)).any():
        capped.add(f"{where}: tactile holds values other than 0 and 1")
    raw = np.asarray([r["tactile_raw"] for r in rows if r["tactile_raw"] is not None], np.float32)
    if raw.size and not np.isfinite(raw).all():
        capped.add(f"{where}: tactile_raw holds non-finite values")
    return rows


def _deep_shard(root: Path, name: str, rows: list[dict], sessions: dict[str, dict], size, unread: set[str],
                problems: list[str]) -> None:
    capped = _Capped(name, problems)
    try:
        members = member_index(str(root / name))
    except (tarfile.TarError, OSError):
        return  # reported by validate_store
    by_key: dict[str, dict[str, tuple[int, int]]] = {}
    for m, loc in members.items():
        key, _, ext = m.partition(".")
        by_key.setdefault(key, {})[ext] = loc
    files = ShardFiles()
    try:
        seen = set()
        for r in rows:
            key = r["key"]
            seen.add(key)
            found = by_key.get(key)
            if found is None:
                capped.add(f"sample {key}: in the frames table, not in the shard")
                continue
            s = sessions.get(r["session_id"]) or {}
            shape = (s.get("image_height"), s.get("image_width"))
            if not all(shape) and size:
                shape = tuple(size)
            for ext, loc in sorted(found.items()):
                why = _check_member(files, str(root / name), r, ext, loc, shape if all(shape) else None)
                if why:
                    capped.add(f"sample {key}: {ext}: {why}")
            if r["image_bytes"] and "jpg" not in found:
                capped.add(f"sample {key}: the frames table gives it an image, the shard has no jpg member")
            if "has_mask" in r and r["has_mask"] is not None and bool(r["has_mask"]) != ("mask.png" in found):
                capped.add(f"sample {key}: has_mask is {r['has_mask']} in the frames table, the shard "
                           f"{'has' if 'mask.png' in found else 'has no'} mask.png")
        if "*" not in unread:
            strangers = sorted(k for k in set(by_key) - seen if k.rsplit("_", 1)[0] not in unread)
            if strangers:
                capped.add(f"{len(strangers)} sample(s) in the shard are not in the frames table ({strangers[0]}, ...)")
    finally:
        files.close()
    capped.close()


def _check_member(files: ShardFiles, path: str, row: dict, ext: str, loc: tuple[int, int], shape) -> str | None:
    """What is wrong with one member of a sample (None: nothing)."""
    offset, nbytes = loc
    if ext == "jpg" and (offset, nbytes) != (row["image_offset"], row["image_bytes"]):
        return (f"at bytes {offset}+{nbytes} in the shard, the frames table says "
                f"{row['image_offset']}+{row['image_bytes']}")
    data = files.read(path, offset, nbytes)
    if len(data) != nbytes:
        return f"{len(data)} of {nbytes} bytes readable"
    if ext in ("jpg", "orig.jpg"):
        return _check_jpeg(data, shape if ext == "jpg" else None)
    if ext.endswith(".png"):
        return _check_png(data, shape if ext == "mask.png" else None)
    if ext == "json":
        try:
            meta = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            return f"not JSON ({exc})"
        if not isinstance(meta, dict):
            return f"not a JSON object ({type(meta).__name__})"
        differ = sorted(k for k in ("session_id", "frame_index", "timestamp_ns", "task_id") if k in meta and k in row
                        and meta[k] != row[k])
        return f"{', '.join(differ)} differ(s) from the frames row" if differ else None
    if ext.endswith(".npy"):
        column = ext.removesuffix(".npy")
        try:
            value = np.load(io.BytesIO(data), allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            return f"not a readable .npy ({exc})"
        if column in row and row[column] is not None:
            expected = np.asarray(row[column])
            # at the table's precision (float32 columns; an integer .npy compares exactly as float32 too)
            if value.shape != expected.shape or not np.array_equal(value.astype(np.float32), expected.astype(np.float32),
                                                                    equal_nan=True):
                return f"differs from the frames table's {column} column"
    return None


def _check_jpeg(data: bytes, shape) -> str | None:
    try:
        h, w = jpeg_size(data)
    except ValueError as exc:
        return f"no readable JPEG header ({exc})"
    if shape is not None and (h, w) != tuple(shape):
        return f"its header declares {w}x{h}, the store's images are {shape[1]}x{shape[0]}"
    if h * w > MAX_DEEP_PIXELS:
        return f"its header declares {w}x{h}, more than {MAX_DEEP_PIXELS / 1e6:g} megapixels; not decoded"
    try:
        decode_rgb(data, "")
    except ValueError as exc:
        return str(exc).removeprefix(": ")
    return None


def _check_png(data: bytes, shape) -> str | None:
    import cv2  # here: validate without --deep stays light

    found = declared_size(data)
    if found is None or found[0] != "PNG":
        return "no PNG header"
    _, h, w = found
    if shape is not None and (h, w) != tuple(shape):
        return f"its header declares {w}x{h}, the store's images are {shape[1]}x{shape[0]}"
    if h * w > MAX_DEEP_PIXELS:
        return f"its header declares {w}x{h}, more than {MAX_DEEP_PIXELS / 1e6:g} megapixels; not decoded"
    if cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) is None:
        return "does not decode as a PNG"
    return None
