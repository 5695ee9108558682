"""Stores on object storage: a real S3 endpoint (moto's server on loopback, started by the fixture)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import vtdata
from tests.cli import run as run_cli
from vtdata.store import remote
from vtdata.store.lock import RunId, StoreLocked

BIN = Path(sys.executable).parent
INGEST = ["--image-size", "32", "--shard-mb", "0.05", "--no-progress"]


def cli(*args, env=None, check=True):
    """``vtdata ARGS``: in this process, or with ``env`` (faults, credentials: read by a process as it starts)
    in a process of the console script."""
    if env is None:
        r = run_cli("vtdata", *args)
    else:
        r = subprocess.run([str(BIN / "vtdata"), *map(str, args)], capture_output=True, text=True,
                           env={**os.environ, **env}, timeout=300)
    if check and r.returncode:
        raise AssertionError(f"vtdata {' '.join(map(str, args))}: exit {r.returncode}\n{r.stderr[-2000:]}")
    return r


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    cli("synth", "--world", "visible", "--sessions", 3, "--seconds", 1.5, "--size", "80x60", "--seed", 5, "--out", out)  # the shard counts below are these bytes
    return sorted(out.glob("*.mcap"))


def objects(url: str, lock: bool = False) -> dict[str, bytes]:
    """The store's objects (without its lock unless ``lock``)."""
    fs, base = remote.filesystem(url)
    found = {p[len(base) + 1:]: fs.cat_file(p) for p in fs.find(base)}
    return found if lock else {k: v for k, v in found.items() if k != ".vtdata.lock"}


def local_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file() and p.name != ".vtdata.lock"}


def test_ingest_to_s3_gives_the_local_store_byte_for_byte(recordings, bucket, tmp_path):
    url = f"{bucket}/glove/store"
    staging = remote.cache_root() / "staging"
    before = set(staging.glob("*"))  # other tests' runs on this worker, killed ones included
    cli("ingest", *recordings, "--out", url, *INGEST)
    cli("ingest", *recordings, "--out", tmp_path / "local", *INGEST)
    stored = objects(url, lock=True)
    assert ".vtdata.lock" not in stored  # released
    assert stored == local_files(tmp_path / "local")
    assert len([n for n in stored if n.startswith("shards/")]) >= 2
    assert "ok (3 sessions" in cli("validate", url, "--deep").stdout
    info = cli("info", url, "--no-sensors").stdout
    assert "3 sessions" in info or "sessions: 3" in info or "3" in info.splitlines()[0]
    again = cli("ingest", *recordings, "--out", url, *INGEST)  # appending: every recording already present
    assert "0 ingested, 3 already present" in again.stdout
    assert objects(url) == stored
    # no staging folder of these runs left in the cache
    assert set(staging.glob("*")) <= before


def test_a_killed_writers_staging_folder_is_removed_by_the_next_writer(tmp_path, monkeypatch):
    monkeypatch.setenv("VTDATA_CACHE", str(tmp_path / "cache"))
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    first = remote.staging_folder("s3://b/store")
    (first / "part").write_bytes(b"x")
    killed = first.with_name(first.name.replace(f"-{os.getpid()}-", f"-{dead.stdout.strip()}-"))
    first.rename(killed)  # as a writer that process was would have left it
    live = remote.staging_folder("s3://b/other")  # this process's: alive
    second = remote.staging_folder("s3://b/store")
    assert not killed.exists() and live.is_dir() and second.is_dir()


@pytest.fixture(scope="module")
def stores(recordings, s3, tmp_path_factory):
    url = s3.bucket("shared-store") + "/store"
    local = tmp_path_factory.mktemp("local") / "store"
    cli("ingest", *recordings, "--out", url, *INGEST)
    cli("ingest", *recordings, "--out", local, *INGEST)
    return url, local


def test_loader_gives_the_same_batches_in_the_same_order(stores):
    url, local = stores
    kw = dict(fields=("image", "tactile", "key", "proprio"), batch_size=7, shuffle_buffer=50, seed=3, num_workers=2)
    a, b = list(vtdata.open(url).torch(**kw)), list(vtdata.open(local).torch(**kw))
    assert len(a) == len(b) > 3
    for x, y in zip(a, b):
        assert x["key"] == y["key"]
        for k in ("image", "tactile", "proprio"):
            assert np.array_equal(np.asarray(x[k]), np.asarray(y[k]))


