"""Camera stamps (issue 17, class 3): every camera frame read is stored or counted under a named reason.

Zero header stamps take the log time, equal times are moved 1 ns apart instead of merging, a camera clock
stepping back takes the log time, and frames in any order (300 in reverse) all come through pass 2 (held
in memory or in a temporary file). Recordings are written by the real writers (``vtdata.recording``).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import vtdata
import vtdata.ingest.align as align
import vtdata.ingest.pass2 as session_module  # pass 2: planned_camera and its buffers
from vtdata.ingest.options import Binarizer, IngestOptions
from vtdata.ingest.pass2 import planned_camera
from vtdata.ingest.run import ingest
from vtdata.ingest.session import plan_session
from vtdata.layout import load_layout
from vtdata.profiles import detect
from vtdata.readers import open_source
from vtdata.readers.records import Image, Record
from vtdata.recording import open_recording
from vtdata.store.validate import validate_store

T0 = 1_700_000_000_000_000_000
FRAME_NS = 33_333_333
OPTS = IngestOptions(image_size=32, clock_offset_ms=0)


def _jpeg(level: int) -> bytes:
    """A uniform grey picture: its level tells the frames apart after the store's resize."""
    return cv2.imencode(".jpg", np.full((24, 32, 3), level, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()


def _level(ds, sid: str, i: int) -> int:
    return int(round(float(ds.image(sid, i).mean())))


def _mask(ds, sid: str, i: int) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(ds.member_bytes(sid, i, "mask.png"), np.uint8), cv2.IMREAD_UNCHANGED)


def _tactile(rec, start_ns: int, end_ns: int) -> None:
    for t in range(start_ns - 100_000_000, end_ns + 100_000_000, 5_000_000):
        rec.tactile(t, np.full(20, 0.04, np.float32))


def _table(store: Path, kind: str) -> pa.Table:
    return pa.concat_tables([pq.read_table(p) for p in sorted((store / "tables" / kind).glob("*.parquet"))])


def _ingested(path: Path, store: Path, opts: IngestOptions = OPTS, **kw):
    """Ingest one recording: (its sessions row, its outcome in the report)."""
    report = ingest([path], store, opts, progress=False, **kw)
    assert report.count("ingested") == 1, [o.message for o in report.outcomes]
    assert validate_store(store) == []
    return _table(store, "sessions").to_pylist()[0], report.outcomes[0]


def _all_counted(session: dict, outcome, n: int) -> None:
    """Frames stored + frames counted under a reason == frames in the file, in sessions and in the report."""
    assert session["n_frames"] + session["frames_dropped_sync"] + session["frames_dropped_decode"] == n
    assert outcome.frames + outcome.dropped_frames == n


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


# -- end to end ----------------------------------------------------------------------------------------------
def test_zero_header_stamps_take_the_log_time_and_every_frame_is_stored(tmp_path):
    n = 40
    with open_recording(tmp_path / "zero", "mcap") as rec:
        for k in range(n):
            rec.image(0, _jpeg(5 + 6 * k), log_ns=T0 + k * FRAME_NS)
            rec.segmentation(0, np.full((24, 32), k % 3, np.uint8), log_ns=T0 + k * FRAME_NS)  # stamp 0 as well
        _tactile(rec, T0, T0 + n * FRAME_NS)
    s, outcome = _ingested(rec.path, tmp_path / "store", IngestOptions(image_size=32))  # the offset estimated
    _all_counted(s, outcome, n)
    assert s["n_frames"] == n  # on HEAD all 40 collapsed into one frame, the rest never counted
    frames = _table(tmp_path / "store", "frames").to_pylist()
    assert [f["timestamp_ns"] for f in frames] == [T0 + k * FRAME_NS for k in range(n)]  # the log times
    ds = vtdata.open(tmp_path / "store")
    assert [_level(ds, s["session_id"], k) for k in range(n)] == pytest.approx([5 + 6 * k for k in range(n)], abs=2)
    assert [int(np.median(_mask(ds, s["session_id"], k))) for k in range(n)] == [k % 3 for k in range(n)]  # its own
    text = "\n".join(outcome.warnings)
    assert f"{n} of {n} camera frames take their log time" in text and "header stamp of 0" in text
    assert "frames_stamp_fallback" in text


def test_distinct_images_with_equal_stamps_are_both_kept_1_ns_apart(tmp_path):
    n = 40
    with open_recording(tmp_path / "pairs", "mcap") as rec:
        for k in range(n):
            stamp = T0 + (k // 2) * 2 * FRAME_NS  # frames 2j and 2j+1 share a stamp
            rec.image(stamp, _jpeg(5 + 6 * k), log_ns=T0 + k * FRAME_NS)
            labels = np.full((24, 32), 1 + k % 2, np.uint8)  # each frame's own mask: 1, 2, 1, 2, ...
            rec.segmentation(stamp, labels, log_ns=T0 + k * FRAME_NS)
        _tactile(rec, T0, T0 + n * FRAME_NS)
    s, outcome = _ingested(rec.path, tmp_path / "store")
    _all_counted(s, outcome, n)
    assert s["n_frames"] == n  # on HEAD each pair merged into one frame
    stamps = [f["timestamp_ns"] for f in _table(tmp_path / "store", "frames").to_pylist()]
    assert stamps == [T0 + (k // 2) * 2 * FRAME_NS + k % 2 for k in range(n)]  # the second of a pair: 1 ns later
    ds = vtdata.open(tmp_path / "store")
    sid = s["session_id"]
    assert [_level(ds, sid, k) for k in range(n)] == pytest.approx([5 + 6 * k for k in range(n)], abs=2)  # arrival order
    assert [int(np.median(_mask(ds, sid, k))) for k in range(n)] == [1 + k % 2 for k in range(n)]  # each frame kept its own mask
    text = "\n".join(outcome.warnings)
    assert f"{n // 2} of {n} camera frames have the time of an earlier frame" in text and "frames_stamp_nudged" in text


@pytest.mark.parametrize("held_bytes", [None, 0, 20_000])  # the default budget, everything in the file, a mix
def test_300_frames_in_reverse_stamp_order_are_all_stored_in_time_order(tmp_path, monkeypatch, held_bytes):
    n = 300
    with open_recording(tmp_path / "reverse", "mcap") as rec:
        _tactile(rec, T0, T0 + n * FRAME_NS)
        for k in reversed(range(n)):  # the file holds the frames latest first (log time = stamp)
            rec.image(T0 + k * FRAME_NS, _jpeg(k % 250))
    if held_bytes is not None:
        monkeypatch.setattr(session_module, "HELD_BYTES", held_bytes)
    s, outcome = _ingested(rec.path, tmp_path / "store")
    _all_counted(s, outcome, n)
    assert s["n_frames"] == n and s["frames_dropped_decode"] == 0  # on HEAD the reorder buffer gave up after 256
    assert s["messages_reordered"] == n - 1
    stamps = [f["timestamp_ns"] for f in _table(tmp_path / "store", "frames").to_pylist()]
    assert stamps == [T0 + k * FRAME_NS for k in range(n)]
    ds = vtdata.open(tmp_path / "store")
    assert [_level(ds, s["session_id"], k) for k in range(0, n, 7)] == pytest.approx([k % 250 for k in range(0, n, 7)], abs=2)
    assert any(f"{n - 1} camera frames arrived after a frame with a later time" in w for w in outcome.warnings)


def test_where_the_reverse_frames_wait_does_not_change_the_store(tmp_path, monkeypatch):
    """In memory, in the temporary file, with one or two image workers: the same bytes."""
    n = 300
    with open_recording(tmp_path / "reverse", "mcap") as rec:
        _tactile(rec, T0, T0 + n * FRAME_NS)
        for k in reversed(range(n)):
            rec.image(T0 + k * FRAME_NS, _jpeg(k % 250))
            rec.segmentation(T0 + k * FRAME_NS, np.full((24, 32), k % 3, np.uint8))
    _ingested(rec.path, tmp_path / "memory")
    monkeypatch.setattr(session_module, "HELD_BYTES", 0)
    _ingested(rec.path, tmp_path / "file", workers=2)
    assert _digest(tmp_path / "memory") == _digest(tmp_path / "file")


def test_a_camera_clock_stepping_back_takes_the_log_time(tmp_path):
    """After 20 frames the camera's clock steps back 10 s (a driver restart); the recorder's goes on."""
    n = 40
    with open_recording(tmp_path / "step", "mcap") as rec:
        for k in range(n):
            log = T0 + 12_000_000 + k * FRAME_NS
            rec.image(T0 + k * FRAME_NS - (10 * 10**9 if k >= 20 else 0), _jpeg(5 + 6 * k), log_ns=log)
        _tactile(rec, T0, T0 + n * FRAME_NS)
    s, outcome = _ingested(rec.path, tmp_path / "store", IngestOptions(image_size=32))
    _all_counted(s, outcome, n)
    assert s["n_frames"] == n  # on HEAD the last 20 frames had no tactile 10 s earlier: dropped
    stamps = np.array([f["timestamp_ns"] for f in _table(tmp_path / "store", "frames").to_pylist()])
    np.testing.assert_array_equal(stamps, T0 + np.arange(n) * FRAME_NS)  # log time - the camera's latency
    text = "\n".join(outcome.warnings)
    assert "20 of 40 camera frames take their log time" in text and "went backwards" in text


def test_a_frame_pass_2_never_meets_is_counted_and_the_rest_come_through(tmp_path):
    """Pass 2 loses one message of a reversed recording (damage between the reads): the other 299 are
    handed on in order, the lost one is counted once and named."""
    n = 300
    with open_recording(tmp_path / "reverse", "mcap") as rec:
        _tactile(rec, T0, T0 + n * FRAME_NS)
        for k in reversed(range(n)):
            rec.image(T0 + k * FRAME_NS, _jpeg(k % 250))
    source = open_source(rec.path)
    roles = detect(source.topics)
    layout = load_layout()
    plan = plan_session(source, roles, layout, OPTS, Binarizer(layout, OPTS))
    lost = T0 + 150 * FRAME_NS
    read = source.read

    def losing(wanted, **kw):
        return (r for r in read(wanted, **kw) if r.role != "camera" or r.stamp_ns != lost)

    source.read = losing
    gen = planned_camera(source, roles, plan, held_bytes=0)
    got = []
    while True:
        try:
            (r, rec_), _, _ = next(gen)
        except StopIteration as stop:
            missing = stop.value
            break
        got.append(r)
        assert rec_.stamp_ns == plan.frame_stamps[r]
    assert got == [r for r in range(n) if r != 150] and missing == 1
    assert any("1 of 300 planned camera frames did not come" in w for w in plan.warnings)


# -- the parts ------------------------------------------------------------------------------------------------
def test_camera_times_keep_good_stamps_and_replace_bad_ones():
    lat = 12_000_000
    t = T0 + np.arange(10, dtype=np.int64) * FRAME_NS
    log = t + lat
    same, why = align.camera_times(t, log)
    np.testing.assert_array_equal(same, t)
    assert (why == align.STAMP_TRUSTED).all()
    # a file in reverse order (log time with it): kept, the plan sorts them
    same, why = align.camera_times(t[::-1], log[::-1])
    np.testing.assert_array_equal(same, t[::-1])
    assert (why == align.STAMP_TRUSTED).all()
    # leading and inner zeros: the log time on the camera clock (the latency of the nearest kept frame)
    s = t.copy()
    s[[0, 1, 5]] = 0
    got, why = align.camera_times(s, log)
    np.testing.assert_array_equal(got, t)
    assert list(np.flatnonzero(why == align.STAMP_UNSET)) == [0, 1, 5]
    # a step back from frame 6 on: those frames take the log time, every later one as well
    s = t.copy()
    s[6:] -= 5 * 10**9
    got, why = align.camera_times(s, log)
    np.testing.assert_array_equal(got, t)
    assert list(np.flatnonzero(why == align.STAMP_BACKWARDS)) == [6, 7, 8, 9]
    # one stamp jumping an hour ahead: that frame alone takes the log time
    s = t.copy()
    s[4] += 3600 * 10**9
    got, why = align.camera_times(s, log)
    np.testing.assert_array_equal(got, t)
    assert list(np.flatnonzero(why == align.STAMP_JUMPED)) == [4]
    # no header at all (the stamp is the log time): nothing to replace
    got, why = align.camera_times(np.zeros(3, np.int64), np.zeros(3, np.int64), np.zeros(3, bool))
    assert (why == align.STAMP_TRUSTED).all()


def test_strictly_increasing_moves_equal_times_apart_in_order():
    t, moved = align.strictly_increasing(np.array([5, 5, 5, 6, 9, 9], np.int64))
    assert t.tolist() == [5, 6, 7, 8, 9, 10] and moved == 4
    t, moved = align.strictly_increasing(np.array([1, 2, 3], np.int64))
    assert t.tolist() == [1, 2, 3] and moved == 0


def _record(k: int, size: int) -> tuple[Record, Image]:
    data = bytes([k % 256]) * size
    return (Record("camera", "/c", k, k, Image("jpeg", memoryview(bytearray(data)))),
            Image("png", bytes([255 - k % 256]) * (size // 2)))


def test_held_frames_stay_within_their_memory_budget_and_come_back_whole():
    held = session_module._Held(budget=10_000)
    peak = 0
    for k in reversed(range(300)):
        rec, mask = _record(k, 1_000)
        held.put(k, rec, mask)
        peak = max(peak, held.in_memory)
    assert peak <= 10_000 and held.spilled == 300 - 6  # 1 500 bytes a frame: six fit
    for k in range(300):
        rec, mask = held.take(k)
        want_rec, want_mask = _record(k, 1_000)
        assert isinstance(rec.payload.data, bytes) and rec.payload.data == bytes(want_rec.payload.data)
        assert mask.data == want_mask.data and rec.stamp_ns == k
    assert len(held) == 0 and held.in_memory == 0 and held.spilled == 0
    held.close()


def test_arrivals_find_each_message_once_in_order_also_after_a_loss():
    stamps = np.array([0, 0, 0, 7, 7], np.int64)
    logs = np.array([1, 2, 2, 3, 3], np.int64)
    arrivals = session_module._Arrivals(stamps, logs)
    assert [arrivals.find(0, 1), arrivals.find(0, 2), arrivals.find(7, 3), arrivals.find(7, 3)] == [0, 1, 3, 4]
    assert arrivals.find(0, 2) == 2  # the one skipped above: still there, once
    assert arrivals.find(0, 2) is None and arrivals.find(9, 9) is None


def test_the_plan_counts_each_kind_of_stamp_trouble(tmp_path):
    """One recording with all three: the counts behind the report's lines."""
    with open_recording(tmp_path / "mixed", "mcap") as rec:
        for k in range(30):
            stamp = 0 if k in (3, 4) else T0 + (k - k % 2 * (k > 20)) * FRAME_NS  # 21/22, 23/24...: pairs
            rec.image(stamp, _jpeg(5 + 6 * k), log_ns=T0 + k * FRAME_NS)
        _tactile(rec, T0, T0 + 30 * FRAME_NS)
    source = open_source(rec.path)
    roles = detect(source.topics)
    layout = load_layout()
    plan = plan_session(source, roles, layout, OPTS, Binarizer(layout, OPTS))
    c = plan.counts
    assert c["camera"] == 30 and c["frames_stamp_fallback"] == 2 and c["frames_stamp_nudged"] == 5
    assert len(plan.frame_stamps) + plan.sync.frames_dropped_sync == 30
    assert (np.diff(plan.frame_stamps) > 0).all()
    assert plan.camera_rank.tolist() == list(range(30))  # the arrival order is the time order here
