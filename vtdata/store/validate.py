"""``vtdata validate STORE [--deep]``: checksums, counts, splits and schemas of a store; lists the problems.

Without ``--deep`` the check reads the manifest, every file once for its sha256, the sessions table and
five frames columns, and the shards' tar headers (plus two bytes per image): it stays fast on large
stores, and it finds what a crash, a lost file or a flipped bit leaves. A flipped bit whose checksum was
written again afterwards (a repaired copy, a re-synced manifest) it cannot see: ``--deep`` then reads
everything -- every column of every table, every member of every sample (each JPEG and PNG decoded, its
declared size checked first; each ``.npy`` member and the ``json`` member compared with the sample's
frames row) -- and compares per-session frame counts and splits between the tables, the shards and the
manifest. Each problem is one line naming the file (and the sample, row group or session).

Temporary manifests (``.manifest.json.tmp-<pid>``) older than the manifest, left by a run killed while
it replaced the manifest, are reported as problems (delete them); the writer removes only the shards' and
tables' temporaries (:meth:`vtdata.Writer._remove_stale_temporaries`).
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import sys
import tarfile
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from vtdata.images import declared_size, decode_rgb, jpeg_size
from vtdata.names import BadName, check_session_ids
from vtdata.store import remote
from vtdata.store.files import sha256_file
from vtdata.store.manifest import (
    MANIFEST,
    SCHEMA_VERSION,
    ManifestError,
    parse_manifest,
    read_manifest,
    stale_temporaries,
    validate_manifest,
)
from vtdata.store.reader import ShardFiles, member_index
from vtdata.store.remote import RemoteError, is_url, store_arg, store_root
from vtdata.store.shard import parse_shard_name
from vtdata.tables import table_schema

MAX_PER_SHARD = 10
"""Problems listed per shard (and per table) by ``--deep``; the rest are counted in one line."""
MAX_DEEP_PIXELS = 40_000_000
"""Largest image a ``--deep`` check decodes when the store does not say the size (``orig.jpg``)."""


def validate_store(root: str | Path, check_images: bool = True, deep: bool = False) -> list[str]:
    """All problems found (empty when the store is sound), one line each. ``deep``: see the module.

    A URL (a store on object storage) is downloaded whole into a local mirror in the cache and checked
    there (every byte is read either way); the lines name the URL."""
    if is_url(root):
        try:
            url = str(store_root(root))
        except RemoteError as exc:
            return [str(exc)]
        return _validate_remote(url, check_images, deep)
    root = Path(root)
    path = root / MANIFEST
    try:
        doc = read_manifest(path)
        validate_manifest(doc, source=str(path))
    except FileNotFoundError:
        return [f"{path}: missing (not a vtdex store?)"]
    except ManifestError as exc:
        return exc.lines()
    except OSError as exc:
        return [f"{path}: cannot be read ({exc})"]
    if doc["schema_version"] > SCHEMA_VERSION:
        return [f"{path}: store schema version {doc['schema_version']} is newer than this vtdex ({SCHEMA_VERSION})"]
    problems = [f"{tmp.name}: a stale temporary manifest, older than {MANIFEST} (a run was killed while it replaced "
                "the manifest); never read, delete it" for tmp in stale_temporaries(root)]
    files: list[str] = []
    for entry in doc["tables"] + doc["shards"]:
        f = root / entry["name"]
        if not f.is_file():
            files.append(f"{entry['name']}: listed in the manifest but missing")
        elif f.stat().st_size != entry["bytes"]:
            files.append(f"{entry['name']}: {f.stat().st_size} bytes, manifest says {entry['bytes']}")
        else:
            try:
                digest = sha256_file(f)
            except OSError as exc:
                files.append(f"{entry['name']}: cannot be read ({exc.strerror or exc})")
                continue
            if digest != entry["sha256"]:
                files.append(f"{entry['name']}: sha256 differs from the manifest (file changed or corrupt)")
    if files:
        return problems + files
    sessions, frames = _read_tables(root, doc, problems)
    listed = set(doc["sessions"])
    for ids, where in ((sorted(sessions), "sessions table"), (sorted(listed), f"{MANIFEST} sessions")):
        try:
            check_session_ids(ids, where)
        except BadName as e:
            problems.append(str(e))
    if set(sessions) != listed:
        problems.append(f"sessions table holds {len(sessions)} sessions, manifest lists {len(listed)}"
                        f" (differ: {sorted(set(sessions) ^ listed)[:5]})")
    per_session = Counter(r["session_id"] for r in frames)
    for sid, s in sessions.items():
        if per_session.get(sid, 0) != s["n_frames"]:
            problems.append(f"session {sid}: sessions table says {s['n_frames']} frames, frames table has "
                            f"{per_session.get(sid, 0)}")
    _check_shards(root, doc, frames, sessions, listed, problems, check_images)
    counts = doc.get("counts", {})
    if counts.get("frames") is not None and counts["frames"] != len(frames):
        problems.append(f"{MANIFEST}: counts {counts['frames']} frames, frames table has {len(frames)}")
    if counts.get("sessions") is not None and counts["sessions"] != len(listed):
        problems.append(f"{MANIFEST}: counts {counts['sessions']} sessions, lists {len(listed)}")
    if deep:
        _deep(root, doc, sessions, problems)
    return problems


def _validate_remote(url: str, check_images: bool, deep: bool) -> list[str]:
    where = remote.join(url, MANIFEST)
    try:
        data = remote.read_optional(where)
    except remote.RemoteError as exc:
        return [str(exc)]
    if data is None:
        return [f"{where}: missing (not a vtdex store?)"]
    try:
        doc = parse_manifest(data, where)
        validate_manifest(doc, source=where)
        local = remote.mirror(url, data, doc)
    except ManifestError as exc:
        return exc.lines()
    except remote.RemoteError as exc:
        return [str(exc)]
    try:
        prefix = str(local)
        return [line.replace(prefix, url) for line in validate_store(local, check_images, deep)]
    finally:
        shutil.rmtree(local, ignore_errors=True)  # this run's mirror (every byte of the store)


def _schema_known(pf: pq.ParquetFile, kind: str, doc: dict) -> bool:
    """Whether a table part has the schema of its kind at one of the store's versions (a store appended to
    after an upgrade holds parts of several)."""
    actual = pf.schema_arrow.remove_metadata()
    return any(actual.equals(table_schema(kind, v).remove_metadata()) for v in range(1, doc["schema_version"] + 1))


def _read_tables(root: Path, doc: dict, problems: list[str]) -> tuple[dict[str, dict], list[dict]]:
    """``{session: {n_frames, split, image_height, image_width}}`` and the frames rows' locations."""
    sessions: dict[str, dict] = {}
    frames: list[dict] = []
    for entry in doc["tables"]:
        kind, name = entry["kind"], entry["name"]
        try:
            pf = pq.ParquetFile(root / name)
        except (OSError, pa.ArrowException) as exc:
            problems.append(f"{name}: not a readable Parquet file ({exc})")
            continue
        if not _schema_known(pf, kind, doc):
            problems.append(f"{name}: schema differs from schemas/tables/{kind}.json (versions 1..{doc['schema_version']})")
            continue
        if pf.metadata.num_rows != entry.get("rows", pf.metadata.num_rows):
            problems.append(f"{name}: {pf.metadata.num_rows} rows, manifest says {entry['rows']}")
        try:
            if kind == "sessions":
                cols = ["session_id", "n_frames", "split", "image_height", "image_width"]
                for r in pf.read(columns=cols).to_pylist():
                    sessions[r["session_id"]] = r
            elif kind == "frames":
                cols = ["session_id", "shard", "key", "image_offset", "image_bytes"]
                rows = pf.read(columns=cols).to_pylist()
                frames.extend(rows)
                n_sessions = len({r["session_id"] for r in rows})
                if pf.num_row_groups != n_sessions:
                    problems.append(f"{name}: {pf.num_row_groups} row groups for {n_sessions} sessions (expected one each)")
        except (OSError, pa.ArrowException) as exc:
            problems.append(f"{name}: its columns cannot be read ({type(exc).__name__}: {exc})")
    return sessions, frames


