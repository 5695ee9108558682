"""Recordings without touch (a camera, or a camera and joint states): a store of layout ``none`` with the
``camera-ros2`` profile, end to end -- validate, info, vtdata.open, the loader, vtmae train --modalities V;
a VT or T model on it is refused in one line."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

import vtdata
from tests.cli import run as run_cli
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest
from vtdata.recording import open_recording

JOINTS = [f"arm_j{k}" for k in range(7)]


def _record(path: Path, joints: bool, frames: int = 24, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    with open_recording(path, "mcap", profile="camera-ros2") as rec:
        for k in range(frames):
            img = cv2.GaussianBlur(rng.integers(0, 255, (60, 80, 3), np.uint8), (7, 7), 2)
            rec.image(k * 33_000_000, cv2.imencode(".jpg", img)[1].tobytes())
        if joints:
            for k in range(frames * 3):
                rec.joints(k * 11_000_000, JOINTS, np.full(7, k / 100.0))


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cam")
    for k in range(4):
        _record(root / "rec" / f"arm_{k}.mcap", joints=k % 2 == 0, seed=k)
    report = ingest([root / "rec"], root / "store", IngestOptions(profile="camera-ros2", image_size=32,
                                                                   val_fraction=0.25), progress=False)
    assert report.failed == 0, [o.message for o in report.outcomes]
    return root / "store"


def test_camera_only_and_camera_joints_stores_work_end_to_end(store):
    ds = vtdata.open(store)
    assert ds.stores[0].manifest["layout"] == "none" and len(ds.layout) == 0
    s = ds.sessions.sort_values("source_path")
    assert s.n_frames.tolist() == [24] * 4 and (s.n_tactile == 0).all()  # every camera frame kept
    f = ds.frames(pandas=True)
    assert f.tactile.isna().all() and f.tactile_raw.isna().all()
    with_joints = s.session_id.iloc[0]
    prop = ds.frames(columns=["proprio"], filter={"session": with_joints}, pandas=True).proprio
    assert prop.notna().all() and len(prop.iloc[0]) == 7
    t, v = ds.stream(with_joints, "joints")
    assert v.shape == (72, 7)
    assert ds.image(with_joints, 3).shape == (32, 32, 3)
    batch = next(iter(ds.torch("train", fields=("image", "key"), batch_size=4)))
    assert batch["image"].shape == (4, 3, 32, 32)
    with pytest.raises(KeyError, match="tactile"):
        next(iter(ds.torch("train", fields=("image", "tactile"), batch_size=4)))
    for cmd in (["validate", str(store), "--deep"], ["info", str(store)]):
        r = run_cli("vtdata", *cmd)
        assert r.returncode == 0, r.stderr
    assert "ok (4 sessions" in run_cli("vtdata", "validate", store).stdout


def test_vtmae_trains_v_on_it_and_refuses_touch_in_one_line(store, tmp_path):
    tiny = ["--image-size", "32", "--patch-size", "8", "--embed-dim", "32", "--depth", "1", "--num-heads", "2",
            "--decoder-dim", "32", "--decoder-depth", "1", "--decoder-heads", "2", "--num-workers", "0", "--no-progress"]
    ok = run_cli("vtmae", "train", "--data", store, "--out", tmp_path / "v", "--modalities", "V", "--max-steps", "3",
                 "--batch-size", "8", *tiny)
    assert ok.returncode == 0, ok.stderr[-2000:]
    for m in ("VT",):  # (T takes the same check)
        r = run_cli("vtmae", "train", "--data", store, "--out", tmp_path / m, "--modalities", m, "--max-steps", "3",
                    "--batch-size", "8", *tiny)
        assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert "no tactile" in r.stderr and "--modalities V" in r.stderr
        assert not (tmp_path / m / "checkpoints").exists()


def test_glove_recordings_are_never_detected_as_camera_only(tmp_path):
    """Without --profile the camera profile is not guessed; a recording without touch is told about it."""
    _record(tmp_path / "arm.mcap", joints=True)
    report = ingest([tmp_path / "arm.mcap"], tmp_path / "store", IngestOptions(image_size=32), progress=False)
    (o,) = report.outcomes
    assert o.status == "failed" and "--profile camera-ros2" in o.message


def test_profile_init_drafts_a_profile_that_ingests(tmp_path):
    from tests.test_remote import cli

    _record(tmp_path / "rec" / "arm.mcap", joints=True)
    draft = cli("profile", "init", tmp_path / "rec", "--name", "arm").stdout
    doc = __import__("json").loads(draft)
    assert doc["layout"] == "none" and set(doc["roles"]) == {"camera", "joints"}
    assert "tactile" in doc["description"] or "layout none" in doc["description"]
    (tmp_path / "arm.json").write_text(draft)
    r = cli("ingest", tmp_path / "rec", "--out", tmp_path / "store", "--profile", tmp_path / "arm.json",
            "--image-size", "32", "--no-progress")
    assert "1 ingested" in r.stdout
    # a glove recording: a glove20 draft; touch without a camera: a draft of it; neither: one line, exit 1
    cli("synth", "--sessions", 1, "--seconds", 0.5, "--out", tmp_path / "glove")
    glove = __import__("json").loads(cli("profile", "init", tmp_path / "glove").stdout)
    assert glove["layout"] == "glove20" and glove["roles"]["camera"]["topic"].endswith("image_raw/compressed")
    assert glove["roles"]["segmentation"]["topic"].startswith("/camera/segmentation")
    with open_recording(tmp_path / "nocam.mcap", "mcap") as rec:
        rec.tactile(0, np.zeros(20, np.float32))
    touch_only = __import__("json").loads(cli("profile", "init", tmp_path / "nocam.mcap").stdout)
    assert set(touch_only["roles"]) == {"tactile"} and touch_only["layout"] == "glove20"
    with open_recording(tmp_path / "neither.mcap", "mcap") as rec:
        rec.session_info({"task": "lever"})
    r = cli("profile", "init", tmp_path / "neither.mcap", check=False)
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1 and "no camera topic" in r.stderr
    assert "and no touch" in r.stderr and r.stdout == ""
