"""Store upkeep: ``vtdata rm``, ``merge``, ``resplit``, ``migrate`` (vtdata.upkeep), locally and on S3."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import vtdata
from tests.cli import run as run_cli
from tests.records import session_record
from vtdata.store import remote
from vtdata.store.copy import session_parts
from vtdata.store.lock import StoreLock, StoreLocked
from vtdata.store.manifest import SCHEMA_VERSION, load_manifest
from vtdata.store.shard import Frame, npy_bytes
from vtdata.store.split import assign_splits
from vtdata.store.validate import validate_store
from vtdata.upkeep import UpkeepError, merge_stores, migrate, remove_sessions, resplit
from vtdata.upkeep.where import WhereError, compile_where

FIXTURES = Path(__file__).parent / "fixtures"
BIN = Path(sys.executable).parent
TASKS = ["lever", "faucet", "lever", "bottle_cap", "faucet", "lever"]


def _ids(k: int, salt: str = "") -> list[str]:
    return [hashlib.sha256(f"{salt}{i}".encode()).hexdigest()[:16] for i in range(k)]


def _frames(n: int, seed: int):
    import cv2

    rng = np.random.default_rng(seed)
    for i in range(n):
        img = rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)
        tac = (rng.random(20) > 0.7).astype(np.uint8)
        yield Frame({"timestamp_ns": i * 33_000_000, "tactile": tac.tolist(), "tactile_raw": rng.random(20).tolist(),
                     "task_id": 0}, {"jpg": cv2.imencode(".jpg", img)[1].tobytes(), "tactile.npy": npy_bytes(tac)})


def _store(root, k: int = 6, salt: str = "", shard_bytes: int = 18_000, side: int = 32) -> list[str]:
    """``k`` sessions of 4 frames, two to a shard (each session ~9 KB), tasks from TASKS, the last one val."""
    ids = _ids(k, salt)
    with vtdata.Writer(root, shard_bytes=shard_bytes, image_size=(side, side)) as w:
        for j, sid in enumerate(ids):
            w.add_session(session_record(sid, split="val" if j == k - 1 else "train", task=TASKS[j % len(TASKS)],
                                         subject=f"s{j % 2}"), _frames(4, j + len(salt) * 100))
    return ids


def _content(root) -> dict:
    """Per session: its row (less the split), its frames' own rows and members, its streams; and its split."""
    doc = load_manifest(root)
    out = {}
    for sid in doc["sessions"]:
        record, frames, streams = session_parts(root, sid)
        row = record.row()
        split = row.pop("split")
        out[sid] = (json.dumps(row, sort_keys=True, default=str), [(json.dumps(f.row, sort_keys=True), f.members)
                                                                   for f in frames], streams.to_pylist(), split)
    return out


def _files(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".vtdata.lock"}


def _listed(root) -> dict[str, str]:
    doc = load_manifest(root)
    return {e["name"]: e["sha256"] for e in (*doc["shards"], *doc["tables"])}


def test_rm_rewrites_only_the_files_that_held_the_session(tmp_path):
    root = tmp_path / "store"
    ids = _store(root)
    before, listed = _content(root), _listed(root)
    assert len([n for n in listed if n.startswith("shards/train")]) == 3  # two sessions a shard
    files = _files(root)
    dry = run_cli("vtdata", "rm", root, ids[2], "--dry-run")
    assert dry.returncode == 0 and "would remove 1 session(s)" in dry.stdout and _files(root) == files
    r = run_cli("vtdata", "rm", root, ids[2], check=True)
    assert "write 1 session(s) again" in r.stdout
    assert validate_store(root, deep=True) == []
    after = _content(root)
    assert set(after) == set(before) - {ids[2]} and all(after[s] == before[s] for s in after)  # same rows and bytes
    now = _listed(root)
    kept = {n: h for n, h in listed.items() if n in now}
    assert len(kept) == len(listed) - 3 and all(now[n] == h for n, h in kept.items())  # untouched files: same sha256
    # (3: the shard that held it with another session, and their publishing's sessions and frames parts)
    on_disk = {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()} - {"manifest.json"}
    assert on_disk == set(now)  # the retired files are gone
    ds = vtdata.open(root)
    assert len(ds) == 20 and ids[2] not in set(ds.sessions.session_id)
    # --where: the sessions matching it, with the ids given
    report = remove_sessions(root, [ids[0]], where="task == 'faucet' and subject == 's1'")
    assert sorted(report.removed) == sorted([ids[0], ids[1]]) and validate_store(root, deep=True) == []
    assert set(_content(root)) == set(before) - {ids[0], ids[1], ids[2]}


