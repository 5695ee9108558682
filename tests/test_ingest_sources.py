"""Sources that are not recordings (issue 17, class 6): only regular files and folders are read. A FIFO,
socket or device is refused by name without being opened (a FIFO named *.mcap blocked the run forever);
a missing path or a dangling symbolic link among good sources fails alone (one line, exit status 1) and
the others are ingested; nothing to read at all is one line per path and exit status 2."""

from __future__ import annotations

import os
import socket
import subprocess
import threading
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from tests import cli
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest
from vtdata.readers import SourceError, open_source
from vtdata.recording import open_recording
from vtdata.store.validate import validate_store

T0 = 1_700_000_000_000_000_000


def _recording(path: Path, seed: int) -> Path:
    """A small MCAP recording (20 frames, 150 tactile messages) whose content depends on ``seed``."""
    jpg = cv2.imencode(".jpg", np.full((48, 64, 3), 10 + seed, np.uint8))[1].tobytes()
    with open_recording(path, "mcap") as rec:
        for k in range(20):
            rec.image(T0 + k * 33_333_333, jpg)
        for j in range(150):
            rec.tactile(T0 + j * 5_000_000, np.full(20, 0.1 + seed / 1000, np.float32))
    return Path(rec.path)


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> list[Path]:
    out = tmp_path_factory.mktemp("good")
    return [_recording(out / f"r{k}", k) for k in range(2)]


def _cli(*args) -> subprocess.CompletedProcess:
    return cli.run("vtdata", "ingest", *args, "--no-progress", "--image-size", "32")


def _stored(store: Path) -> list[str]:
    return sorted(Path(r["source_path"]).name for p in (store / "tables" / "sessions").glob("*.parquet")
                  for r in pq.read_table(p).to_pylist())


def _errors(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("error:")]


def _make(kind: str, path: Path) -> Path:
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "dangling link":
        path.symlink_to(path.parent / "gone.mcap")
    return path  # "missing": nothing there


def _socket(path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.bind(str(path))
    except OSError as exc:  # a path longer than sun_path (108 bytes)
        s.close()
        pytest.skip(f"cannot bind a unix socket at {path}: {exc}")
    return s


def test_only_regular_files_and_folders_are_sources_found_by_stat(tmp_path):
    from vtdata.readers.discover import refusal, survey

    fifo, dangling = _make("fifo", tmp_path / "f.mcap"), _make("dangling link", tmp_path / "d.mcap")
    sock_path = Path(f"/tmp/vtdex-{os.getpid()}.mcap")
    sock = _socket(sock_path)
    try:
        assert "FIFO" in refusal(fifo) and "not opened" in refusal(fifo)
        assert "socket" in refusal(sock_path)
        assert "character device" in refusal(Path("/dev/null"))
        assert "symbolic link" in refusal(dangling) and "gone.mcap" in refusal(dangling)
        assert "does not exist" in refusal(tmp_path / "nope.mcap")
        assert refusal(tmp_path) is None
    finally:
        sock.close()
        sock_path.unlink(missing_ok=True)
    found = survey([tmp_path])
    assert found.sources == [] and not found.mistakes()  # entries of a folder fail one by one, later
    assert sorted(r.path.name for r in found.refused) == ["d.mcap", "f.mcap"] and not any(r.given for r in found.refused)


def test_opening_a_fifo_is_refused_without_opening_it(tmp_path):
    fifo = _make("fifo", tmp_path / "pipe.mcap")
    result: list = []

    def target():
        try:
            result.append(open_source(fifo))
        except SourceError as exc:
            result.append(exc)

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(20)
    if t.is_alive():  # blocked in open(): give it a writer so that the thread ends
        fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
        os.close(fd)
        t.join(5)
        pytest.fail(f"open_source blocked on the FIFO {fifo}")
    assert isinstance(result[0], SourceError) and "FIFO" in str(result[0]) and str(fifo) in str(result[0])


@pytest.mark.parametrize("kind,expect", [("fifo", "FIFO"), ("dangling link", "symbolic link"), ("missing", "does not exist")])
def test_a_bad_path_among_good_ones_fails_alone_and_the_others_are_ingested(good, tmp_path, kind, expect):
    bad = _make(kind, tmp_path / "bad.mcap")
    store = tmp_path / "store"
    res = _cli(good[0], bad, good[1], "--out", store)
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr
    errors = _errors(res.stderr)
    assert len(errors) == 1 and "bad.mcap" in errors[0] and expect in errors[0], res.stderr
    assert "2 ingested" in res.stdout and "1 failed" in res.stdout
    assert _stored(store) == ["r0.mcap", "r1.mcap"] and validate_store(store) == []


def test_a_dangling_link_and_a_fifo_in_a_folder_are_named_and_the_others_are_ingested(good, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for p in good:
        (src / p.name).symlink_to(p)  # links to recordings are read as the recordings
    _make("dangling link", src / "moved.mcap")
    _make("fifo", src / "pipe.mcap")
    store = tmp_path / "store"
    res = _cli(src, "--out", store)
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr
    errors = _errors(res.stderr)
    assert len(errors) == 2, res.stderr
    assert "moved.mcap" in errors[0] and "symbolic link" in errors[0] and "gone.mcap" in errors[0]
    assert "pipe.mcap" in errors[1] and "FIFO" in errors[1]
    assert _stored(store) == ["r0.mcap", "r1.mcap"] and validate_store(store) == []
    # the same through the API (which opened the FIFO and blocked)
    report = ingest([src], tmp_path / "api", IngestOptions(image_size=32), progress=False)
    assert (report.count("ingested"), report.failed) == (2, 2)


@pytest.mark.parametrize("what", ["fifo", "two missing"])
def test_nothing_to_read_is_one_line_per_path_and_exit_2(tmp_path, what):
    paths = [_make("fifo", tmp_path / "pipe.mcap")] if what == "fifo" else [tmp_path / "a.mcap", tmp_path / "b"]
    store = tmp_path / "store"
    res = _cli(*paths, "--out", store)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.splitlines()
    assert len(lines) == len(paths) and res.stdout == "" and not store.exists(), res.stderr
    for line, path in zip(lines, paths, strict=True):
        assert line.startswith("vtdata ingest: ") and str(path) in line
    assert "FIFO" in lines[0] if what == "fifo" else all("does not exist" in line for line in lines)


def test_a_folder_without_recordings_among_good_ones_is_a_warning_and_alone_an_error(good, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    store = tmp_path / "store"
    res = _cli(empty, good[0], "--out", store)
    assert res.returncode == 0, res.stderr
    assert res.stderr.splitlines() == [f"warning: {empty}: no recordings (*.mcap, *.bag, rosbag2 folders) in this folder"]
    assert _stored(store) == ["r0.mcap"]
    with pytest.raises(SourceError, match=f"no recordings .* in {empty}"):
        ingest([empty], tmp_path / "api", IngestOptions(image_size=32), progress=False)
    assert not (tmp_path / "api").exists()
