"""Reliability classes 7 and 8: stores. 7 an append at another ``--image-size`` (refused in one line naming
both sizes and the store, the store unchanged; ``--force`` rebuilds it and keeps the old one whole); 8
``vtdata validate --deep`` on stores tampered with their checksums re-synced (a damaged JPEG body, changed or
zeroed column values, a removed row, a wrong ``n_frames``, a swapped split, an unknown table kind, a manifest
that is not JSON, a stale temporary manifest, a deleted or truncated shard): each named in a problem line.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from benchmarks._hostile import (
    change_column_value,
    damage_jpeg_body,
    jpeg_noise,
    resync,
    rewrite_parquet,
    swap_split,
    table_part,
    zero_column_pages,
)
from benchmarks.reliability_checks import check_ingest, check_refused, digest, stored, validated
from benchmarks.reliability_harness import NotMeasured, Result, Verdict, cached, case, ingest, vtdata, work
from benchmarks.reliability_inputs import base_store, good
from vtdata.store.manifest import MANIFEST


# 7. append at another --image-size --------------------------------------------------------------------------------
@cached
def store32() -> Path:
    store = work("store32")
    r = ingest(list(good(0)), store)
    if r.rc != 0:
        raise RuntimeError(f"the 32 px store failed: {r.err.strip()[:200]}")
    return store


def _size_case(d: Path, size: int, sources: list[Path], *extra: str) -> Result:
    store = d / "store"
    shutil.copytree(store32(), store)
    before = digest(store)
    res = ingest(sources, store, *extra, size=size)
    v = Verdict()
    check_refused(res, store, before, v, must=("32x32", f"{size}x{size}", str(store)))
    return Result([res], v, 2)


case(7, "append a new recording at 48")(lambda d: _size_case(d, 48, list(good(1))))
case(7, "append a new recording at 16")(lambda d: _size_case(d, 16, list(good(1))))
case(7, "re-ingest the stored recording at 48")(lambda d: _size_case(d, 48, list(good(0))))
case(7, "append at 48 with --workers 2")(lambda d: _size_case(d, 48, list(good(1)), "--workers", "2"))


@case(7, "--force at 48 (rebuild, old store kept)")
def _force_size(d: Path) -> Result:
    store = d / "store"
    shutil.copytree(store32(), store)
    before = digest(store)
    g = {**good(0), **good(1)}
    res = ingest(list(g), store, "--force", size=48)
    runs, v = [res], Verdict()
    rows = stored(store)
    check_ingest(res, store, runs, v, good=g)
    if any(r["image_width"] != 48 for r in rows.values()):
        v.problems.append("the rebuilt store is not at 48 px")
    backup = store.with_name("store.bak-0")
    if digest(backup) != before:
        v.silent.append("the previous store was not kept unchanged at store.bak-0")
    else:
        validated(backup, runs, v)
    return Result(runs, v, 0)


# 8. validate --deep on tampered stores -----------------------------------------------------------------------------
def _manifest(store: Path) -> dict:
    return json.loads((store / MANIFEST).read_text())


def t_jpeg_body(store: Path) -> str:
    return damage_jpeg_body(store)["shard"]


def t_frame_row_removed(store: Path) -> str:
    name = table_part(store, "frames")
    rewrite_parquet(store, name, lambda groups, schema: [groups[0].slice(0, groups[0].num_rows - 1), *groups[1:]])
    resync(store, name)
    return name


def t_n_frames(store: Path) -> str:
    name = table_part(store, "sessions")

    def edit(groups, schema):
        i = schema.get_field_index("n_frames")
        n = groups[0]["n_frames"].to_pylist()
        groups[0] = groups[0].set_column(i, schema.field(i), pa.array([x + 5 for x in n], schema.field(i).type))
        return groups

    rewrite_parquet(store, name, edit)
    resync(store, name)
    return name


def t_unknown_kind(store: Path) -> str:
    doc = _manifest(store)
    doc["tables"][0]["kind"] = "gossip"
    (store / MANIFEST).write_text(json.dumps(doc))
    return "gossip"


def t_not_json(store: Path) -> str:
    (store / MANIFEST).write_bytes(b"{not json")
    return MANIFEST


def t_binary(store: Path) -> str:
    (store / MANIFEST).write_bytes(b"\x89\xff\x00binary")
    return MANIFEST


def t_stale_temp(store: Path) -> str:
    stale = store / f".{MANIFEST}.tmp-999999"
    stale.write_text("{}")
    t = (store / MANIFEST).stat().st_mtime - 60
    os.utime(stale, (t, t))
    return stale.name


def t_shard_deleted(store: Path) -> str:
    name = _manifest(store)["shards"][-1]["name"]
    (store / name).unlink()
    return name


def t_shard_truncated(store: Path) -> str:
    name = _manifest(store)["shards"][0]["name"]
    with open(store / name, "r+b") as fh:
        fh.truncate((store / name).stat().st_size // 2)
    return name


def t_mask_member(store: Path) -> str:
    """A JPEG body replaced by one of another size (header and all), checksum re-synced."""
    name = _manifest(store)["shards"][0]["name"]
    rows = [r for r in pq.read_table(store / "tables" / "frames").to_pylist() if r["shard"] == name]
    r = rows[1]
    other = jpeg_noise(99, 16, 16, quality=10)
    data = bytearray((store / name).read_bytes())
    if len(other) > r["image_bytes"]:
        raise NotMeasured("the replacement JPEG does not fit")
    data[r["image_offset"]: r["image_offset"] + len(other)] = other
    (store / name).write_bytes(bytes(data))
    resync(store, name)
    return name


ALSO = {"sessions": ("sessions table",), "frames": ("frames table",)}
"""A table's part may also be named by its table (``sessions table says ...``)."""


def _validate_case(d: Path, tamper: Callable[[Path], str]) -> Result:
    store = d / "store"
    shutil.copytree(base_store(), store)
    part = tamper(store)
    names = [part, *ALSO.get(part.split("/")[1] if part.startswith("tables/") else "", ())]
    deep = vtdata("validate", "--deep", store)
    plain = vtdata("validate", store)
    v = Verdict()
    problems = [line.strip() for line in deep.lines() if line.strip().startswith("- ")]
    if deep.rc == 0:
        v.silent.append("validate --deep says ok")
    elif deep.rc == 1:
        if not problems:
            v.problems.append("no problem lines")
        elif not any(n in p for p in problems for n in names):
            v.problems.append(f"no problem line names {' or '.join(names)}")
        elif any("\n" in p for p in problems):
            v.problems.append("a problem spans lines")
        v.notes.append(f"{len(problems)} problem line(s); plain validate exit {plain.rc}")
    return Result([deep, plain], v, 1, first=problems[0] if problems else None)


for _case_name, _case_fn in [("damaged JPEG body, checksum re-synced", t_jpeg_body),
                   ("changed value in a non-key column, re-synced", change_column_value),
                   ("zeroed bytes in a column's pages, re-synced", zero_column_pages),
                   ("a frames row removed, re-synced", t_frame_row_removed),
                   ("sessions.n_frames changed, re-synced", t_n_frames),
                   ("JPEG replaced by a smaller image, re-synced", t_mask_member),
                   ("swapped split in the manifest", swap_split),
                   ("unknown table kind", t_unknown_kind),
                   ("manifest not JSON (text)", t_not_json),
                   ("manifest not JSON (binary)", t_binary),
                   ("stale temporary manifest", t_stale_temp),
                   ("a shard deleted", t_shard_deleted),
                   ("a shard truncated", t_shard_truncated)]:
    case(8, _case_name)(lambda d, fn=_case_fn: _validate_case(d, fn))
