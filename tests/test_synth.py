"""vtdata synth: recordings read back with the mcap and rosbags readers, the touch rule, damage."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from tests.conftest import SMALL
from vtdata.layout import load_layout
from vtdata.synth import SynthConfig, synth_session
from vtdata.synth.session import build_scene

CAMERA = "/camera/color/image_raw/compressed"
TACTILE = "/glove/tactile"
JOINTS = "/glove/joint_states"
LAYOUT = load_layout()


def read_mcap(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        for schema, channel, message, decoded in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            out.setdefault(channel.topic, []).append((schema.name, message.log_time, decoded))
    return out


def read_rosbags(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with AnyReader([path]) as reader:
        if reader.is2:
            from vtdata.rosmsg import typestore

            reader.typestore.register({n: t for n, t in typestore(2).fielddefs.items() if n.startswith("vtdex_msgs")})
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic.replace("/usb_cam/image_raw", "/camera/color/image_raw"), []).append(
                (conn.msgtype, t, reader.deserialize(raw, conn.msgtype)))
    return out


def stamp(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + (msg.header.stamp.nanosec if hasattr(msg.header.stamp, "nanosec") else msg.header.stamp.nsec)


@pytest.mark.parametrize("fmt", ["mcap", "ros1", "ros2-sqlite3", "ros2-mcap"])
def test_readback_counts_rates_types_and_images(synth_sessions, fmt):
    truth = synth_sessions[fmt]
    msgs = read_mcap(Path(truth.path)) if fmt == "mcap" else read_rosbags(Path(truth.path))
    assert len(msgs[CAMERA]) == truth.frames_written == 90 - truth.frames_dropped
    assert len(msgs[TACTILE]) == truth.tactile_written == 600
    assert len(msgs[JOINTS]) == truth.joints_written == 300
    types = {topic: {m[0].replace("/msg/", "/") for m in v} for topic, v in msgs.items()}
    assert types[CAMERA] == {"sensor_msgs/CompressedImage"}
    assert types[TACTILE] == {"vtdex_msgs/Tactile"}
    assert types[JOINTS] == {"sensor_msgs/JointState"}
    for topic, hz in [(CAMERA, 30), (TACTILE, 200), (JOINTS, 100)]:
        stamps = np.sort([stamp(m[2]) for m in msgs[topic]])
        rate = 1e9 / np.median(np.diff(stamps))
        assert rate == pytest.approx(hz, rel=0.03), topic
    for _, _, m in msgs[CAMERA][::20]:
        img = cv2.imdecode(np.frombuffer(bytes(m.data), np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (SMALL["height"], SMALL["width"], 3) and m.format == "jpeg"
    tac = msgs[TACTILE][0][2]
    assert len(tac.raw) == 20 and tac.layout == "glove20"
    assert len(msgs[JOINTS][0][2].name) == 24
    info = json.loads(msgs["/vtdex/session"][0][2].data)
    assert info["task"] == "bottle_cap" and info["layout"] == "glove20"


def test_imperfections_clock_offset_reordering_dropped(synth_sessions):
    truth = synth_sessions["mcap"]
    msgs = read_mcap(Path(truth.path))
    log_order = [stamp(m[2]) for m in msgs[TACTILE]]
    backwards = int(np.sum(np.diff(log_order) < 0))
    assert backwards == truth.tactile_reordered > 0
    # the glove's header stamps run on its own clock: compare arrival minus stamp per device
    cam = np.median([m[1] - stamp(m[2]) for m in msgs[CAMERA]])
    tac = np.median([m[1] - stamp(m[2]) for m in msgs[TACTILE]])
    assert abs((cam - tac) - truth.clock_offset_ns) < 15e6  # latencies differ by ~10 ms
    assert abs(truth.clock_offset_ns) >= 20e6
    intervals = np.diff(np.sort([stamp(m[2]) for m in msgs[CAMERA]]))
    assert intervals.std() > 0.5e6  # jittered, not a perfect grid


def test_touch_follows_drawn_pad_overlap(synth_sessions):
    """On sampled instants, re-render the masks: a pad reads contact iff its disc overlaps the object."""
    truth = synth_sessions["mcap"]
    _, _, renderer, timeline = build_scene(truth.seed, truth.task, SynthConfig(**SMALL))
    msgs = read_mcap(Path(truth.path))
    by_stamp = {stamp(m[2]): np.asarray(m[2].raw) for m in msgs[TACTILE]}
    normalised_threshold = LAYOUT.glove_threshold * LAYOUT.full_scale_v
    checked_contacts = 0
    for j in range(0, len(truth.tactile_true_ns), 7):
        t = (truth.tactile_true_ns[j] - truth.start_ns) / 1e9
        pose = timeline.pose(t)
        overlap = (renderer.pad_masks(pose) & renderer.object_mask(pose)[None]).any(axis=(1, 2))
        np.testing.assert_array_equal(overlap, truth.tactile_contact[j])
        volts = by_stamp[int(truth.tactile_true_ns[j] + truth.clock_offset_ns)]
        np.testing.assert_array_equal(volts > normalised_threshold, overlap)
        checked_contacts += overlap.sum()
    assert checked_contacts > 20  # the sample holds real contacts, not only empty frames


def test_contacts_reach_most_sensors_over_sessions():
    """Over a few sessions every finger's pads fire: a model can learn all 20 sensors."""
    seen = np.zeros(20, bool)
    for seed in range(6):
        _, _, renderer, timeline = build_scene(seed, None, SynthConfig(seconds=8, width=160, height=120))
        for t in np.arange(0, 8, 0.05):
            seen |= renderer.touch(timeline.pose(t))[0]
    assert seen[:15].sum() >= 13 and seen.sum() >= 15, np.flatnonzero(~seen)


