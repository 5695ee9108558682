"""vtdata synth: recordings read back with the mcap and rosbags readers, the touch rule, damage."""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from tests import cli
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


def test_touch_is_overlap_and_press_and_hovers_read_no_contact(synth_sessions):
    """Glove world (the default), on sampled instants re-rendered: a pad reads contact iff its disc overlaps
    the object and its finger presses; a finger over the object that hovers reads nothing, in the file too."""
    truth = synth_sessions["mcap"]
    assert truth.world == "glove"
    _, _, renderer, timeline = build_scene(truth.seed, truth.task, SynthConfig(**SMALL))
    msgs = read_mcap(Path(truth.path))
    by_stamp = {stamp(m[2]): np.asarray(m[2].raw) for m in msgs[TACTILE]}
    normalised_threshold = LAYOUT.glove_threshold * LAYOUT.full_scale_v
    contacts = hovers_over = 0
    for j in range(0, len(truth.tactile_true_ns), 3):
        t = (truth.tactile_true_ns[j] - truth.start_ns) / 1e9
        pose = timeline.pose(t)
        overlap = (renderer.pad_masks(pose) & renderer.object_mask(pose)[None]).any(axis=(1, 2))
        expected = overlap & renderer.pressing(pose)
        np.testing.assert_array_equal(expected, truth.tactile_contact[j])
        volts = by_stamp[int(truth.tactile_true_ns[j] + truth.clock_offset_ns)]
        np.testing.assert_array_equal(volts > normalised_threshold, expected)
        contacts += expected.sum()
        hovers_over += (overlap & ~expected).sum()
    assert contacts > 20 and hovers_over > 10, (contacts, hovers_over)  # both kinds occur in the sample
    assert truth.pad_hovers > 0 and truth.pad_contacts > 0


def test_visible_world_touch_is_the_drawn_overlap():
    _, _, renderer, timeline = build_scene(7, "bottle_cap", SynthConfig(**SMALL, world="visible"))
    checked = 0
    for t in np.arange(0, SMALL["seconds"], 0.1):
        pose = timeline.pose(t)
        overlap = (renderer.pad_masks(pose) & renderer.object_mask(pose)[None]).any(axis=(1, 2))
        np.testing.assert_array_equal(renderer.touch(pose)[0], overlap)
        checked += overlap.sum()
    assert checked > 10


def _pad_pixels(renderer, pose) -> int:
    """Pixels of the pads' colour in a frame drawn with a colour no other part has, unlit and unblurred."""
    img, _ = renderer.frame(pose)
    return int(np.all(img == (255, 0, 255), axis=2).sum())


def test_occluded_pads_are_not_drawn():
    """In a back view the pads are not in the picture (the thumb's only when it faces the camera); in the
    visible world every pad is; and most pads that touch the object are hidden from the camera."""
    import dataclasses

    from vtdata.synth.glove import GloveWorld

    world = GloveWorld(exposure_ms=(0.0, 0.0), flicker=0.0)
    views = {"back": 0, "palm": 0}
    contacts = visible_contacts = 0
    for seed in range(3):
        _, _, renderer, timeline = build_scene(seed, None, SynthConfig(seconds=8, width=160, height=120, glove=world))
        _, _, plain, plain_timeline = build_scene(seed, None, SynthConfig(seconds=8, width=160, height=120, world="visible"))
        for r in (renderer, plain):
            r.style = dataclasses.replace(r.style, pad=(255, 0, 255), gain=np.full_like(r.style.gain, 255))
        for t in np.arange(0.2, 8, 0.4):
            pose = timeline.pose(t)
            drawn = renderer.pads_visible(pose)
            if not pose.palm_view and not pose.thumb_view:
                assert not drawn.any() and _pad_pixels(renderer, pose) == 0
                views["back"] += 1
            elif not pose.palm_view:
                assert not drawn[:12].any() and not drawn[15:].any()  # only the thumb's pads may show
            else:
                views["palm"] += 1
            assert (_pad_pixels(renderer, pose) > 0) == drawn.any()
            contact = renderer.touch(pose)[0]
            contacts += contact.sum()
            visible_contacts += (contact & drawn).sum()
            assert _pad_pixels(plain, plain_timeline.pose(t)) > 0  # the visible world draws its pads always
    assert views["back"] > 5 and views["palm"] > 0, views
    assert contacts > 30 and visible_contacts < 0.5 * contacts, (contacts, visible_contacts)


