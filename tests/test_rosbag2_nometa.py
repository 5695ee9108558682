"""rosbag2 folders without metadata.yaml: per-message zstd found by the frame magic, zstd and plain sqlite3
splits found by their names whatever the folder is called, and decompression bounded.

Every bag is written by the real writers: ``vtdata.recording`` (rosbags' rosbag2 writer) for the plain
recordings, rosbags' ``Writer`` with ``set_compression`` for the compressed ones.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import zstandard

import vtdata
from tests.cli import run
from vtdata.readers import SourceError, find_sources, open_source, rosbag2_files
from vtdata.recording import open_recording

T0 = 1_700_000_000_000_000_000
SPLITS = 12  # more than 10: rec_10 and rec_11 sort after rec_9 by their index, before rec_2 by their name
FRAMES, TACTILE = 2, 12  # per split


def _tactile(j: int) -> np.ndarray:
    return (0.05 + 0.9 * np.random.default_rng(j).random(20)).astype(np.float32)


def _glove(path: Path, first: int, splits: int) -> Path:
    """Camera frames (30 Hz) and tactile (180 Hz) of splits ``first .. first + splits - 1``, rosbag2 sqlite3."""
    jpg = cv2.imencode(".jpg", np.full((48, 64, 3), 40, np.uint8))[1].tobytes()
    with open_recording(path, "ros2-sqlite3") as rec:
        for k in range(first * FRAMES, (first + splits) * FRAMES):
            rec.image(T0 + k * 33_333_333, jpg)
        for j in range(first * TACTILE, (first + splits) * TACTILE):
            rec.tactile(T0 + j * 5_555_555, _tactile(j))
    return Path(rec.path)


def _rewrite(src: Path, dst: Path, mode: str, big: bytes | None = None) -> Path:
    """``src`` written again by rosbags' rosbag2 Writer, compressed per ``mode`` ("message" / "file" / "none");
    ``big``: one more message of these exact bytes on the camera topic."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, Writer

    writer = Writer(dst, version=8)
    if mode != "none":
        writer.set_compression(CompressionMode[mode.upper()], CompressionFormat.ZSTD)
    with Reader(src) as reader, writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, rihs01=c.digest,
                                             serialization_format=c.ext.serialization_format,
                                             offered_qos_profiles=c.ext.offered_qos_profiles) for c in reader.connections}
        last = 0
        for conn, t, raw in reader.messages():
            writer.write(conns[conn.id], t, raw)
            last = max(last, t)
        if big is not None:
            cam = next(c for c in conns.values() if c.msgtype == "sensor_msgs/msg/CompressedImage")
            writer.write(cam, last + 1, big)
    return dst


def _no_meta(bag: Path, dst: Path) -> Path:
    """A copy of ``bag`` under another name, without its metadata.yaml."""
    shutil.copytree(bag, dst, ignore=shutil.ignore_patterns("metadata.yaml"))
    return dst


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("bags")
    plain = _glove(out / "plain", 0, SPLITS)
    msgz = _rewrite(plain, out / "msgz", "message")
    plain_splits, zstd_splits = out / "session_a", out / "session_b"  # names unlike the storage files'
    plain_splits.mkdir()
    zstd_splits.mkdir()
    for i in range(SPLITS):
        part = _glove(out / "parts" / f"p{i}", i, 1)
        shutil.copy(next(part.glob("*.db3")), plain_splits / f"rec_{i}.db3")
        z = _rewrite(part, out / "parts" / f"z{i}", "file")
        shutil.copy(next(z.glob("*.db3.zstd")), zstd_splits / f"rec_{i}.db3.zstd")
    return {"plain": plain, "msgz": msgz, "nometa": _no_meta(msgz, out / "renamed"),
            "plain_splits": plain_splits, "zstd_splits": zstd_splits}


def _ingest(src: Path, store: Path):
    return run("vtdata", "ingest", src, "--out", store, "--no-progress", "--image-size", "32")


