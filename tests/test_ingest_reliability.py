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
from vtdata.ingest.run import ingest
from vtdata.names import safe_name
from vtdata.recording import open_recording
from vtdata.store.lock import LOCK, RunId, StoreLock, StoreLocked, this_host
from vtdata.store.record import SessionRecord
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