def test_image_is_one_ranged_read_not_the_shard(stores, tmp_path, monkeypatch):
    url, local = stores
    monkeypatch.setenv("VTDATA_CACHE", str(tmp_path / "cache"))
    ds, dl = vtdata.open(url), vtdata.open(local)
    sid = dl.sessions.session_id.iloc[1]
    assert np.array_equal(ds.image(sid, 5), dl.image(sid, 5))
    assert ds.member_bytes(sid, 5, "tactile.npy") == dl.member_bytes(sid, 5, "tactile.npy")
    cached = [p.name for p in (tmp_path / "cache" / "objects").rglob("*") if p.is_file()]
    assert cached and all(n.endswith(".parquet") for n in cached)  # the frames table, no shard


def test_cache_is_bounded_and_checked(stores, tmp_path, monkeypatch):
    url, local = stores
    monkeypatch.setenv("VTDATA_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("VTDATA_CACHE_BYTES", "1")  # keep only the object just fetched
    kw = dict(fields=("tactile", "key"), batch_size=16, shuffle_buffer=0)
    keys = [k for b in vtdata.open(url).torch(**kw) for k in b["key"]]
    assert keys == [k for b in vtdata.open(local).torch(**kw) for k in b["key"]]
    tars = list((tmp_path / "cache" / "objects").rglob("*.tar"))
    assert len(tars) <= 1
    # a cached object is the manifest's bytes: a part changed on the storage is refused, not read
    entry = vtdata.open(url).stores[0].manifest["shards"][0]
    with pytest.raises(remote.RemoteError, match="do not match the manifest"):
        remote.fetch(f"{url}/{entry['name']}", "0" * 64, entry["bytes"])
    assert not list((tmp_path / "cache" / "objects").rglob(".*tmp*"))


def test_killed_between_parts_and_manifest_leaves_the_previous_store(recordings, bucket, tmp_path):
    url = f"{bucket}/store"
    cli("ingest", recordings[0], "--out", url, *INGEST)
    first = objects(url)
    before = first["manifest.json"]
    r = cli("ingest", *recordings[1:], "--out", url, *INGEST, env={remote.FAULT_ENV: "before-manifest"}, check=False)
    assert r.returncode == 137
    after = objects(url, lock=True)
    assert ".vtdata.lock" in after  # the killed run's
    assert after["manifest.json"] == before  # a reader sees the previous store, its parts all there...
    assert "ok (1 sessions" in cli("validate", url).stdout
    assert len(after) - 1 > len(first)  # ...beside the parts the killed run uploaded, which no manifest names
    # the rerun takes over the dead run's lock and ends with what one uninterrupted machine writes
    rerun = cli("ingest", *recordings[1:], "--out", url, *INGEST)
    assert "took over the lock" in rerun.stderr
    cli("ingest", recordings[0], "--out", tmp_path / "local", *INGEST)
    cli("ingest", *recordings[1:], "--out", tmp_path / "local", *INGEST)
    assert objects(url) == local_files(tmp_path / "local")


def test_one_writer_per_remote_store(bucket):
    url = f"{bucket}/store"
    with remote.RemoteLock(url), pytest.raises(StoreLocked, match=f"pid {os.getpid()}"):
        vtdata.Writer(url)
    # a lock of a process that is gone (this host) is taken over, with a line saying so
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = RunId(int(dead.stdout), RunId.new().host, None, "deadbeef", 0.0)
    remote.put(f"{url}/.vtdata.lock", stale.to_bytes())
    said = []
    lock = remote.RemoteLock(url).acquire(notice=said.append)
    assert lock.held and "no longer running" in said[0]
    lock.release()
    assert remote.read_optional(f"{url}/.vtdata.lock") is None


def test_missing_bucket_is_one_line_and_writes_nothing(recordings, s3):
    r = cli("ingest", recordings[0], "--out", "s3://no-such-bucket-here/store", *INGEST, check=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "the bucket does not exist" in r.stderr and "s3://no-such-bucket-here" in r.stderr
    with pytest.raises(remote.RemoteError, match="bucket does not exist"):
        vtdata.open("s3://no-such-bucket-here/store")
    r = cli("validate", "s3://no-such-bucket-here/store", check=False)
    assert r.returncode == 1 and "bucket does not exist" in r.stderr


def test_wrong_credentials_are_one_line(s3):
    from benchmarks._s3server import S3Server

    guarded = S3Server(auth=True)  # checks credentials: moto knows none, so every key is wrong
    try:
        env = {**guarded.env(), "AWS_ACCESS_KEY_ID": "WRONGKEY", "AWS_SECRET_ACCESS_KEY": "wrong"}
        r = cli("info", "s3://some-bucket/store", env=env, check=False)
        assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1
        assert "access denied" in r.stderr and "AWS_ACCESS_KEY_ID" in r.stderr
    finally:
        guarded.stop()


def test_server_stopped_during_an_epoch_is_an_error_not_a_hang(recordings, tmp_path, monkeypatch):
    from benchmarks._s3server import S3Server

    own = S3Server()
    try:
        for k, v in own.env().items():
            monkeypatch.setenv(k, v)
        monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")  # botocore's retries of a refused connection: ~9 s by default
        monkeypatch.setenv("VTDATA_CACHE", str(tmp_path / "cache"))
        url = own.bucket("stops") + "/store"
        cli("ingest", *recordings, "--out", url, *INGEST)
        batches = vtdata.open(url).torch("val", fields=("tactile", "key"), batch_size=4, shuffle_buffer=0)  # 2 shards
        it = iter(batches)
        next(it)  # the first shard is fetched
        own.stop()
        with pytest.raises(remote.RemoteError, match=r"s3://stops/store/shards/.*failed"):
            for _ in it:
                pass
        assert not list((tmp_path / "cache" / "objects").rglob(".*tmp*"))  # no partial object
        r = cli("ingest", *recordings, "--out", url, *INGEST, check=False)  # ingest into a dead endpoint
        assert r.returncode == 2 and "cannot be reached" in r.stderr
    finally:
        own.stop()


def test_a_failure_after_the_manifest_landed_does_not_fork_the_store(bucket, monkeypatch):
    """The manifest's PUT lands, then the publishing fails: the writer goes on from the storage's manifest
    (not its staging copy), so the next publishing neither reuses a part name nor drops the session."""
    from tests.test_store import _frames, _ids, _session

    url = f"{bucket}/store"
    a, b = _ids(2)
    w = vtdata.Writer(url, shard_bytes=1)  # every session closes (and publishes) its shard
    monkeypatch.setenv(remote.FAULT_ENV, "after-manifest-once")
    with pytest.raises(OSError, match="injected"):
        w.add_session(_session(a), _frames(3, 0))
    w.add_session(_session(b), _frames(3, 1))
    w.close()
    assert cli("validate", url, "--deep").stdout.startswith(f"{url}: ok (2 sessions")
    assert set(vtdata.open(url).sessions.session_id) == {a, b}


def _mark_worker_env(img, rng):
    """An augment run in the loader's workers: pixel (0, 0) says whether the worker sees the marker."""
    img = img.copy()
    img[0, 0, 0] = 255 if os.environ.get("VTDATA_TEST_WORKER_ENV") == "seen" else 0
    return img


def test_loader_workers_take_storage_settings_set_after_the_fork_server_started(recordings, tmp_path, monkeypatch):
    """The fork server keeps the environment it started with; credentials or an endpoint set later (a
    notebook, a test's S3 server) still reach the workers that read the shards."""
    from multiprocessing import forkserver

    cli("ingest", *recordings, "--out", tmp_path / "store", *INGEST)
    loader = vtdata.open(tmp_path / "store").torch("train", fields=("image",), batch_size=2, num_workers=1, seed=0,
                                                   augment=_mark_worker_env)
    forkserver.ensure_running()  # started (or already running) before the setting exists
    monkeypatch.setenv("VTDATA_TEST_WORKER_ENV", "seen")
    batch = next(iter(loader))
    assert (batch["image"][:, 0, 0, 0] == 255).all()