def _check_shards(root: Path, doc: dict, frames: list[dict], sessions: dict[str, dict], listed: set[str],
                  problems: list[str], check_images: bool) -> None:
    by_shard: dict[str, list[dict]] = {}
    for r in frames:
        by_shard.setdefault(r["shard"], []).append(r)
    names = {s["name"] for s in doc["shards"]}
    for shard in sorted(set(by_shard) - names):
        problems.append(f"frames table points to {shard}, which the manifest does not list")
    samples_of: Counter = Counter()
    for entry in doc["shards"]:
        name, split = entry["name"], entry["split"]
        if parse_shard_name(name) not in (None, split):
            problems.append(f"{name}: the manifest lists it as {split}, its name as {parse_shard_name(name)}")
        f = root / name
        try:
            keys = {m.split(".", 1)[0] for m in member_index(str(f))}
        except (tarfile.TarError, OSError) as exc:
            problems.append(f"{name}: not a readable tar ({exc})")
            continue
        if len(keys) != entry["samples"]:
            problems.append(f"{name}: {len(keys)} samples, manifest says {entry['samples']}")
        in_shard = Counter(k.rsplit("_", 1)[0] for k in keys)
        samples_of.update(in_shard)
        strangers = set(in_shard) - listed
        if strangers:
            problems.append(f"{name}: samples of sessions not in the manifest: {sorted(strangers)[:3]}")
        wrong = sorted(sid for sid in set(in_shard) & set(sessions) if sessions[sid]["split"] != split)
        if wrong:
            problems.append(f"{name}: a {split} shard in the manifest, holding samples of {len(wrong)} session(s) of "
                            f"another split in the sessions table ({wrong[0]}: {sessions[wrong[0]]['split']})")
        declared = entry.get("sessions")
        if declared is not None and set(declared) != set(in_shard):
            problems.append(f"{name}: the manifest says it holds sessions {sorted(declared)[:3]}, its samples are of "
                            f"{sorted(in_shard)[:3]}")
        if check_images:
            files = ShardFiles()
            try:
                for r in by_shard.get(name, []):
                    if r["image_bytes"] and files.read(str(f), r["image_offset"], 2) != b"\xff\xd8":
                        problems.append(f"{name}: frame {r['key']}: no JPEG at byte {r['image_offset']}")
                        break
            finally:
                files.close()
    for sid, s in sorted(sessions.items()):
        if samples_of.get(sid, 0) != s["n_frames"]:
            problems.append(f"session {sid}: sessions table says {s['n_frames']} frames, the shards hold "
                            f"{samples_of.get(sid, 0)} samples of it")