def test_rm_refusals_write_nothing(tmp_path):
    root = tmp_path / "store"
    ids = _store(root, k=3)
    files = _files(root)
    for args, said in [((ids[0], "0123456789abcdef"), "no session 0123456789abcdef in this store; nothing removed"),
                       (("--where", "tsk == 'lever'"), "no sessions column 'tsk'; columns: calibration"),
                       (("--where", "__import__('os').system('true')"), "Call is not allowed"),
                       ((), "name the sessions to remove")]:
        r = run_cli("vtdata", "rm", root, *args)
        assert r.returncode == 1 and said in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = run_cli("vtdata", "rm", tmp_path / "nowhere", ids[0])
    assert r.returncode == 1 and "not a vtdex store" in r.stderr and not (tmp_path / "nowhere").exists()
    with StoreLock(root):  # a live writer: refused in one line naming it
        r = run_cli("vtdata", "rm", root, ids[0])
        assert r.returncode == 1 and f"pid {os.getpid()}" in r.stderr
    assert _files(root) == files
    assert "nothing to change" in run_cli("vtdata", "rm", root, "--where", "task == 'none'").stdout


def test_where_expressions():
    cols = ["task", "duration_s", "success", "subject"]
    row = {"task": "lever", "duration_s": 1.5, "success": None, "subject": "s1"}
    for text, want in [("task == 'lever'", True), ("task in ('faucet', 'lever')", True), ("task not in ['lever']", False),
                       ("1 < duration_s <= 2", True), ("duration_s > 2 or subject != 's2'", True),
                       ("not (task == 'lever')", False), ("success == True", False), ("success == None", True),
                       ("duration_s > 'a'", False), ("duration_s > -1", True)]:
        assert compile_where(text, cols)(row) is want, text
    for text in ("task.upper() == 'X'", "task[0] == 'l'", "lambda: 1", "task ==", "(x := 1)", "task is None"):
        with pytest.raises(WhereError):
            compile_where(text, cols)


def _fault(args, fault):
    return subprocess.run([str(BIN / "vtdata"), *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, remote.FAULT_ENV: fault}, timeout=300)


@pytest.mark.parametrize("command", ["rm", "merge"])
def test_killed_anywhere_leaves_the_old_or_the_new_store(tmp_path, command):
    root = tmp_path / "store"
    ids = _store(root)
    if command == "rm":
        args = ["rm", root, ids[2], ids[5]]
    else:
        _store(tmp_path / "other", k=3, salt="b")
        args = ["merge", tmp_path / "other", "--out", root]
    old = _content(root)
    for fault, lands in (("before-commit", False), ("after-commit", True)):
        work = tmp_path / fault
        shutil.copytree(root, work)
        argv = [work if a == root else a for a in args]
        r = _fault(argv, fault)
        assert r.returncode == 137, r.stderr
        assert validate_store(work, deep=True) == []
        got = _content(work)
        assert (got != old) == lands, fault
        # the next run takes over the dead run's lock, finishes the change and leaves no unlisted file
        redo = run_cli("vtdata", *argv)
        assert "took over the lock" in redo.stderr
        if fault == "after-commit" and command == "rm":  # done already: its sessions are gone
            assert redo.returncode == 1 and "no session" in redo.stderr
        else:
            assert redo.returncode == 0 and ("add 0 session(s)" in redo.stdout) == lands, redo.stdout
        listed = set(_listed(work))
        assert {str(p.relative_to(work)) for p in work.rglob("*") if p.is_file()} - {"manifest.json"} == listed
        final = _content(work)
        assert validate_store(work, deep=True) == [] and final != old and (final == got or not lands)


