"""Ingest reliability (issue 17): session info of the wrong shape fails its recording alone; one run
writes a store at a time (two real processes, a kill -9'd holder); no append at another image size."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from tests import cli
from tests.records import session_record
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.record import SessionRecord
from vtdata.ingest.run import ingest
from vtdata.names import safe_name
from vtdata.recording import open_recording
from vtdata.store.lock import LOCK, RunId, StoreLock, StoreLocked, this_host
from vtdata.store.rows import RowError
from vtdata.store.validate import validate_store
from vtdata.store.writer import StoreMismatch, Writer

T0 = 1_700_000_000_000_000_000
OPTS = IngestOptions(image_size=32)
_NO_INFO = object()


def _recording(path: Path, seed: int, info=_NO_INFO) -> Path:
    """A small MCAP recording (40 frames, 300 tactile messages) whose content depends on ``seed``."""
    jpg = cv2.imencode(".jpg", np.full((48, 64, 3), 10 + seed, np.uint8))[1].tobytes()
    with open_recording(path, "mcap") as rec:
        if info is not _NO_INFO:
            rec.session_info(info, stamp_ns=T0)
        for k in range(40):
            rec.image(T0 + k * 33_333_333, jpg)
        for j in range(300):
            rec.tactile(T0 + j * 5_000_000, np.full(20, 0.1 + seed / 1000, np.float32))
    return Path(rec.path)


def _sources(folder: Path, n: int) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        _recording(folder / f"r{k}", seed=k, info={"kind": "glove", "subject": f"s{k}"})
    return folder


def _cli(*args: str) -> subprocess.CompletedProcess:
    return cli.run("vtdata", *args)


def _sessions(store: Path) -> list[dict]:
    return [r for p in sorted((store / "tables" / "sessions").glob("*.parquet")) for r in pq.read_table(p).to_pylist()]


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _temporaries(store: Path) -> list[Path]:
    return list(store.rglob(".*.tmp*"))


# -- 1. session info of the wrong shape --------------------------------------------------------------------
@pytest.mark.parametrize("info,expect", [
    ({"subject": {"name": "ada"}}, ["'subject'", "a string or null", "an object"]),
    ({"kind": 7}, ["'kind'", "a string", "a number (7)"]),
    ({"kind": None}, ["'kind'", "a string (sessions.kind)", "null"]),
    ([1], ["a JSON object", "an array ([1])"]),
    (5, ["a JSON object", "a number (5)"]),
])
def test_session_info_of_the_wrong_shape_fails_its_recording_alone(tmp_path, info, expect):
    src = tmp_path / "src"
    src.mkdir()
    _recording(src / "a", 1, {"kind": "glove", "subject": "ada"})
    _recording(src / "b", 2, info)
    _recording(src / "c", 3)
    store = tmp_path / "store"
    for present in (0, 2):  # and the next run neither crashes nor repeats the good ones
        report = ingest([src], store, OPTS, progress=False)
        assert (report.count("ingested"), report.count("present"), report.failed) == (2 - present, present, 1)
        bad = next(o for o in report.outcomes if o.status == "failed")
        assert Path(bad.source).name == "b.mcap" and "\n" not in bad.message
        assert "b.mcap" in bad.message and "session info" in bad.message
        assert all(e in bad.message for e in expect), bad.message
        assert validate_store(store) == []
        assert sorted(Path(s["source_path"]).name for s in _sessions(store)) == ["a.mcap", "c.mcap"]
    assert not _temporaries(store)


def test_session_info_error_is_one_line_and_exit_status_1(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    _recording(src / "a", 1)
    _recording(src / "b", 2, {"subject": {"name": "ada"}})
    _recording(src / "c", 3)
    res = _cli("ingest", str(src), "--out", str(tmp_path / "store"), "--no-progress", "--image-size", "32")
    assert res.returncode == 1, res.stderr
    assert "2 ingested" in res.stdout and "1 failed" in res.stdout
    errors = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "b.mcap" in errors[0] and "'subject'" in errors[0], res.stderr
    assert "Traceback" not in res.stderr
    assert validate_store(tmp_path / "store") == []


def _row(sid: str, **kw) -> SessionRecord:
    """A record (its fields' values are not checked when it is made: the writer checks its row)."""
    return session_record(sid, duration_s=0.1, image_height=8, image_width=8, **kw)


def test_a_row_that_does_not_fit_the_schema_fails_when_added_not_when_published(tmp_path):
    """The writer's own guard (for every producer): the bad session is cut off, the others are published."""
    from vtdata import Frame
    from vtdata.store.shard import npy_bytes

    def frames(n):
        return [Frame({"timestamp_ns": i, "tactile": [0] * 20, "tactile_raw": [0.0] * 20},
                      {"tactile.npy": npy_bytes(np.zeros(20, np.uint8))}) for i in range(n)]

    with Writer(tmp_path, shard_bytes=10**9) as w:
        w.add_session(_row("a" * 16), frames(3))
        with pytest.raises(RowError, match=r"sessions\.subject needs a string"):
            w.add_session(_row("b" * 16, subject={"name": "ada"}), frames(3))
        with pytest.raises(RowError, match=r"sessions\.kind is null"):
            w.add_session(_row("d" * 16, kind=None), frames(3))
        w.add_session(_row("c" * 16), frames(2))
    assert validate_store(tmp_path) == []
    assert json.loads((tmp_path / "manifest.json").read_text())["sessions"] == ["a" * 16, "c" * 16]


# -- 2. one run at a time ------------------------------------------------------------------------------------
GATED = textwrap.dedent("""
    # vtdata ingest that stops after its first session (published or not) until GATE exists
    import sys, time
    from pathlib import Path
    import vtdata.ingest.run as run
    gate = Path(sys.argv[1])
    real, written = run._write_session, []
    def gated(*args, **kw):
        out = real(*args, **kw)
        written.append(out)
        if len(written) == 1:
            gate.with_suffix(".ready").touch()
            deadline = time.time() + 120
            while not gate.exists() and time.time() < deadline:
                time.sleep(0.05)
        return out
    run._write_session = gated
    from vtdata.cli import main
    sys.exit(main(sys.argv[2:]))
""")


def _start_gated(tmp_path: Path, name: str, args: list[str]) -> tuple[subprocess.Popen, Path]:
    script = tmp_path / "gated_ingest.py"
    script.write_text(GATED)
    gate = tmp_path / f"{name}.gate"
    proc = subprocess.Popen([sys.executable, str(script), str(gate), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not gate.with_suffix(".ready").exists():
        assert proc.poll() is None, proc.communicate()
        assert time.time() < deadline, "the gated ingest never finished its first session"
        time.sleep(0.05)
    return proc, gate


def test_a_second_ingest_into_the_same_store_is_refused_while_the_first_runs(tmp_path):
    src = _sources(tmp_path / "src", 3)
    other = _recording(tmp_path / "x", 9)
    store = tmp_path / "store"
    args = ["ingest", "--out", str(store), "--image-size", "32", "--no-progress"]
    first, gate = _start_gated(tmp_path, "first", [*args, str(src)])
    try:
        assert _temporaries(store)  # the first run's open shard and staged streams
        second = _cli(*args, str(other))
        assert second.returncode == 2, (second.stdout, second.stderr)
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1, second.stderr
        assert f"pid {first.pid}" in lines[0] and str(store) in lines[0] and "another run" in lines[0]
        assert _temporaries(store)  # the refused run removed nothing of the first's
    finally:
        gate.touch()
        out, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    assert "3 ingested" in out
    assert validate_store(store) == []
    assert len(_sessions(store)) == 3 and not _temporaries(store) and not (store / LOCK).exists()


def test_the_lock_of_a_killed_run_is_taken_over_by_the_next(tmp_path):
    src = _sources(tmp_path / "src", 3)
    store = tmp_path / "store"
    args = ["ingest", str(src), "--out", str(store), "--image-size", "32", "--no-progress"]
    killed, _ = _start_gated(tmp_path, "killed", args)
    os.kill(killed.pid, signal.SIGKILL)
    killed.communicate()
    assert RunId.from_bytes((store / LOCK).read_bytes()).pid == killed.pid  # left behind
    assert _temporaries(store)
    res = _cli(*args)
    assert res.returncode == 0, res.stderr
    taken = [line for line in res.stderr.splitlines() if "took over" in line]
    assert len(taken) == 1 and f"pid {killed.pid}" in taken[0] and "no longer running" in taken[0], res.stderr
    assert "3 ingested" in res.stdout
    assert validate_store(store) == []
    assert not _temporaries(store) and not (store / LOCK).exists()


def test_stale_temporaries_of_live_runs_are_kept_and_of_dead_runs_removed(tmp_path):
    with Writer(tmp_path):
        pass
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    host = safe_name(this_host())  # as temporary names spell it
    live = tmp_path / "shards" / f".train-000000.tar.tmp-{host}-{os.getppid()}-0123abcd"
    gone = tmp_path / "shards" / f".train-000000.tar.tmp-{host}-{int(dead.stdout)}-89abcdef"
    old = tmp_path / "tables" / "frames" / ".part-000000.parquet.tmp"  # an earlier vtdex's name: no run
    for p in (live, gone, old):
        p.write_bytes(b"half a file")
    with Writer(tmp_path):
        pass
    assert live.exists() and not gone.exists() and not old.exists()


def test_a_lock_held_in_this_process_refuses_and_releases(tmp_path):
    with StoreLock(tmp_path / "s") as held:
        with pytest.raises(StoreLocked, match=f"pid {os.getpid()}"):
            Writer(tmp_path / "s")
        with Writer(tmp_path / "s", lock=held) as w:  # a holder hands its lock to the writer
            assert w.has_session("x" * 16) is False
        assert (tmp_path / "s" / LOCK).exists()  # still the holder's
    assert not (tmp_path / "s" / LOCK).exists()
    w = Writer(tmp_path / "s")  # without a with block, close() releases
    w.close()
    assert not (tmp_path / "s" / LOCK).exists()


# -- 3. appending at another image size ------------------------------------------------------------------------
def test_appending_at_another_image_size_is_refused_before_any_work(tmp_path):
    store = tmp_path / "store"
    _recording(tmp_path / "a", 1)
    b = _recording(tmp_path / "b", 2)
    ingest([tmp_path / "a.mcap"], store, OPTS, progress=False)
    before = _digest(store)
    res = _cli("ingest", str(b), "--out", str(store), "--image-size", "48", "--no-progress")
    assert res.returncode == 2, (res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "32x32" in lines[0] and "48x48" in lines[0] and str(store) in lines[0], res.stderr
    assert _digest(store) == before  # nothing written, no lock left
    with pytest.raises(StoreMismatch, match="32x32"):
        ingest([b], store, IngestOptions(image_size=48), progress=False)
    assert _digest(store) == before
    assert ingest([b], store, OPTS, progress=False).count("ingested") == 1  # the store's size appends
    assert validate_store(store) == []


# -- 4. the machine: a full disk, a dead image worker (issue 17, class 6) ----------------------------------------
def _long_recording(path: Path, seed: int, frames: int, size: tuple[int, int] = (48, 64)) -> Path:
    """An MCAP recording of ``frames`` frames (7.5 tactile messages a frame); frames larger than 48x64
    are noise (a few ms of decoding each)."""
    if size == (48, 64):
        jpgs = [cv2.imencode(".jpg", np.full((48, 64, 3), 10 + seed, np.uint8))[1].tobytes()]
    else:
        rng = np.random.default_rng(seed)
        jpgs = [cv2.imencode(".jpg", rng.integers(0, 256, (*size, 3), np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 40])[1]
                .tobytes() for _ in range(4)]
    with open_recording(path, "mcap") as rec:
        for k in range(frames):
            rec.image(T0 + k * 33_333_333, jpgs[k % len(jpgs)])
        for j in range(frames * 15 // 2):
            rec.tactile(T0 + j * 5_000_000, np.full(20, 0.1 + seed / 1000, np.float32))
    return Path(rec.path)


def _unlisted(store: Path) -> list[str]:
    """Files in the store that its manifest does not list (temporaries, orphans of a failed publish)."""
    manifest = json.loads((store / "manifest.json").read_text())
    listed = {e["name"] for e in (*manifest["shards"], *manifest["tables"])} | {"manifest.json"}
    return sorted(str(p.relative_to(store)) for p in store.rglob("*") if p.is_file() and str(p.relative_to(store)) not in listed)


@pytest.fixture(scope="module")
def filling(tmp_path_factory) -> Path:
    """a, b: 40 frames (a 185 KB shard each); c: 400 frames (1.8 MB), more than the full disk holds; d: 40."""
    src = tmp_path_factory.mktemp("filling")
    for name, seed, frames in (("a", 1, 40), ("b", 2, 40), ("c", 3, 400), ("d", 4, 40)):
        _long_recording(src / name, seed, frames)
    return src


def _small_tmpfs(where: Path, size: str):
    where.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root (the RLIMIT_FSIZE case covers the same path)")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True, text=True)
    if res.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")


@pytest.mark.parametrize("full", ["file size limit", "small tmpfs"])
def test_a_full_disk_ends_the_run_with_its_report_and_no_temporaries(filling, tmp_path, full):
    """A disk that fills during c (a real small file system, or RLIMIT_FSIZE: writes past it fail with
    EFBIG): the report table of what was stored, one error line, exit 1, no temporary file; the next
    run (with space) stores the rest."""
    args = ["ingest", str(filling), "--image-size", "32", "--no-progress", "--shard-mb", "0.1"]
    if full == "small tmpfs":
        mount = tmp_path / "small"
        _small_tmpfs(mount, "1500k")
        store, limit = mount / "store", None
    else:
        store, limit = tmp_path / "store", 1 << 20

    def limited():  # in the child, before it runs the ingest
        import resource
        if limit:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    try:
        res = subprocess.run([sys.executable, "-m", "vtdata.cli", *args, "--out", str(store)], capture_output=True,
                             text=True, timeout=300, preexec_fn=limited)
        assert res.returncode == 1, (res.stdout, res.stderr)
        assert "Traceback" not in res.stderr, res.stderr
        assert "2 ingested" in res.stdout and "1 failed" in res.stdout, res.stdout
        table = res.stdout.splitlines()
        assert [line.split()[:2] for line in table[1:4]] == [["a.mcap", "ingested"], ["b.mcap", "ingested"], ["c.mcap", "failed"]]
        errors = [line for line in res.stderr.splitlines() if line.startswith("error:")]
        assert len(errors) == 1 and "c.mcap" in errors[0] and "writing the store failed" in errors[0], res.stderr
        assert ("No space left" if full == "small tmpfs" else "File too large") in errors[0]
        assert "1 more recording not read" in errors[0]
        assert sorted(Path(s["source_path"]).name for s in _sessions(store)) == ["a.mcap", "b.mcap"]
        assert validate_store(store) == []
        assert not _temporaries(store) and _unlisted(store) == [] and not (store / LOCK).exists()
        if full == "small tmpfs":
            return
        again = _cli(*args, "--out", str(store))  # no limit: the rest is stored
        assert again.returncode == 0, again.stderr
        assert "2 ingested, 2 already present" in again.stdout
        assert len(_sessions(store)) == 4 and validate_store(store) == [] and _unlisted(store) == []
    finally:
        if full == "small tmpfs":
            subprocess.run(["umount", str(mount)], check=False)


def test_publishing_that_fails_removes_what_it_wrote_and_keeps_the_previous_manifest(tmp_path, monkeypatch):
    """The writer's own clean-up when the disk refuses the manifest (the last write of a publishing):
    no temporary or unlisted file, the previous sessions readable, the failed ones not listed."""
    import vtdata.store.writer as writer_module
    from vtdata import Frame
    from vtdata.store.shard import npy_bytes

    def frames(n):
        return [Frame({"timestamp_ns": i, "tactile": [0] * 20, "tactile_raw": [0.0] * 20},
                      {"tactile.npy": npy_bytes(np.zeros(20, np.uint8))}) for i in range(n)]

    with Writer(tmp_path, shard_bytes=1) as w:  # every session closes its shard
        w.add_session(_row("a" * 16), frames(3))
        real = writer_module.atomic_write_json

        def full(path, doc):
            (path.parent / f".{path.name}.tmp-{os.getpid()}").write_bytes(b"{")  # as atomic_write_bytes leaves it
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(writer_module, "atomic_write_json", full)
        with pytest.raises(OSError, match="No space"):
            w.add_session(_row("b" * 16), frames(2))
        monkeypatch.setattr(writer_module, "atomic_write_json", real)
        assert w.manifest["sessions"] == ["a" * 16]
        w.add_session(_row("c" * 16), frames(2))  # the writer goes on from the manifest on disk
    assert validate_store(tmp_path) == [] and _unlisted(tmp_path) == [] and not _temporaries(tmp_path)
    assert json.loads((tmp_path / "manifest.json").read_text())["sessions"] == ["a" * 16, "c" * 16]


def test_a_killed_image_worker_is_replaced_and_its_batch_redone(tmp_path, monkeypatch):
    """An image worker SIGKILLed in the middle of an ingest with --workers 2 (as the out-of-memory killer
    does): the pool starts again, the batches in flight are redone, every session is stored, and the
    store is byte-identical to a clean ingest's."""
    import vtdata.ingest.run as run
    from vtdata.ingest.images import ImagePool

    src = tmp_path / "src"
    for k in range(4):
        _long_recording(src / f"r{k}", k, 40, size=(480, 640))
    clean = tmp_path / "clean"
    assert ingest([src], clean, OPTS, progress=False).count("ingested") == 4
    pools = []

    class KillOne(ImagePool):
        def __init__(self, workers):
            super().__init__(workers)
            assert self.wait_ready(120) and self._up  # from the first batch on, the work is in the workers
            self.submitted, self.killed = 0, None
            pools.append(self)

        def _submit(self, spec, batch):
            out = super()._submit(spec, batch)
            self.submitted += 1
            # in the middle of the second session: this batch (a few ms a frame) in flight, not done
            if self.killed is None and self.submitted >= 3 and sum(i is not None for _, i, _ in batch) >= 16:
                self.killed = next(iter(self._pool._processes))
                os.kill(self.killed, signal.SIGKILL)
                deadline = time.time() + 30  # until the pool knows: the next batch meets a broken pool
                while not self._pool._broken and time.time() < deadline:
                    time.sleep(0.01)
            return out

    monkeypatch.setattr(run, "ImagePool", KillOne)
    store = tmp_path / "store"
    report = ingest([src], store, OPTS, workers=2, progress=False)
    (pool,) = pools
    assert pool.killed is not None and pool.restarts >= 1
    assert (report.count("ingested"), report.failed) == (4, 0)
    noted = [w for o in report.outcomes for w in o.warnings if "image worker died" in w]
    assert len(noted) >= 1 and "fresh workers" in noted[0], noted  # on the session whose frames were redone
    assert sum(o.frames for o in report.outcomes) == 160
    assert validate_store(store) == []
    assert _digest(store) == _digest(clean)


class _Deadly(bytes):
    """JPEG bytes that SIGKILL the worker process unpickling them: once (``marker`` is made then), or
    every time (``marker`` None). Deterministic, unlike a kill from outside: the batch is in flight."""

    marker: str | None = None

    def __reduce__(self):
        kill = "os.kill(os.getpid(), 9)"
        body = f"{kill} if not os.path.exists(M) and os.mkdir(M) is None else D" if self.marker else f"({kill}, D)[1]"
        return eval, (f"(lambda os, M, D: {body})(__import__('os'), {self.marker!r}, {bytes(self)!r})",)


def _deadly(jpg: bytes, marker: Path | None) -> _Deadly:
    out = _Deadly(jpg)
    out.marker = None if marker is None else str(marker)
    return out


@pytest.mark.parametrize("dies", ["once", "every time"])
def test_a_batch_whose_worker_dies_is_redone_and_a_frame_that_always_kills_is_left_out(tmp_path, dies):
    from vtdata.ingest.images import ImagePool, ImageSpec, LocalImages
    from vtdata.readers.records import Image

    spec = ImageSpec(size=32, crop="center", jpeg_quality=90)
    rng = np.random.default_rng(0)
    jpgs = [cv2.imencode(".jpg", rng.integers(0, 255, (96, 128, 3), np.uint8))[1].tobytes() for _ in range(5)]
    items = [((k,), Image("jpeg", jpgs[k % 5]), None) for k in range(100)]
    expected = list(LocalImages().map(spec, items))
    bad = 40  # in the second batch, with the first and third in flight beside it
    poisoned = list(items)
    poisoned[bad] = ((bad,), Image("jpeg", _deadly(jpgs[bad % 5], tmp_path / "died" if dies == "once" else None)), None)
    pool = ImagePool(2)
    try:
        assert pool.wait_ready(120)
        with pytest.warns(RuntimeWarning, match="image worker died"):
            got = list(pool.map(spec, poisoned))
        assert pool.restarts == (1 if dies == "once" else ImagePool.MAX_REDO + 2)
        if dies == "every time":
            expected[bad] = ((bad,), None, None)  # left out, as an undecodable frame
        assert got == expected
        assert list(pool.map(spec, items)) == list(LocalImages().map(spec, items))  # the new workers go on
    finally:
        pool.close()
