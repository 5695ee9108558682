"""Frozen camera stamps (real-world recordings): Foxglove ``CompressedImage`` MCAPs, written with the real
writers (protobuf through ``mcap_protobuf``, JSON through ``mcap``), whose ``timestamp`` is one value for
every frame, freezes for a run of frames or steps back. Those frames take their log time
(``frames_stamp_fallback``, :func:`vtdata.ingest.align.camera_times`); good stamps are stored as they are.
"""

from __future__ import annotations

import base64
import json

import cv2
import numpy as np
import pytest

import vtdata
import vtdata.ingest.align as align
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest

H, W = 24, 32
T0 = 1_000_000_000
LAT = 5_000_000  # each message is logged 5 ms after its true time
OPTS = IngestOptions(profile="camera-ros2", image_size=H)


def _jpeg(k: int) -> bytes:
    return cv2.imencode(".jpg", np.full((H, W, 3), 5 + 6 * k, np.uint8))[1].tobytes()


def _write(path, stamps, logs, encoding: str) -> None:
    """One Foxglove CompressedImage per (stamp, log time), in this order."""
    if encoding == "protobuf":
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from mcap_protobuf.writer import Writer

        with open(path, "wb") as fh:
            w = Writer(fh)
            for k, (t, log) in enumerate(zip(stamps, logs)):
                msg = CompressedImage(frame_id="cam", format="jpeg", data=_jpeg(k))
                msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(t), 1_000_000_000)
                w.write_message("/cam/image", msg, log_time=int(log), publish_time=int(log))
            w.finish()
        return
    from mcap.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("foxglove.CompressedImage", "jsonschema", json.dumps({"type": "object"}).encode())
        cid = w.register_channel("/cam/image", "json", sid)
        for k, (t, log) in enumerate(zip(stamps, logs)):
            doc = {"timestamp": {"sec": int(t) // 1_000_000_000, "nsec": int(t) % 1_000_000_000}, "frame_id": "cam",
                   "format": "jpeg", "data": base64.b64encode(_jpeg(k)).decode()}
            w.add_message(cid, log_time=int(log), data=json.dumps(doc).encode(), publish_time=int(log))
        w.finish()


def _ingest(tmp_path, stamps, logs, encoding="protobuf"):
    """(stored frame times, sessions row, the outcome's warnings)."""
    path = tmp_path / f"cam-{encoding}.mcap"
    _write(path, stamps, logs, encoding)
    report = ingest([path], tmp_path / "store", OPTS, progress=False)
    (o,) = report.outcomes
    assert o.status == "ingested" and o.frames == len(stamps), o.message
    ds = vtdata.open(tmp_path / "store")
    t = ds.frames(columns=["timestamp_ns"], pandas=True).timestamp_ns.to_numpy()
    return t, ds.sessions.iloc[0], "\n".join(o.warnings)


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_one_timestamp_for_every_frame_takes_the_log_times(tmp_path, encoding):
    """Ten frames, one ``timestamp``, logged 0.1 s apart: on HEAD stored 1 ns apart (0.0 s recorded)."""
    logs = T0 + LAT + np.arange(10, dtype=np.int64) * 100_000_000
    t, s, text = _ingest(tmp_path, np.full(10, T0, np.int64), logs, encoding)
    np.testing.assert_array_equal(t, logs)  # the recorder's clock: no stamp to put them on another
    assert s.duration_s == pytest.approx(0.9)
    assert s.frames_stamp_fallback == 10 and s.frames_stamp_nudged == 0
    assert "10 of 10 camera frames take their log time instead of their header stamp (frames_stamp_fallback): " \
           "10 with one header stamp for every frame" in text
    assert "frames_stamp_nudged" not in text


def test_a_stamp_frozen_for_a_run_in_the_middle_falls_back_for_that_run_only(tmp_path):
    n, period = 30, 33_333_333
    true = T0 + np.arange(n, dtype=np.int64) * period
    stamps = true.copy()
    stamps[10:20] = true[10]  # frozen from frame 10 to frame 19; frame 10's stamp is its own
    t, s, text = _ingest(tmp_path, stamps, true + LAT)
    np.testing.assert_array_equal(t, true)  # frames 11-19: log time minus frame 10's latency
    assert s.frames_stamp_fallback == 9 and s.frames_stamp_nudged == 0
    assert "9 of 30 camera frames take their log time" in text and "9 with a frozen header stamp" in text
    why = align.camera_times(stamps, true + LAT)[1]
    assert list(np.flatnonzero(why)) == list(range(11, 20)) and (why[11:20] == align.STAMP_FROZEN).all()


def test_a_stamp_stepping_back_falls_back_from_there(tmp_path):
    n, period = 30, 33_333_333
    true = T0 + 20 * 10**9 + np.arange(n, dtype=np.int64) * period
    stamps = true.copy()
    stamps[20:] -= 10 * 10**9  # the camera clock steps back 10 s (a driver restart)
    t, s, text = _ingest(tmp_path, stamps, true + LAT, "json")
    np.testing.assert_array_equal(t, true)
    assert s.frames_stamp_fallback == 10
    assert "10 of 30 camera frames take their log time" in text and "10 with a header stamp that went backwards" in text


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_good_stamps_are_stored_as_they_are(tmp_path, encoding):
    """Jittered log times, one frame dropped (a gap of two periods): every stamp kept, nothing counted."""
    n, period = 30, 33_333_333
    true = T0 + np.delete(np.arange(n + 1, dtype=np.int64), 12) * period
    jitter = np.random.default_rng(3).integers(0, 15_000_000, n)
    t, s, text = _ingest(tmp_path, true, true + LAT + jitter, encoding)
    np.testing.assert_array_equal(t, true)  # the header stamps, byte for byte
    assert s.frames_stamp_fallback == 0 and s.frames_stamp_nudged == 0
    assert "frames_stamp" not in text


def test_frozen_stamps_needs_three_frames_in_a_row_logged_apart():
    period = 33_333_333
    log = T0 + np.arange(8, dtype=np.int64) * period
    unset = np.zeros(8, bool)
    # a pair of equal stamps, logged a period apart: not frozen (kept, 1 ns apart; tests/test_ingest_stamps.py)
    pair = log.copy()
    pair[3] = pair[2]
    assert not align.frozen_stamps(pair, log, unset).any()
    same, why = align.camera_times(pair, log)
    np.testing.assert_array_equal(same, pair)
    assert (why == align.STAMP_TRUSTED).all()
    # three in a row: the second and third are frozen
    three = pair.copy()
    three[4] = pair[2]
    assert list(np.flatnonzero(align.frozen_stamps(three, log, unset))) == [3, 4]
    got, why = align.camera_times(three, log)
    np.testing.assert_array_equal(got, log)
    # three of one stamp logged together (a burst, within half a period of the first): kept
    burst_log = log.copy()
    burst_log[3:5] = burst_log[2] + np.array([1_000_000, 2_000_000])
    assert not align.frozen_stamps(three, burst_log, unset).any()
    # only what is logged more than half a period after the run's first frame is frozen
    late = burst_log.copy()
    late[4] = late[2] + period // 2 + 1
    assert list(np.flatnonzero(align.frozen_stamps(three, late, unset))) == [4]
    # unset (zero) stamps are unset, not frozen
    zeros = np.zeros(8, np.int64)
    assert not align.frozen_stamps(zeros, log, zeros <= 0).any()
    assert (align.camera_times(zeros, log)[1] == align.STAMP_UNSET).all()


def test_a_constant_stamp_puts_every_frame_on_the_recorders_clock_also_around_unset_ones():
    log = T0 + np.arange(6, dtype=np.int64) * 100_000_000
    s = np.full(6, 7 * T0, np.int64)
    s[0] = 0
    got, why = align.camera_times(s, log)
    np.testing.assert_array_equal(got, log)
    assert why.tolist() == [align.STAMP_UNSET] + [align.STAMP_CONSTANT] * 5
