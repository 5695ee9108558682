"""Every sample a recording holds and the store does not is counted: undecodable masks and extra-camera
pictures (report, ``sessions.masks_dropped`` / ``pictures_dropped``, a warning), and a role whose topic
lists messages none of which can be read (``sessions.roles_lost``, a warning naming the topic, exit 1)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

import vtdata
from benchmarks._hostile import T0
from benchmarks._hostile import glove as _glove
from benchmarks._hostile import lying_summary as _lying_summary
from benchmarks._hostile import raw_mask as _mask
from tests.cli import run as run_cli
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest
from vtdata.recording import open_recording

ROOT = Path(__file__).resolve().parents[1]
FRAME = 33_333_333


def test_undecodable_masks_are_counted_and_their_frames_stored_without_one(tmp_path):
    good = cv2.imencode(".png", np.ones((48, 64), np.uint8))[1].tobytes()
    with open_recording(tmp_path / "rec", "mcap") as rec:
        _glove(rec, 8, after_frame=lambda rec, i, t: _mask(rec, t, good[: len(good) // 2] if i in (2, 5) else good))
        path = Path(rec.path)
    report = ingest([path], tmp_path / "store", IngestOptions(image_size=32), progress=False)
    (o,) = report.outcomes
    assert o.status == "ingested" and o.frames == 8 and o.dropped_samples == 2 and not report.lost_work
    assert sum("segmentation mask cannot be decoded" in w for w in o.warnings) == 2, o.warnings
    s = vtdata.open(tmp_path / "store").sessions.iloc[0]
    assert s.masks_dropped == 2 and s.pictures_dropped == 0 and pd.isna(s.roles_lost)
    has = vtdata.open(tmp_path / "store").frames(columns=["has_mask"], pandas=True).has_mask.tolist()
    assert has == [True, True, False, True, True, False, True, True]


def test_undecodable_extra_camera_pictures_are_counted(tmp_path):
    profile = {"name": "wrist", "roles": {
        "camera": {"required": True, "topic": "/camera/color/image_raw/compressed", "types": ["sensor_msgs/msg/CompressedImage"]},
        "tactile": {"topic": "/glove/tactile", "types": ["vtdex_msgs/msg/Tactile"]},
        "camera_wrist": {"topic": "/wrist/image_raw", "types": ["sensor_msgs/msg/Image"]}}}
    (tmp_path / "p.json").write_text(json.dumps(profile))
    with open_recording(tmp_path / "rec", "mcap") as rec:
        _glove(rec, 6)
        for i in range(6):
            ok = np.zeros((16, 16, 3), np.uint8).tobytes()
            rec.raw_image(T0 + i * FRAME, ok if i != 3 else ok[:100], 16, 16, "rgb8", topic="/wrist/image_raw")
        path = Path(rec.path)
    report = ingest([path], tmp_path / "store", IngestOptions(profile=str(tmp_path / "p.json"), image_size=32),
                    progress=False)
    (o,) = report.outcomes
    assert o.status == "ingested" and o.dropped_samples == 1 and not report.lost_work, (o.message, o.warnings)
    assert any("camera wrist" in w and "1 of them undecodable" in w for w in o.warnings), o.warnings
    assert vtdata.open(tmp_path / "store").sessions.iloc[0].pictures_dropped == 1


def test_a_role_whose_messages_cannot_be_read_is_counted_and_the_exit_status_says_work_was_lost(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    with open_recording(src / "lying", "mcap") as rec:
        _glove(rec, 8, joints=True)
        lying = Path(rec.path)
    lie = _lying_summary(lying)
    with open_recording(src / "fine", "mcap") as rec:
        _glove(rec, 5, joints=True)
    r = run_cli("vtdata", "ingest", src, "--out", tmp_path / "store", "--image-size", "32", "--no-progress")
    assert r.returncode == 1, r.stderr
    assert f"topic {lie} (joints): the recording lists 24 messages but none could be read" in r.stderr
    assert "(without joints)" in r.stdout and "1 stored without a role" in r.stdout and "2 ingested" in r.stdout
    s = vtdata.open(tmp_path / "store").sessions.set_index("source_path")
    assert json.loads(s.loc[str(lying), "roles_lost"]) == ["joints"] and s.loc[str(lying), "n_joints"] == 0
    assert pd.isna(s.loc[str(src / "fine.mcap"), "roles_lost"]) and s.loc[str(src / "fine.mcap"), "n_joints"] == 15
