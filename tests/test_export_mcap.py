"""``vtdata export --format mcap``: one MCAP per session that mcap's ROS 2 reader decodes and ``vtdata ingest``
reads back into the same sessions (same frames, tactile, joints, masks; images within JPEG tolerance)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

import vtdata
from tests.cli import run
from tests.records import session_record
from vtdata.store.copy import session_parts
from vtdata.store.manifest import load_manifest
from vtdata.store.shard import Frame, npy_bytes

INGEST = ["--image-size", "32", "--no-progress"]
TOPICS = {"/camera/color/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
          "/camera/segmentation/compressed": "sensor_msgs/msg/CompressedImage",
          "/camera/color/camera_info": "sensor_msgs/msg/CameraInfo", "/glove/tactile": "vtdex_msgs/msg/Tactile",
          "/glove/joint_states": "sensor_msgs/msg/JointState", "/vtdex/session": "std_msgs/msg/String"}


def vt(*args, code: int = 0):
    r = run("vtdata", *args)
    assert r.returncode == code, f"vtdata {' '.join(map(str, args))}: exit {r.returncode}\n{r.stderr[-2000:]}"
    return r


@pytest.fixture(scope="module")
def trip(tmp_path_factory):
    """A store of two synthetic sessions (A), its export (mcap/) and that export ingested again (B)."""
    root = tmp_path_factory.mktemp("export")
    vt("synth", "--sessions", 2, "--seconds", 1, "--size", "64x48", "--out", root / "rec")
    vt("ingest", root / "rec", "--out", root / "a", *INGEST)
    export = vt("export", root / "a", "--format", "mcap", "--out", root / "mcap")
    vt("ingest", root / "mcap", "--out", root / "b", *INGEST)
    return root, export


def _session(root, sid):
    """(sessions row, frames as [(row, members)], streams table) of one stored session."""
    record, frames, streams = session_parts(root, sid)
    return record, [(f.row, f.members) for f in frames], streams.sort_by([("stream", "ascending"), ("timestamp_ns", "ascending")])


def _decode(data: bytes, flag=cv2.IMREAD_COLOR) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), flag)


def test_round_trip_through_mcap_and_ingest(trip):
    root, export = trip
    a, b = vtdata.open(root / "a").sessions, vtdata.open(root / "b").sessions
    assert len(a) == len(b) == 2
    files = sorted(p.name for p in (root / "mcap").iterdir())
    assert files == sorted(f"{sid}.mcap" for sid in a.index)  # one per session, named after it; no temporaries
    assert len(export.stdout.splitlines()) == 3 and "2 sessions, " in export.stdout
    worst, contacts = 0.0, 0
    for sid_b, row_b in b.iterrows():
        sid_a = Path(row_b.source_path).stem
        rec_a, frames_a, streams_a = _session(root / "a", sid_a)
        rec_b, frames_b, streams_b = _session(root / "b", sid_b)
        for col in ("kind", "task", "task_id", "subject", "object", "world", "layout", "camera_info", "start_ns",
                    "end_ns", "n_tactile", "n_joints", "clock_offset_ns", "tactile_gap_max_ns", "image_height"):
            assert getattr(rec_a, col) == getattr(rec_b, col), col
        assert rec_b.frames_dropped_sync == rec_b.frames_dropped_decode == rec_b.masks_dropped == 0
        assert len(frames_a) == len(frames_b) > 20
        assert streams_a.drop_columns("session_id").equals(streams_b.drop_columns("session_id"))
        for (ra, ma), (rb, mb) in zip(frames_a, frames_b):
            assert ra["timestamp_ns"] == rb["timestamp_ns"]
            assert ma["tactile.npy"] == mb["tactile.npy"] and ra["tactile"] == rb["tactile"]  # binary contacts
            contacts += sum(ra["tactile"])
            assert ma["tactile_raw.npy"] == mb["tactile_raw.npy"]
            np.testing.assert_allclose(rb["proprio"], ra["proprio"], atol=1e-6)
            assert ra["has_mask"] and rb["has_mask"]
            np.testing.assert_array_equal(_decode(ma["mask.png"], cv2.IMREAD_UNCHANGED),
                                          _decode(mb["mask.png"], cv2.IMREAD_UNCHANGED))
            ia, ib = _decode(ma["jpg"]).astype(np.int16), _decode(mb["jpg"]).astype(np.int16)
            assert ia.shape == ib.shape == (32, 32, 3)
            worst = max(worst, float(np.abs(ia - ib).mean()))
    assert contacts > 10  # the contacts compared are not all zeros
    assert worst < 3.0, f"mean absolute difference of a frame's pixels after the round trip: {worst:.2f} levels"


def test_files_decode_with_the_ros2_reader_and_carry_the_stored_bytes(trip):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    root, _ = trip
    sid = load_manifest(root / "a")["sessions"][0]
    _, frames, _ = _session(root / "a", sid)
    with open(root / "mcap" / f"{sid}.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        channels = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert {t: s.name for t, s in channels.items()} == TOPICS
        assert {s.encoding for s in channels.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        got: dict[str, list] = {t: [] for t in TOPICS}
        for _, channel, message, msg in reader.iter_decoded_messages(log_time_order=False):
            got[channel.topic].append((message.log_time, msg))
    logs = [t for msgs in got.values() for t, _ in msgs]
    images, masks = got["/camera/color/image_raw/compressed"], got["/camera/segmentation/compressed"]
    assert [bytes(m.data) for _, m in images] == [m["jpg"] for _, m in frames]  # the stored JPEGs, not re-encoded
    assert [bytes(m.data) for _, m in masks] == [m["mask.png"] for _, m in frames]
    assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in images] == [r["timestamp_ns"] for r, _ in frames]
    assert {m.format for _, m in images} == {"jpeg"} and {m.format for _, m in masks} == {"png"}
    tactile = got["/glove/tactile"]
    assert len(tactile) == 200 and {m.layout for _, m in tactile} == {"glove20"} and len(tactile[0][1].raw) == 20
    assert len(got["/glove/joint_states"]) == 100
    info = json.loads(got["/vtdex/session"][0][1].data)
    assert info["vtdata_export"]["session_id"] == sid and info["kind"] == "glove" and info["world"] == "glove"
    assert info["task"] and info["subject"].startswith("synth-")
    with open(root / "mcap" / f"{sid}.mcap", "rb") as fh:  # written in log-time order, as a recorder writes
        in_file = [m.log_time for _, _, m in make_reader(fh).iter_messages(log_time_order=False)]
    assert in_file == sorted(in_file) and sorted(in_file) == sorted(logs)


def test_out_that_holds_a_file_is_refused_and_nothing_is_written(trip, tmp_path):
    root, _ = trip
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    r = vt("export", root / "a", "--format", "mcap", "--out", out, code=1)
    assert r.stderr.count("\n") == 1 and "--out" in r.stderr and "notes.txt" in r.stderr and r.stdout == ""
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    r = vt("export", root / "a", "--format", "mcap", "--out", out / "notes.txt", code=1)  # a file, not a folder
    assert r.stderr.count("\n") == 1 and "not a folder" in r.stderr


def test_sessions_chosen_and_unknown_or_malformed_ids_refused(trip, tmp_path):
    root, _ = trip
    ids = load_manifest(root / "a")["sessions"]
    for bad, why in (("0123456789abcdef", "no such session"), ("../../etc", "not a valid session id")):
        r = vt("export", root / "a", "--format", "mcap", "--out", tmp_path / "x", "--session", ids[0],
               "--session", bad, code=1)
        assert r.stderr.count("\n") == 1 and why in r.stderr and bad in r.stderr
        assert not (tmp_path / "x").exists()  # refused before anything is written
    vt("export", root / "a", "--format", "mcap", "--out", tmp_path / "one", "--session", ids[1])
    assert [p.name for p in (tmp_path / "one").iterdir()] == [f"{ids[1]}.mcap"]


def test_a_failing_export_leaves_only_whole_files(trip, tmp_path):
    """The last session's shard is gone: the export stops there with one line, the sessions before it are
    whole files, and the one it was writing is neither under its name nor under a temporary one."""
    from mcap.reader import make_reader

    root, _ = trip
    store = tmp_path / "store"
    shutil.copytree(root / "a", store)
    doc = load_manifest(store)
    first, last = doc["sessions"]
    shard = next(s for s in doc["shards"] if last in s["sessions"])
    assert shard["sessions"] == [last]  # (the two sessions lie in shards of their own: the split tells them apart)
    (store / shard["name"]).unlink()
    r = vt("export", store, "--format", "mcap", "--out", tmp_path / "out", code=2)
    assert r.stderr.count("\n") == 1 and shard["name"].split("/")[-1] in r.stderr
    assert [p.name for p in (tmp_path / "out").iterdir()] == [f"{first}.mcap"]
    with open(tmp_path / "out" / f"{first}.mcap", "rb") as fh:
        assert make_reader(fh).get_summary().statistics.message_count > 300


def test_a_store_without_full_rate_streams_exports_the_frames_values(tmp_path):
    """A writer-made session (no streams table rows; frame times from below 0, which MCAP's unsigned log times
    cannot hold as they are): tactile and joints go out at the frames' times, and ingest gives back each
    frame's time, raw tactile, joints and action (null before the first) exactly; a reward has no topic."""
    rng = np.random.default_rng(3)
    raw, joints = rng.random((6, 20)).astype(np.float32) * 0.4, rng.random((6, 7)).astype(np.float32)
    jpg = cv2.imencode(".jpg", rng.integers(0, 255, (32, 32, 3), dtype=np.uint8))[1].tobytes()
    times = [(i - 2) * 33_000_000 for i in range(6)]
    frames = [Frame({"timestamp_ns": times[i], "tactile_raw": raw[i].tolist(), "proprio": joints[i].tolist(),
                     "tactile": [0] * 20, "task_id": None, "action": None if i < 2 else raw[i, :5].tolist(),
                     "reward": 1.0}, {"jpg": jpg, "tactile_raw.npy": npy_bytes(raw[i])})
              for i in range(6)]
    with vtdata.Writer(tmp_path / "a", image_size=(32, 32)) as w:
        w.add_session(session_record("00000000000000aa", start_ns=times[0], end_ns=times[-1],
                                     task="lever"), iter(frames))
    r = vt("export", tmp_path / "a", "--format", "mcap", "--out", tmp_path / "mcap")
    assert "6 frames, 4 actions, 6 tactile, 6 joints (tactile at the frames" in r.stdout
    assert r.stdout.splitlines()[0].endswith("; left out: reward (6)")
    vt("ingest", tmp_path / "mcap", "--out", tmp_path / "b", *INGEST)
    got = vtdata.open(tmp_path / "b").frames(pandas=True).sort_values("frame_index")
    assert list(got.timestamp_ns) == times
    np.testing.assert_array_equal(np.stack(got.tactile_raw), raw)
    np.testing.assert_array_equal(np.stack(got.proprio), joints)
    assert got.action.iloc[:2].isna().all()
    np.testing.assert_array_equal(np.stack(got.action.iloc[2:]), raw[2:, :5])
    assert vtdata.open(tmp_path / "b").sessions.task.tolist() == ["lever"]


def test_a_store_on_object_storage_exports_the_same_files(trip, bucket, tmp_path):
    """The same recordings ingested to S3: the export read from the URL is byte for byte the local one."""
    root, _ = trip
    vt("ingest", root / "rec", "--out", f"{bucket}/store", *INGEST)
    vt("export", f"{bucket}/store", "--format", "mcap", "--out", tmp_path / "mcap")
    local = {p.name: p.read_bytes() for p in (root / "mcap").iterdir()}
    assert {p.name: p.read_bytes() for p in (tmp_path / "mcap").iterdir()} == local