def test_contacts_reach_most_sensors_over_sessions():
    """Over a few sessions every finger's pads fire: a model can learn all 20 sensors."""
    seen = np.zeros(20, bool)
    for seed in range(6):
        _, _, renderer, timeline = build_scene(seed, None, SynthConfig(seconds=8, width=160, height=120, world="visible"))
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


VISIBLE_WORLD_DIGEST = "7c7e4aaf93ceb6aed4d84824dbaf836723967dbbf5f5abdb693022504378356c"
"""sha256 of ``vtdata synth``'s session (seed 5, faucet, 1 s, 96x72, MCAP) before the glove world existed
(commit 6d4741e). It changes only if the writer's or the JPEG encoder's bytes do (opencv, mcap upgrades)."""


def test_visible_world_reproduces_its_bytes(tmp_path):
    t = synth_session(tmp_path / "v", "mcap", seed=5, task="faucet",
                      cfg=SynthConfig(seconds=1.0, width=96, height=72, world="visible"))
    assert _digest(Path(t.path)) == VISIBLE_WORLD_DIGEST
    with pytest.raises(ValueError, match="unknown world 'dark'"):
        synth_session(tmp_path / "x", "mcap", seed=0, cfg=SynthConfig(seconds=1, world="dark"))


def test_same_seed_same_content(tmp_path):
    cfg = SynthConfig(seconds=1.0, width=96, height=72)
    a = synth_session(tmp_path / "a", "mcap", seed=3, cfg=cfg)
    b = synth_session(tmp_path / "b", "mcap", seed=3, cfg=cfg)
    c = synth_session(tmp_path / "c", "mcap", seed=4, cfg=cfg)
    assert _digest(Path(a.path)) == _digest(Path(b.path)) != _digest(Path(c.path))


def _cli(*args: str) -> subprocess.CompletedProcess:
    return cli.run("vtdata", *args)


def test_cli_writes_sessions_and_summary(tmp_path):
    res = _cli("synth", "--sessions", "2", "--seconds", "1", "--size", "96x72", "--out", str(tmp_path), "--format", "ros2-sqlite3",
               "--preview", str(tmp_path / "sheet.png"))
    assert res.returncode == 0, res.stderr
    assert "session_000" in res.stdout and "session_001" in res.stdout and "contact sheet ->" in res.stdout
    assert "glove world, 2 sessions at 10 frames/s" in res.stdout and "% of contacts show a pixel" in res.stdout
    sheet = cv2.imread(str(tmp_path / "sheet.png"))
    assert sheet.shape[1] == 8 * 96 and sheet.shape[0] > 2 * 72  # two sessions, eight frames each, pads below
    assert (tmp_path / "session_000" / "metadata.yaml").exists()
    bad = _cli("synth", "--size", "big", "--out", str(tmp_path))
    assert bad.returncode != 0 and "WIDTHxHEIGHT" in bad.stderr
    for opts, said in [(["--hover", "1.5"], "hover must be a probability"), (["--exposure-ms", "9"], "--exposure-ms: expected LO,HI")]:
        bad = _cli("synth", *opts, "--out", str(tmp_path / "bad"))
        assert bad.returncode != 0 and said in bad.stderr and not (tmp_path / "bad").exists(), bad.stderr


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


def test_damage_corrupt_chunk_fails_the_chunk_check(tmp_path):
    res = _cli("synth", "--seconds", "2", "--size", "320x240", "--out", str(tmp_path), "--damage", "corrupt-chunk")
    assert res.returncode == 0, res.stderr
    assert "corrupted" in res.stdout
    from mcap.stream_reader import CRCValidationError, StreamReader
    from zstandard import ZstdError

    # the chunk's check fails: its CRC, or before it the decompression of the overwritten zstd frame
    with open(tmp_path / "session_000_corrupt-chunk.mcap", "rb") as fh, pytest.raises((CRCValidationError, ZstdError)):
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


def test_the_store_records_each_sessions_world(tmp_path):
    import vtdata
    from vtdata.cli import main as vtdata_main

    for world in ("glove", "visible"):
        synth_session(tmp_path / "rec" / world, "mcap", seed=2, task="lever",
                      cfg=SynthConfig(seconds=0.5, width=96, height=72, world=world))
    assert vtdata_main(["ingest", str(tmp_path / "rec"), "--out", str(tmp_path / "store"), "--image-size", "32",
                        "--no-progress"]) == 0
    s = vtdata.open(tmp_path / "store").sessions
    assert sorted(s["world"]) == ["glove", "visible"]
    assert s.set_index("source_path")["world"][str(tmp_path / "rec" / "glove.mcap")] == "glove"
