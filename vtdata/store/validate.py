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

This module holds the fast checks and the command; the ``--deep`` reading is :mod:`vtdata.store.validate_deep`.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tarfile
from collections import Counter
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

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
from vtdata.store.validate_deep import validate_deep
from vtdata.tables import schema_known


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
        validate_deep(root, doc, sessions, problems)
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
        if not schema_known(pf.schema_arrow, kind, doc["schema_version"]):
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