def test_merge_dedups_keeps_splits_and_refuses_other_image_sizes(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    ids_a, ids_b = _store(a, k=3), _store(b, k=3, salt="b")
    # b also holds one of a's sessions (same id: the same recording)
    record, frames, streams = session_parts(a, ids_a[0])
    with vtdata.Writer(b, image_size=(32, 32)) as w:
        w.add_session(record, frames, streams)
    r = run_cli("vtdata", "merge", a, b, "--out", tmp_path / "m", check=True)
    assert "add 6 session(s) (1 already there or given twice, skipped)" in r.stdout
    merged, src = _content(tmp_path / "m"), {**_content(b), **_content(a)}
    assert merged == src and validate_store(tmp_path / "m", deep=True) == []
    assert sorted(load_manifest(tmp_path / "m")["sessions"]) == sorted(ids_a + ids_b)
    # into an existing store: only what it lacks
    r = run_cli("vtdata", "merge", b, "--out", a, check=True)
    assert "add 3 session(s) (1 already there" in r.stdout and set(_content(a)) == set(merged)
    # another image size: one line naming both stores, nothing written
    _store(tmp_path / "c", k=2, salt="c", side=24)
    r = run_cli("vtdata", "merge", a, tmp_path / "c", "--out", tmp_path / "m2")
    assert r.returncode == 1 and "image size [24, 24] differs from" in r.stderr and str(tmp_path / "c") in r.stderr
    assert not (tmp_path / "m2").exists()
    # --resplit: the merged sessions' split drawn anew (and recorded)
    merge_stores([a, b], tmp_path / "m3", resplit_as={"val_fraction": 0.5, "split_seed": 1, "by": "task"})
    doc = load_manifest(tmp_path / "m3")
    assert doc["split"] == {"by": "task", "val_fraction": 0.5, "split_seed": 1}
    s = vtdata.open(tmp_path / "m3").sessions
    assert (s.groupby("task").split.nunique() == 1).all() and set(s.split) == {"train", "val"}
    with pytest.raises(UpkeepError, match="merge, then `vtdata resplit`"):
        merge_stores([b], a, resplit_as={"val_fraction": 0.5, "split_seed": 1})


def test_resplit_moves_sessions_and_the_loader_follows(tmp_path):
    root = tmp_path / "store"
    ids = _store(root)
    before = _content(root)
    r = run_cli("vtdata", "resplit", root, "--val-fraction", "0.5", "--split-seed", "3", check=True)
    want = assign_splits({s: s for s in ids}, 3, 0.5)
    assert "split by session" in r.stdout and validate_store(root, deep=True) == []
    after = _content(root)
    assert {s: v[3] for s, v in after.items()} == want
    assert all(after[s][:3] == before[s][:3] for s in ids)  # the same rows and bytes, in the other split
    assert load_manifest(root)["split"] == {"by": "session", "val_fraction": 0.5, "split_seed": 3}
    assert "(drawn by resplit: by session, val fraction 0.5, seed 3)" in run_cli("vtdata", "info", root, "--no-sensors").stdout
    ds = vtdata.open(root)
    assert set(ds.frames(filter={"split": "val"}, pandas=True).session_id) == {s for s, v in want.items() if v == "val"}
    n_val = 4 * sum(v == "val" for v in want.values())
    assert len(next(iter(ds.torch("val", fields=("tactile",), batch_size=n_val)))["tactile"]) == n_val
    files = _files(root)
    assert "nothing to change" not in run_cli("vtdata", "resplit", root, "--val-fraction", "0.5", "--split-seed", "3").stdout
    assert _files(root) == files  # the same split again: nothing written
    resplit(root, 0.4, split_seed=0, by="task")
    s = vtdata.open(root).sessions
    assert (s.groupby("task").split.nunique() == 1).all() and validate_store(root, deep=True) == []
    r = run_cli("vtdata", "resplit", root, "--val-fraction", "1.5")
    assert r.returncode == 1 and "expected a fraction in [0, 1]" in r.stderr


@pytest.mark.parametrize("version", range(1, SCHEMA_VERSION))
def test_migrate_every_fixture_version(tmp_path, version):
    root = tmp_path / "store"
    shutil.copytree(FIXTURES / f"store_v{version}", root)
    before = _content(root)
    r = run_cli("vtdata", "migrate", root, check=True)
    assert f"schema version {version} -> {SCHEMA_VERSION}" in r.stdout
    doc = load_manifest(root)
    assert doc["schema_version"] == SCHEMA_VERSION and validate_store(root, deep=True) == []
    assert _content(root) == before  # the values as stored (the columns added since: null before and after)
    files = _files(root)
    assert "already at schema version" in run_cli("vtdata", "migrate", root, check=True).stdout and _files(root) == files
    migrate(FIXTURES / f"store_v{version}", out=tmp_path / "out")
    assert _content(tmp_path / "out") == before and validate_store(tmp_path / "out", deep=True) == []


def test_upkeep_on_object_storage(bucket, tmp_path):
    local = tmp_path / "local"
    ids = _store(local)
    url = f"{bucket}/store"
    merge_stores([local], url)
    listed = _listed(url)
    before = _content(local)
    remove_sessions(url, [ids[2]])
    assert validate_store(url, deep=True) == []
    now = _listed(url)
    assert all(now[n] == h for n, h in listed.items() if n in now) and len(set(listed) - set(now)) == 3
    fs, base = remote.filesystem(url)
    assert {p[len(base) + 1:] for p in fs.find(base)} - {"manifest.json"} == set(now)  # retired objects removed
    resplit(url, 0.5, split_seed=3)
    got = _content(url)
    assert {s: v[:3] for s, v in got.items()} == {s: v[:3] for s, v in before.items() if s != ids[2]}
    # killed before its manifest: the store is the old one
    r = _fault(["rm", url, ids[0]], "before-commit")
    assert r.returncode == 137 and _content(url) == got and validate_store(url, deep=True) == []
    with remote.RemoteLock(url), pytest.raises(StoreLocked, match=f"pid {os.getpid()}"):
        remove_sessions(url, [ids[0]])
    # a store of an earlier version on the storage, migrated there
    old = f"{bucket}/v4"
    fs.put(str(FIXTURES / "store_v4"), old.split("://", 1)[1], recursive=True)
    want = _content(FIXTURES / "store_v4")
    assert "schema version 4 ->" in run_cli("vtdata", "migrate", old, check=True).stdout
    assert load_manifest(old)["schema_version"] == SCHEMA_VERSION and _content(old) == want
    assert validate_store(old, deep=True) == []
