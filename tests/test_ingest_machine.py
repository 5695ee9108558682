"""Ingest reliability against the machine (issue 17, class 6): a full disk ends the run with its report and no
temporaries, a failed publish keeps the previous manifest, a killed image worker is replaced and its batch
redone, a frame that always kills its worker is left out. (Session info, one run at a time and appending:
tests/test_ingest_reliability.py.)"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.test_ingest_reliability import OPTS, T0, _cli, _digest, _row, _sessions, _temporaries
from vtdata.ingest.run import ingest
from vtdata.recording import open_recording
from vtdata.store.lock import LOCK
from vtdata.store.validate import validate_store
from vtdata.store.writer import Writer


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
