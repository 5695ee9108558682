"""Tactile layouts of your own, from a layout file next to the profile: a 6-axis force/torque sensor
(geometry_msgs/WrenchStamped read by field paths, contact by the layout's thresholds) and a 16-taxel
array without thresholds (raw values only; messages of the wrong length counted and reported)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import vtdata
from tests.cli import run as run_cli
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest
from vtdata.recording import open_recording

AXES = ["force_x", "force_y", "force_z", "torque_x", "torque_y", "torque_z"]
FIELDS = [f"wrench.{a.split('_')[0]}.{a[-1]}" for a in AXES]


def _camera(rec, frames: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for k in range(frames):
        img = cv2.GaussianBlur(rng.integers(0, 255, (48, 64, 3), np.uint8), (5, 5), 2)
        rec.image(k * 33_000_000, cv2.imencode(".jpg", img)[1].tobytes())


def _profile(tmp: Path, name: str, tactile: dict, layout: dict) -> Path:
    (tmp / f"{layout['id']}.json").write_text(json.dumps(layout))
    doc = {"name": name, "layout": layout["id"], "roles": {
        "camera": {"required": True, "topic": "/camera/color/image_raw/compressed", "types": ["sensor_msgs/msg/CompressedImage"]},
        "tactile": {"required": True, **tactile}}}
    path = tmp / f"{name}.json"
    path.write_text(json.dumps(doc))
    return path


def _force(k: int) -> np.ndarray:
    return np.array([k * 0.05, -1.0, 3.0 * (k % 40 > 20), 0.1, 0.0, 12.0 * (k % 50 > 25)], np.float64)


@pytest.fixture(scope="module")
def wrench_store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ft")
    profile = _profile(tmp, "ft-arm", {"topic": "/ft_sensor/wrench", "types": ["geometry_msgs/msg/WrenchStamped"],
                                       "fields": FIELDS},
                       {"id": "wrench6", "sensors": [{"name": a} for a in AXES],
                        "binarize": {"threshold": [2.0, 2.0, 2.0, 10.0, 10.0, 10.0]}})
    for s in range(2):
        with open_recording(tmp / "rec" / f"ft_{s}.mcap", "mcap") as rec:
            _camera(rec, 20, s)
            T = rec.types
            for k in range(140):
                f = _force(k)
                msg = T["geometry_msgs/msg/WrenchStamped"](
                    header=rec._header(k * 5_000_000, "ft"),
                    wrench=T["geometry_msgs/msg/Wrench"](force=T["geometry_msgs/msg/Vector3"](x=f[0], y=f[1], z=f[2]),
                                                          torque=T["geometry_msgs/msg/Vector3"](x=f[3], y=f[4], z=f[5])))
                rec.message("/ft_sensor/wrench", "geometry_msgs/msg/WrenchStamped", msg, k * 5_000_000)
    report = ingest([tmp / "rec"], tmp / "store", IngestOptions(profile=str(profile), image_size=32, val_fraction=0.5),
                    progress=False)
    assert report.failed == 0, [o.message for o in report.outcomes]
    return tmp / "store"


def test_a_force_torque_sensor_is_a_six_channel_layout(wrench_store):
    ds = vtdata.open(wrench_store)
    assert ds.layout.id == "wrench6" and ds.layout.names == AXES  # from the store's manifest, not a file here
    sid = ds.sessions.session_id.iloc[0]
    t, v = ds.stream(sid, "tactile")
    assert v.shape == (140, 6)
    np.testing.assert_allclose(v, np.stack([_force(k) for k in range(140)]).astype(np.float32))
    f = ds.frames(columns=["tactile", "tactile_raw"], filter={"session": sid}, pandas=True)
    raw, binary = np.stack(f.tactile_raw.to_numpy()), np.stack(f.tactile.to_numpy())
    assert raw.shape[1] == 6 and binary.shape[1] == 6
    np.testing.assert_array_equal(binary, (raw > [2, 2, 2, 10, 10, 10]).astype(np.uint8))  # window max over the frame
    assert binary[:, 2].any() and not binary[:, 1].any()
    batch = next(iter(ds.torch("train", fields=("image", "tactile"), batch_size=4)))
    assert tuple(batch["tactile"].shape) == (4, 6)
    for cmd in (["validate", str(wrench_store), "--deep"], ["info", str(wrench_store)]):
        r = run_cli("vtdata", *cmd)
        assert r.returncode == 0, r.stderr


def test_vtmae_takes_the_number_of_tactile_tokens_from_the_store(wrench_store, tmp_path):
    tiny = ["--image-size", "32", "--patch-size", "8", "--embed-dim", "32", "--depth", "1", "--num-heads", "2",
            "--decoder-dim", "32", "--decoder-depth", "1", "--decoder-heads", "2", "--num-workers", "0", "--no-progress"]
    r = run_cli("vtmae", "train", "--data", wrench_store, "--out", tmp_path / "vt", "--max-steps", "2", "--batch-size", "4",
                *tiny)
    assert r.returncode == 0, r.stderr[-2000:]
    from vtmae import checkpoint as ckpt_io

    cfg = ckpt_io.read_config(ckpt_io.resolve(tmp_path / "vt"))
    assert cfg.num_tactile == 6 and cfg.layout == "wrench6"


def test_a_16_taxel_array_without_thresholds_keeps_raw_values_and_counts_bad_lengths(tmp_path):
    profile = _profile(tmp_path, "skin", {"topic": "/skin/taxels", "types": ["std_msgs/msg/Float32MultiArray"]},
                       {"id": "taxel16", "sensors": [{"name": f"t{k:02d}", "grid": [k // 4, k % 4]} for k in range(16)],
                        "grid": {"rows": ["a", "b", "c", "d"], "cols": ["1", "2", "3", "4"]}})
    with open_recording(tmp_path / "rec" / "skin.mcap", "mcap") as rec:
        _camera(rec, 16)
        T = rec.types
        for k in range(110):
            n = 15 if k % 10 == 3 else 16  # every tenth message one value short
            msg = T["std_msgs/msg/Float32MultiArray"](
                layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0), data=np.full(n, k / 10, np.float32))
            rec.message("/skin/taxels", "std_msgs/msg/Float32MultiArray", msg, k * 5_000_000)
    report = ingest([tmp_path / "rec"], tmp_path / "store", IngestOptions(profile=str(profile), image_size=32), progress=False)
    (o,) = report.outcomes
    assert o.status == "ingested" and o.dropped_messages == 11
    assert any("length 15, expected 16" in w for w in o.warnings)
    ds = vtdata.open(tmp_path / "store")
    f = ds.frames(pandas=True)
    assert f.tactile.isna().all() and len(f.tactile_raw.iloc[0]) == 16  # raw kept, no contact events without thresholds
    assert ds.layout.vector_to_grid(np.arange(16)).shape == (4, 4)
    r = run_cli("vtmae", "train", "--data", tmp_path / "store", "--out", tmp_path / "vt", "--max-steps", "1", "--no-progress")
    assert r.returncode != 0 and "no thresholds" in r.stderr and len(r.stderr.strip().splitlines()) == 1