def _digest(path: Path) -> str:
    files = sorted(path.rglob("*")) if path.is_dir() else [path]
    h = hashlib.sha256()
    for f in files:
        if f.is_file() and f.suffix != ".yaml":
            h.update(f.read_bytes())
    return h.hexdigest()


def test_same_seed_same_content(tmp_path):
    cfg = SynthConfig(seconds=1.0, width=96, height=72)
    a = synth_session(tmp_path / "a", "mcap", seed=3, cfg=cfg)
    b = synth_session(tmp_path / "b", "mcap", seed=3, cfg=cfg)
    c = synth_session(tmp_path / "c", "mcap", seed=4, cfg=cfg)
    assert _digest(Path(a.path)) == _digest(Path(b.path)) != _digest(Path(c.path))


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vtdata.cli", *args], capture_output=True, text=True, timeout=120)


def test_cli_writes_sessions_and_summary(tmp_path):
    res = _cli("synth", "--sessions", "2", "--seconds", "1", "--size", "96x72", "--out", str(tmp_path), "--format", "ros2-sqlite3")
    assert res.returncode == 0, res.stderr
    assert "session_000" in res.stdout and "session_001" in res.stdout
    assert (tmp_path / "session_000" / "metadata.yaml").exists()
    bad = _cli("synth", "--size", "big", "--out", str(tmp_path))
    assert bad.returncode != 0 and "WIDTHxHEIGHT" in bad.stderr


def test_damage_truncate_loses_the_footer(tmp_path):
    res = _cli("synth", "--seconds", "2", "--size", "96x72", "--out", str(tmp_path), "--damage", "truncate")
    assert res.returncode == 0, res.stderr
    path = tmp_path / "session_000_truncate.mcap"
    with open(path, "rb") as fh:
        data = fh.read()
    assert not data.endswith(b"\x89MCAP0\r\n")  # the closing magic is gone
    from mcap.stream_reader import StreamReader

    with pytest.raises(Exception):  # noqa: B017 (the mcap reader fails in several ways on a cut file)
        list(StreamReader(open(path, "rb")).records)  # noqa: SIM115


def test_damage_corrupt_chunk_fails_the_crc(tmp_path):
    res = _cli("synth", "--seconds", "2", "--size", "320x240", "--out", str(tmp_path), "--damage", "corrupt-chunk")
    assert res.returncode == 0, res.stderr
    assert "corrupted" in res.stdout
    from mcap.stream_reader import CRCValidationError, StreamReader

    with open(tmp_path / "session_000_corrupt-chunk.mcap", "rb") as fh, pytest.raises(CRCValidationError):
        list(StreamReader(fh, validate_crcs=True).records)


@pytest.mark.parametrize("damage", ["missing-tactile", "wrong-length", "nan"])
def test_damage_message_level(tmp_path, damage):
    truth = synth_session(tmp_path / "d", "mcap", seed=1, cfg=SynthConfig(seconds=2, width=96, height=72, damage=damage, damage_fraction=0.05))
    msgs = read_mcap(Path(truth.path))
    if damage == "missing-tactile":
        assert TACTILE not in msgs and CAMERA in msgs
        return
    raws = [np.asarray(m[2].raw) for m in msgs[TACTILE]]
    if damage == "wrong-length":
        lengths = {len(r) for r in raws}
        assert lengths >= {19, 20} or lengths >= {20, 21}
    else:
        assert 0 < sum(np.isnan(r).any() for r in raws) < len(raws) // 2


def test_unknown_damage_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown damage"):
        synth_session(tmp_path / "x", "mcap", seed=0, cfg=SynthConfig(seconds=1, damage="fire"))