# -- --deep ----------------------------------------------------------------------------------------------------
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


def _deep(root: Path, doc: dict, sessions: dict[str, dict], problems: list[str]) -> None:
    """Every column of every table, every member of every sample."""
    shard_split = {s["name"]: s["split"] for s in doc["shards"]}
    by_shard: dict[str, list[dict]] = {}
    unread: set[str] = set()  # sessions whose frames rows cannot be read: their samples are not compared
    for entry in doc["tables"]:
        capped = _Capped(entry["name"], problems)
        try:
            pf = pq.ParquetFile(root / entry["name"])
        except (OSError, pa.ArrowException):
            continue  # reported above
        if not _schema_known(pf, entry["kind"], doc):
            continue  # reported above: its columns are not the ones compared here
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
        return  # reported above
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


# -- command line ----------------------------------------------------------------------------------------------
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("validate", help="check a store's checksums, counts, splits and schemas",
                       description="Check a store: manifest schema, every file's size and sha256, table schemas and "
                       "row counts, one row group per session, shard sample counts, splits and image offsets, per-session "
                       "frame counts in the tables and the shards, stale temporary manifests. Exits 1 and lists the "
                       "first 20 problems when anything is wrong.")
    p.add_argument("store", type=store_arg, help="store folder or URL (s3://bucket/store)")
    p.add_argument("--deep", action="store_true",
                   help="also read every column of every table and every member of every sample (each image "
                   "decoded, each .npy and json member compared with its frames row), and compare splits and frame "
                   "counts between the tables, the shards and the manifest: finds damage that re-synced checksums "
                   "hide; reads the whole store")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    problems = validate_store(args.store, deep=args.deep)
    if problems:
        print(f"{args.store}: {len(problems)} problem(s)", file=sys.stderr)
        for p in problems[:20]:
            print(f"  - {p}", file=sys.stderr)
        if len(problems) > 20:
            print(f"  ... and {len(problems) - 20} more", file=sys.stderr)
        return 1
    doc = read_manifest(remote.join(args.store, MANIFEST))
    print(f"{args.store}: ok ({len(doc['sessions'])} sessions, {doc.get('counts', {}).get('frames', 0)} frames, "
          f"{len(doc['shards'])} shards{', deep' if args.deep else ''})")
    return 0
