"""Several cameras in one recording: the ``camera`` role is the frame clock; ``camera_<name>`` roles give
each sample its nearest frame of that camera (colour as NAME.jpg, 16-bit depth as NAME.npy, lossless)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

import vtdata
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest
from vtdata.recording import open_recording

S = 32


def test_a_wrist_camera_and_a_depth_camera_beside_the_clock(tmp_path):
    profile = {"name": "three-cams", "layout": "none", "roles": {
        "camera": {"required": True, "topic": "/camera/color/image_raw/compressed", "types": ["sensor_msgs/msg/CompressedImage"]},
        "camera_wrist": {"topic": "/wrist/image_raw", "types": ["sensor_msgs/msg/Image"]},
        "camera_depth": {"topic": "/depth/image_raw", "types": ["sensor_msgs/msg/Image"]}}}
    (tmp_path / "p.json").write_text(json.dumps(profile))
    rng = np.random.default_rng(1)
    wrist, depth = [], []
    with open_recording(tmp_path / "rec.mcap", "mcap") as rec:
        for k in range(10):  # the clock at 30 Hz
            rec.image(k * 33_000_000, cv2.imencode(".jpg", rng.integers(0, 255, (S, S, 3), np.uint8))[1].tobytes())
        for k in range(1, 7):  # the wrist at 15 Hz, 4 ms after every other clock frame; it starts late
            img = cv2.GaussianBlur(rng.integers(0, 255, (S, S, 3), np.uint8), (5, 5), 2)
            wrist.append((k * 66_000_000 + 4_000_000, img))
            rec.raw_image(k * 66_000_000 + 4_000_000, img.tobytes(), S, S, "rgb8", topic="/wrist/image_raw")
        for k in range(10):
            d = (np.arange(S * S, dtype=np.uint16).reshape(S, S) * 61 + k * 1000).astype(np.uint16)  # > 8 bits
            depth.append(d)
            rec.raw_image(k * 33_000_000, d.tobytes(), S, S, "16UC1", topic="/depth/image_raw")
    report = ingest([tmp_path / "rec.mcap"], tmp_path / "store", IngestOptions(profile=str(tmp_path / "p.json"),
                                                                               image_size=S, tolerance_ms=40), progress=False)
    (o,) = report.outcomes
    assert o.status == "ingested" and o.frames == 10, o.message
    assert any("camera wrist" in w and "1 of 10 frames" in w for w in o.warnings)  # frame 0: nothing within 40 ms
    ds = vtdata.open(tmp_path / "store")
    sid = ds.sessions.session_id.iloc[0]
    times = np.array([t for t, _ in wrist])
    for i in range(10):
        np.testing.assert_array_equal(ds.image(sid, i, camera="depth"), depth[i])  # 16 bits, exactly
        if i == 0:
            continue
        k = int(np.argmin(np.abs(times - i * 33_000_000)))
        got = ds.image(sid, i, camera="wrist").astype(int)
        diffs = [np.abs(got - img.astype(int)).mean() for _, img in wrist]  # rgb8 in, RGB out
        assert diffs[k] < 8 and min(d for j, d in enumerate(diffs) if j != k) > 15, (i, diffs)  # that frame, no other
    with pytest.raises(KeyError, match="camera 'wrist'"):
        ds.image(sid, 0, camera="wrist")
    batch = next(iter(ds.torch("train", fields=("image", "depth"), batch_size=4, shuffle_buffer=0)))
    assert batch["depth"].shape == (4, S, S)
    assert ds.image(sid, 0).shape == (S, S, 3)
    with pytest.raises(KeyError, match="has no member 'wrist.jpg'"):  # a gap: the field cannot be batched, said by name
        next(iter(ds.torch("train", fields=("image.wrist",), batch_size=2, shuffle_buffer=0)))
    from vtdata.store.validate import validate_store

    assert validate_store(tmp_path / "store", deep=True) == []
    # within 80 ms every frame has a wrist picture: the loader batches them
    ingest([tmp_path / "rec.mcap"], tmp_path / "wide", IngestOptions(profile=str(tmp_path / "p.json"), image_size=S,
                                                                     tolerance_ms=80), progress=False)
    wide = vtdata.open(tmp_path / "wide")
    b = next(iter(wide.torch("train", fields=("image", "image.wrist"), batch_size=3, shuffle_buffer=0)))
    got = np.asarray(b["image.wrist"])
    assert got.shape == (3, S, S, 3) and got.dtype == np.uint8  # (B, H, W, 3) RGB
    assert np.abs(got[0].astype(int) - wrist[0][1].astype(int)).mean() < 8


def test_camera_info_is_the_clock_cameras_intrinsics_never_an_extra_camera(synth_sessions, tmp_path):
    """A glove recording carries ``camera_info`` (a ``camera_`` name): it is not matched as a picture stream
    (which warned that no frame had a picture of it), and it is not hinted-only: detection by type applies to it."""
    from vtdata.profiles import extra_camera, load_profile

    assert extra_camera("camera_info") is None and extra_camera("camera_wrist") == "wrist"
    assert not load_profile("glove-ros2").roles["camera_info"].hinted_only
    report = ingest([synth_sessions["mcap"].path], tmp_path / "store", IngestOptions(image_size=S), progress=False)
    (o,) = report.outcomes
    assert o.status == "ingested" and not [w for w in o.warnings if "camera info" in w], o.warnings
    ds = vtdata.open(tmp_path / "store")
    assert json.loads(ds.sessions.camera_info.iloc[0])["width"] == 160
