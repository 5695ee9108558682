"""``vtdata validate STORE``: checksums, counts and schemas of a store; lists the first problems."""

from __future__ import annotations

import argparse
import json
import sys
import tarfile
from collections import Counter
from pathlib import Path

import pyarrow.parquet as pq

from vtdata.store.files import sha256_file
from vtdata.store.manifest import MANIFEST, SCHEMA_VERSION, ManifestError, validate_manifest
from vtdata.store.reader import ShardFiles, member_index
from vtdata.tables import table_schema


def validate_store(root: str | Path, check_images: bool = True) -> list[str]:
    """All problems found (empty when the store is sound)."""
    root = Path(root)
    path = root / MANIFEST
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        validate_manifest(doc, source=str(path))
    except FileNotFoundError:
        return [f"{path}: missing (not a vtdex store?)"]
    except (json.JSONDecodeError, ManifestError) as exc:
        return [f"{path}: {exc}"]
    if doc["schema_version"] > SCHEMA_VERSION:
        return [f"{path}: store schema version {doc['schema_version']} is newer than this vtdex ({SCHEMA_VERSION})"]
    problems: list[str] = []
    for entry in doc["tables"] + doc["shards"]:
        f = root / entry["name"]
        if not f.is_file():
            problems.append(f"{entry['name']}: listed in the manifest but missing")
        elif f.stat().st_size != entry["bytes"]:
            problems.append(f"{entry['name']}: {f.stat().st_size} bytes, manifest says {entry['bytes']}")
        elif sha256_file(f) != entry["sha256"]:
            problems.append(f"{entry['name']}: sha256 differs from the manifest (file changed or corrupt)")
    if problems:
        return problems
    sessions, frames = _read_tables(root, doc, problems)
    listed = set(doc["sessions"])
    if set(sessions) != listed:
        problems.append(f"sessions table holds {len(sessions)} sessions, manifest lists {len(listed)}"
                        f" (differ: {sorted(set(sessions) ^ listed)[:5]})")
    per_session = Counter(r["session_id"] for r in frames)
    for sid, n in sessions.items():
        if per_session.get(sid, 0) != n:
            problems.append(f"session {sid}: sessions table says {n} frames, frames table has {per_session.get(sid, 0)}")
    _check_shards(root, doc, frames, listed, problems, check_images)
    total = doc.get("counts", {}).get("frames")
    if total is not None and total != len(frames):
        problems.append(f"manifest counts {total} frames, frames table has {len(frames)}")
    return problems


def _read_tables(root: Path, doc: dict, problems: list[str]) -> tuple[dict[str, int], list[dict]]:
    sessions: dict[str, int] = {}
    frames: list[dict] = []
    for entry in doc["tables"]:
        kind, name = entry["kind"], entry["name"]
        pf = pq.ParquetFile(root / name)
        actual = pf.schema_arrow.remove_metadata()
        versions = range(1, doc["schema_version"] + 1)  # a store appended to after an upgrade holds parts of several
        if not any(actual.equals(table_schema(kind, v).remove_metadata()) for v in versions):
            problems.append(f"{name}: schema differs from schemas/tables/{kind}.json (versions 1..{doc['schema_version']})")
            continue
        if pf.metadata.num_rows != entry.get("rows", pf.metadata.num_rows):
            problems.append(f"{name}: {pf.metadata.num_rows} rows, manifest says {entry['rows']}")
        if kind == "sessions":
            for r in pf.read(columns=["session_id", "n_frames"]).to_pylist():
                sessions[r["session_id"]] = r["n_frames"]
        elif kind == "frames":
            cols = ["session_id", "shard", "key", "image_offset", "image_bytes"]
            frames.extend(pf.read(columns=cols).to_pylist())
            ids = pf.read(columns=["session_id"]).column(0).to_pylist()
            if pf.num_row_groups != len(set(ids)):
                problems.append(f"{name}: {pf.num_row_groups} row groups for {len(set(ids))} sessions (expected one each)")
    return sessions, frames


def _check_shards(root: Path, doc: dict, frames: list[dict], listed: set[str], problems: list[str], check_images: bool) -> None:
    by_shard: dict[str, list[dict]] = {}
    for r in frames:
        by_shard.setdefault(r["shard"], []).append(r)
    names = {s["name"] for s in doc["shards"]}
    for shard in sorted(set(by_shard) - names):
        problems.append(f"frames table points to {shard}, which the manifest does not list")
    for entry in doc["shards"]:
        f = root / entry["name"]
        try:
            keys = {name.split(".", 1)[0] for name in member_index(str(f))}
        except (tarfile.TarError, OSError) as exc:
            problems.append(f"{entry['name']}: not a readable tar ({exc})")
            continue
        if len(keys) != entry["samples"]:
            problems.append(f"{entry['name']}: {len(keys)} samples, manifest says {entry['samples']}")
        strangers = {k.rsplit("_", 1)[0] for k in keys} - listed
        if strangers:
            problems.append(f"{entry['name']}: samples of sessions not in the manifest: {sorted(strangers)[:3]}")
        if check_images:
            files = ShardFiles()
            try:
                for r in by_shard.get(entry["name"], []):
                    if r["image_bytes"] and files.read(str(f), r["image_offset"], 2) != b"\xff\xd8":
                        problems.append(f"{entry['name']}: frame {r['key']}: no JPEG at byte {r['image_offset']}")
                        break
            finally:
                files.close()


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("validate", help="check a store's checksums, counts and schemas",
                       description="Check a store: manifest schema, every file's size and sha256, table schemas and "
                       "row counts, one row group per session, shard sample counts and image offsets. Exits 1 and "
                       "lists the first 20 problems when anything is wrong.")
    p.add_argument("store", type=Path)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    problems = validate_store(args.store)
    if problems:
        print(f"{args.store}: {len(problems)} problem(s)", file=sys.stderr)
        for p in problems[:20]:
            print(f"  - {p}", file=sys.stderr)
        return 1
    doc = json.loads((args.store / MANIFEST).read_text())
    print(f"{args.store}: ok ({len(doc['sessions'])} sessions, {doc.get('counts', {}).get('frames', 0)} frames, "
          f"{len(doc['shards'])} shards)")
    return 0
