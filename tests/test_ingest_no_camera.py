"""Stores without a camera: a profile without a camera role, the touch stream as the frame clock (or
--frame-rate), frames of tactile and joints, and T models trained on them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import vtdata
from tests.cli import run
from vtdata.recording import RecordingWriter
from vtdata.store.validate import validate_store

RATE, SECONDS = 200, 1.0


def _anyskin(path: Path, fmt: str = "ros2-mcap") -> np.ndarray:
    """A rosbag2 MCAP of a skin sensor without a camera: Float32MultiArray of 20 values at 200 Hz (no header:
    stamped by their log times), and joint states at 100 Hz. Returns the values written."""
    rng = np.random.default_rng(1)
    n = int(RATE * SECONDS)
    values = (0.04 + 0.01 * rng.random((n, 20))).astype(np.float32)
    values[50:90, 3] = 2.0  # a press of sensor 3
    values[121:123, 7] = 2.0  # a 10 ms tap of sensor 7 (0.605 and 0.610 s)
    t0 = 1_700_000_000_000_000_000
    with RecordingWriter(path, fmt) as rec:
        types = rec.types
        layout = types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        for i in range(n):
            msg = types["std_msgs/msg/Float32MultiArray"](layout=layout, data=values[i])
            rec.message("/anyskin/data", "std_msgs/msg/Float32MultiArray", msg, t0 + i * 5_000_000)
            if i % 2 == 0:
                rec.joints(t0 + i * 5_000_000, [f"j{k}" for k in range(3)], np.full(3, i / n))
    return values


def _profile(tmp_path: Path, **extra) -> Path:
    doc = {"name": "anyskin", "layout": "glove20", "description": "a skin sensor, no camera", **extra,
           "roles": {"tactile": {"topic": "/anyskin/data", "types": ["std_msgs/msg/Float32MultiArray"], "required": True},
                     "joints": {"topic": "/joint_states", "types": ["sensor_msgs/msg/JointState"]}}}
    path = tmp_path / f"anyskin{len(extra)}.json"  # load_profile caches by path: one file per content
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[Path, np.ndarray]:
    path = tmp_path_factory.mktemp("anyskin") / "skin"
    return path, _anyskin(path)


def test_one_frame_per_touch_message(recording, tmp_path):
    path, values = recording
    profile = _profile(tmp_path)
    r = run("vtdata", "ingest", path, "--profile", profile, "--out", tmp_path / "store", "--no-progress", check=True)
    assert "1 ingested" in r.stdout
    assert validate_store(tmp_path / "store", deep=True) == []
    ds = vtdata.open(tmp_path / "store")
    assert "image_size" not in ds.stores[0].manifest
    f = ds.frames(pandas=True)
    assert len(f) == len(values) and (f.image_bytes == 0).all()
    assert np.allclose(np.stack(f.tactile_raw), values)  # each frame one message: its own values
    contact = np.stack(f.tactile)
    assert contact[60, 3] == 1 and contact[10, 3] == 0 and contact[121, 7] == 1
    assert np.allclose(np.diff(f.timestamp_ns), 5_000_000)
    assert np.stack(f.proprio).shape == (len(values), 3)
    s = ds.sessions.iloc[0]
    assert s.image_height == 0 and abs(s.duration_s - (len(values) - 1) / RATE) < 1e-6
    with pytest.raises(KeyError, match="stored without an image"):
        ds.image(s.session_id, 0)
    batch = next(iter(ds.torch("train", fields=("tactile", "proprio"), batch_size=8)))
    assert batch["tactile"].shape == (8, 20)
    with pytest.raises(ValueError, match="stored without an image"):
        next(iter(ds.torch("train", fields=("image", "tactile"), batch_size=8)))


def test_profile_init_drafts_a_profile_without_a_camera(recording, tmp_path):
    path, values = recording
    r = run("vtdata", "profile", "init", path)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert set(doc["roles"]) == {"tactile", "joints"} and "the touch stream is the frame clock" in doc["description"]
    (tmp_path / "draft.json").write_text(r.stdout)
    run("vtdata", "ingest", path, "--profile", tmp_path / "draft.json", "--out", tmp_path / "s", "--no-progress", check=True)
    assert len(vtdata.open(tmp_path / "s").frames(pandas=True)) == len(values)


def test_frame_rate_takes_the_window_max(recording, tmp_path):
    path, values = recording
    store = tmp_path / "store30"
    run("vtdata", "ingest", path, "--profile", _profile(tmp_path), "--frame-rate", 30, "--out", store, "--no-progress",
        check=True)
    f = vtdata.open(store).frames(pandas=True)
    assert len(f) == 30 and np.allclose(np.diff(f.timestamp_ns), 1e9 / 30, atol=1)
    raw = np.stack(f.tactile_raw)
    # the 10 ms tap of sensor 7 (samples 121, 122: 0.605 s, 0.610 s) is in the one frame whose window holds it
    k = int(np.ceil(0.605 * 30))  # frame 19: (0.600, 0.633]
    assert raw[k, 7] == 2.0 and (raw[:, 7] == 2.0).sum() == 1
    # the profile's own frame_rate does the same
    profile = _profile(tmp_path, frame_rate=30)
    run("vtdata", "ingest", path, "--profile", profile, "--out", tmp_path / "p30", "--no-progress", check=True)
    assert len(vtdata.open(tmp_path / "p30").frames(pandas=True)) == 30


def test_refusals(recording, tmp_path, synth_sessions):
    path, _ = recording
    store = tmp_path / "store"
    run("vtdata", "ingest", path, "--profile", _profile(tmp_path), "--out", store, "--no-progress", check=True)
    # a recording with a camera into the store without one: one line, nothing appended
    r = run("vtdata", "ingest", synth_sessions["mcap"].path, "--out", store, "--no-progress")
    assert r.returncode != 0 and "holds no camera frames" in r.stderr
    assert len(vtdata.open(store).sessions) == 1
    # a profile with neither a camera nor touch
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "bad", "layout": "none", "roles": {
        "joints": {"topic": "/joint_states", "types": ["sensor_msgs/msg/JointState"]}}}))
    r = run("vtdata", "ingest", path, "--profile", bad, "--out", tmp_path / "x", "--no-progress")
    assert r.returncode != 0 and "roles" in r.stderr and not (tmp_path / "x").exists()


def test_t_model_trains_and_v_is_refused(recording, tmp_path):
    path, _ = recording
    store = tmp_path / "store"
    run("vtdata", "ingest", path, "--profile", _profile(tmp_path), "--frame-rate", 50, "--val-fraction", 0,
        "--out", store, "--no-progress", check=True)
    r = run("vtmae", "train", "--data", store, "--out", tmp_path / "vt", "--modalities", "VT", "--max-steps", 2)
    assert r.returncode != 0 and "holds no camera frames" in r.stderr and "--modalities T" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = run("vtmae", "train", "--data", store, "--out", tmp_path / "t", "--modalities", "T", "--max-steps", 4, "--preset", "tiny", "--no-progress",
            "--batch-size", 8, "--num-workers", 0)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "t" / "latest.json").exists()