def _stored(store: Path) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Frames per session, and the tactile stream (times, values) of the one session."""
    ds = vtdata.open(store)
    sids = list(ds.sessions.session_id)
    t, v = ds.stream(sids[0], "tactile")
    frames = ds.frames(columns=["session_id"], pandas=True)
    return [int((frames.session_id == s).sum()) for s in sids], t, v


def _errors(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("error:")]


@pytest.fixture(scope="module")
def reference(bags, tmp_path_factory):
    store = tmp_path_factory.mktemp("ref") / "store"
    r = _ingest(bags["plain"], store)
    assert r.returncode == 0, r.stderr
    return _stored(store)


def test_per_message_zstd_without_metadata_ingests_like_with_it(bags, reference, tmp_path):
    assert (bags["msgz"] / "metadata.yaml").is_file() and not (bags["nometa"] / "metadata.yaml").exists()
    assert find_sources([bags["nometa"]]) == [bags["nometa"].resolve() / "msgz.db3"]  # a bare storage file
    frames, t, v = reference
    assert frames == [SPLITS * FRAMES] and v.shape == (SPLITS * TACTILE, 20)
    for name in ("msgz", "nometa"):
        r = _ingest(bags[name], tmp_path / name)
        assert r.returncode == 0 and not _errors(r.stderr), r.stderr
        got_frames, got_t, got_v = _stored(tmp_path / name)
        assert got_frames == frames, name
        np.testing.assert_array_equal(got_t, t)
        np.testing.assert_array_equal(got_v, v)
    np.testing.assert_allclose(v, np.stack([_tactile(j) for j in range(SPLITS * TACTILE)]), rtol=0, atol=0)

    src = open_source(bags["nometa"] / "msgz.db3")
    roles = {"camera": "/camera/color/image_raw/compressed", "tactile": "/glove/tactile"}
    full = [(r.role, r.stamp_ns, r.log_ns) for r in src.read(roles)]
    peeked = list(src.read(roles, stamps_only=frozenset({"camera"})))  # stamps from the first decompressed bytes
    assert [(r.role, r.stamp_ns, r.log_ns) for r in peeked] == full and src.stats.undecodable == 0
    assert all(r.payload is None for r in peeked if r.role == "camera")
    assert src.compression == "zstd per message (detected; no metadata.yaml)"
    assert open_source(bags["msgz"]).compression == "zstd per message (metadata.yaml)"
    assert open_source(bags["plain"]).compression == "none"


@pytest.mark.parametrize("name", ["zstd_splits", "plain_splits"])
def test_a_renamed_folder_of_splits_is_one_recording(bags, reference, tmp_path, name):
    folder = bags[name]
    assert find_sources([folder.parent]).count(folder.resolve()) == 1
    assert not any(p.parent == folder.resolve() for p in find_sources([folder.parent]))  # no split on its own
    src = open_source(folder)
    assert [p.name for p in src.files()] == [f"rec_{i}.db3{'.zstd' if name == 'zstd_splits' else ''}" for i in range(SPLITS)]
    assert src.counts == open_source(bags["plain"]).counts and not src.stats.repaired
    assert any(f"{SPLITS} storage files read as the splits of one recording" in w for w in src.stats.warnings)
    r = _ingest(folder, tmp_path / "store")
    assert r.returncode == 0 and not _errors(r.stderr), r.stderr
    assert "1 ingested" in r.stdout and "0 failed" in r.stdout
    frames, t, v = _stored(tmp_path / "store")
    assert frames == reference[0]  # one session with every split's frames
    np.testing.assert_array_equal(t, reference[1])
    np.testing.assert_array_equal(v, reference[2])


def test_separate_mcap_takes_stay_separate_and_a_missing_split_is_named(bags, tmp_path):
    takes = tmp_path / "takes"
    for k in range(2):
        with open_recording(takes / f"take_{k}.mcap", "mcap") as rec:
            rec.tactile(T0, _tactile(k))
    assert [p.name for p in find_sources([takes])] == ["take_0.mcap", "take_1.mcap"]
    gap = shutil.copytree(bags["plain_splits"], tmp_path / "gap")
    (gap / "rec_3.db3").unlink()
    src = open_source(gap)
    assert find_sources([gap]) == [gap.resolve()] and len(src.files()) == SPLITS - 1
    assert any(w.endswith("(rec_0.db3 .. rec_11.db3); split 3 missing") for w in src.stats.warnings), src.stats.warnings


def test_probe_names_the_compression(bags):
    expect = {"nometa": "zstd per message (detected; no metadata.yaml)", "msgz": "zstd per message (metadata.yaml)",
              "zstd_splits": "zstd per file (detected; no metadata.yaml)"}
    for name, text in expect.items():
        r = run("vtdata", "probe", bags[name])
        assert r.returncode == 0, r.stderr
        assert [line.strip() for line in r.stdout.splitlines() if "compression" in line] == [f"compression: {text}"], name
        assert "undecodable" not in r.stdout
    r = run("vtdata", "probe", bags["plain"], bags["plain_splits"])
    assert r.returncode == 0 and "compression" not in r.stdout, r.stdout
    import json

    r = run("vtdata", "probe", "--json", bags["zstd_splits"])
    assert json.loads(r.stdout)["compression"] == expect["zstd_splits"]


LIMIT = 64 << 10


def test_a_zstd_payload_beyond_the_bound_is_refused_in_one_line(bags, tmp_path, monkeypatch):
    monkeypatch.setattr(rosbag2_files, "MAX_UNZSTD_BYTES", LIMIT)
    big = b"\0\1\0\0" + bytes(4 * LIMIT)  # a CDR header and zeros: a few hundred bytes compressed, the size declared
    bomb = _rewrite(bags["plain"], tmp_path / "bomb", "message", big=big)
    (bomb / "metadata.yaml").unlink()
    r = _ingest(bomb, tmp_path / "store")
    assert r.returncode == 1, r.stderr
    errors = _errors(r.stderr)
    assert len(errors) == 1 and str(bomb.resolve() / "bomb.db3") in errors[0], r.stderr
    assert f"a message on /camera/color/image_raw/compressed decompresses (zstd) to {4 * LIMIT + 4} bytes" in errors[0]
    assert f"more than the limit of {LIMIT}; refused" in errors[0]

    # a frame that declares no size (written as a plain payload): decompressed in bounded steps, refused the same
    co = zstandard.ZstdCompressor().compressobj()
    undeclared = co.compress(big) + co.flush()
    assert zstandard.frame_content_size(undeclared) == -1
    quiet = _rewrite(bags["plain"], tmp_path / "quiet", "none", big=undeclared)
    src = open_source(quiet)
    assert src.compression == "none"  # the first messages are not compressed
    with pytest.raises(SourceError, match=f"quiet.db3: a message on /camera/color/image_raw/compressed decompresses "
                                          f"\\(zstd\\) to more than {LIMIT} bytes, the limit; refused"):
        list(src.read({"camera": "/camera/color/image_raw/compressed"}))

    monkeypatch.setattr(rosbag2_files, "MIN_FREE_AFTER_UNZSTD", 1 << 62)  # no disk has that much room
    with pytest.raises(SourceError, match=r"rec_0\.db3\.zstd: decompressing it \(zstd; 0 bytes so far\) would leave less than"):
        open_source(bags["zstd_splits"])
