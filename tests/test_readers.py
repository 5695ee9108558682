"""vtdata.readers: the four synth formats, other encodings, the external samples, vtdata probe (damage: test_readers_damage.py)."""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.writer import Writer

from benchmarks._hostile import rechunk
from tests.conftest import SAMPLES
from vtdata import rosmsg
from vtdata.cli import main as cli_main
from vtdata.profiles import detect
from vtdata.readers import CameraInfo, Image, Joints, SourceError, Tactile, find_sources, open_source
from vtdata.readers.stamps import cdr_stamp, first_field_is_header, ros1_stamp
from vtdata.recording import FORMATS
from vtdata.synth import SynthConfig, damage, synth_session

CFG = SynthConfig(seconds=2, width=96, height=72)
SEED = 11


def synth_sessions(out: Path) -> dict:
    """The same seed in every format: {fmt: (SessionTruth, path)}."""
    result = {}
    for fmt in FORMATS:
        truth = synth_session(out / f"s_{fmt}", fmt, seed=SEED, task="bottle_cap", cfg=CFG)
        result[fmt] = (truth, Path(truth.path))
    return result


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    return synth_sessions(tmp_path_factory.mktemp("readers"))


def read_all(path: Path) -> tuple[object, dict[str, list]]:
    src = open_source(path)
    by_role: dict[str, list] = {}
    for rec in src.read(detect(src.topics)):
        by_role.setdefault(rec.role, []).append(rec)
    return src, by_role


# -- the four formats ---------------------------------------------------------------------------------


def test_four_formats_read_back_identically(sessions):
    tactile, counts = {}, {}
    for fmt, (truth, path) in sessions.items():
        src, recs = read_all(path)
        assert src.format == fmt
        assert not src.stats.repaired and not src.stats.truncated and not src.stats.warnings, src.stats
        assert src.stats.undecodable == src.stats.messages_lost == 0
        counts[fmt] = {role: len(v) for role, v in recs.items()}
        assert counts[fmt]["tactile"] == truth.tactile_written == 400
        assert counts[fmt]["camera"] == truth.frames_written
        assert counts[fmt]["joints"] == truth.joints_written
        assert sum(counts[fmt].values()) == sum(src.counts.values())
        assert abs(src.duration_ns() / 1e9 - 2.0) < 0.1
        tactile[fmt] = {r.stamp_ns: r.payload.values for r in recs["tactile"]}
        t0 = recs["tactile"][0].payload
        assert isinstance(t0, Tactile) and t0.values.dtype == np.float32 and t0.layout == "glove20"
        cam = recs["camera"][0].payload
        assert isinstance(cam, Image) and cam.format == "jpeg"
        assert cv2.imdecode(np.frombuffer(cam.data, np.uint8), cv2.IMREAD_COLOR).shape == (72, 96, 3)
        assert recs["segmentation"][0].payload.format == "png"
        j = recs["joints"][0].payload
        assert isinstance(j, Joints) and len(j.names) == 24 and j.position.dtype == np.float64
        info = recs["camera_info"][0].payload
        assert isinstance(info, CameraInfo) and (info.width, info.height) == (96, 72) and len(info.k) == 9
        assert json.loads(recs["session_info"][0].payload)["seed"] == SEED
        assert all(r.stamp_ns is not None for r in recs["tactile"])
        log = [r.log_ns for r in recs["tactile"]]
        assert log == sorted(log) or fmt == "mcap"  # MCAP keeps arrival order, which the synth reorders
    assert len({json.dumps(c, sort_keys=True) for c in counts.values()}) == 1, counts
    ref = tactile["mcap"]
    for fmt, values in tactile.items():
        assert values.keys() == ref.keys(), fmt
        for stamp, v in values.items():
            np.testing.assert_array_equal(v, ref[stamp])


def test_stamps_read_without_decoding_equal_the_decoded_ones(sessions):
    for fmt, (_, path) in sessions.items():
        src = open_source(path)
        roles = detect(src.topics)
        wanted = {r: roles[r] for r in ("camera", "tactile", "joints")}
        full = [(r.role, r.stamp_ns, r.log_ns) for r in src.read(wanted)]
        peeked = list(src.read(wanted, stamps_only=frozenset({"camera", "joints"})))
        assert [(r.role, r.stamp_ns, r.log_ns) for r in peeked] == full, fmt
        assert all(r.payload is None for r in peeked if r.role in ("camera", "joints"))
        assert all(r.payload is not None for r in peeked if r.role == "tactile")
        assert sum(r.role == "camera" for r in peeked) > 0 and src.stats.undecodable == 0


def test_stamp_peek_needs_a_leading_header():
    assert first_field_is_header("# comment\nstd_msgs/Header header\nstring format\nuint8[] data\n")
    assert first_field_is_header("Header header\nfloat32[] raw")
    assert not first_field_is_header("int32 X=1\nstring data") and not first_field_is_header("string data\nHeader header")
    assert cdr_stamp(b"\x00\x01\x00\x00" + struct.pack("<iI", 3, 7) + b"\x00" * 8) == 3_000_000_007
    assert cdr_stamp(b"\x00\x00\x00\x00" + struct.pack(">iI", 3, 7) + b"\x00" * 8) == 3_000_000_007
    assert ros1_stamp(struct.pack("<III", 9, 3, 7)) == 3_000_000_007
    with pytest.raises(ValueError, match="too short"):
        cdr_stamp(b"\x00\x01\x00\x00\x01")


def test_read_streams_only_asked_topics_and_rejects_unknown(sessions):
    src = open_source(sessions["ros2-sqlite3"][1])
    recs = list(src.read({"tactile": "/glove/tactile"}))
    assert {r.role for r in recs} == {"tactile"} and len(recs) == 400
    with pytest.raises(SourceError, match="/nope"):
        src.read({"camera": "/nope"})


def test_sha256_is_of_the_storage_files(sessions, tmp_path):
    a = open_source(sessions["mcap"][1]).sha256()
    assert a == open_source(sessions["mcap"][1]).sha256() and len(a) == 64
    bag = shutil.copytree(sessions["ros2-mcap"][1], tmp_path / "bag")
    digest = open_source(bag).sha256()
    (bag / "metadata.yaml").write_text((bag / "metadata.yaml").read_text() + "\n# edited\n")
    assert open_source(bag).sha256() == digest  # metadata.yaml is not data
    with open(next(bag.glob("*.mcap")), "r+b") as fh:
        fh.seek(100)
        byte = fh.read(1)[0]
        fh.seek(100)
        fh.write(bytes([byte ^ 0xFF]))
    assert open_source(bag).sha256() != digest


def test_find_sources(sessions, tmp_path):
    for fmt, (_, path) in sessions.items():
        dst = tmp_path / "tree" / fmt / path.name
        dst.parent.mkdir(parents=True)
        (shutil.copytree if path.is_dir() else shutil.copy)(path, dst)
    split = tmp_path / "tree" / "split"
    split.mkdir()
    shutil.copy(next((tmp_path / "tree" / "ros2-mcap").rglob("*.mcap")), split / "split_0.mcap")
    (tmp_path / "tree" / "notes.txt").write_text("not a recording")
    found = find_sources([tmp_path / "tree", tmp_path / "tree" / "mcap"])
    rel = [str(p.relative_to((tmp_path / "tree").resolve())) for p in found]
    assert rel == sorted(rel) == ["mcap/s_mcap.mcap", "ros1/s_ros1.bag", "ros2-mcap/s_ros2-mcap", "ros2-sqlite3/s_ros2-sqlite3", "split"]
    inner = next((tmp_path / "tree" / "ros2-mcap").rglob("*.mcap"))
    assert find_sources([inner]) == [inner.parent.resolve()]  # a storage file names its bag
    bare = open_source(split)  # no metadata.yaml: read from the storage, not a repair
    assert not bare.stats.repaired and bare.counts == open_source(sessions["ros2-mcap"][1]).counts
    assert any("no metadata.yaml" in w for w in bare.stats.warnings)
    with pytest.raises(SourceError, match="does not exist"):
        find_sources([tmp_path / "missing"])


# -- other encodings in MCAP --------------------------------------------------------------------------


def test_mcap_ros1_json_and_undecodable_channels(tmp_path):
    path = tmp_path / "mixed.mcap"
    store = rosmsg.typestore(rosmsg.ROS1)
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="test")
        text, _ = rosmsg.msgdef("sensor_msgs/msg/CompressedImage", rosmsg.ROS1)
        cam = w.register_channel("/cam/compressed", "ros1", w.register_schema("sensor_msgs/CompressedImage", "ros1msg", text.encode()))
        tac = w.register_channel("/glove/tactile", "json", w.register_schema("vtdex_msgs/Tactile", "jsonschema", b"{}"))
        text2, _ = rosmsg.msgdef("std_msgs/msg/String", rosmsg.ROS2)
        junk = w.register_channel("/junk", "cdr", w.register_schema("std_msgs/msg/String", "ros2msg", text2.encode()))
        for i in range(5):
            t = 1_000_000_000 + i * 5_000_000
            msg = store.types["sensor_msgs/msg/CompressedImage"](
                header=rosmsg.header(t, "cam", rosmsg.ROS1, i), format="jpeg", data=np.frombuffer(b"\xff\xd8abc", np.uint8))
            w.add_message(cam, t, rosmsg.serialize(msg, "sensor_msgs/msg/CompressedImage", rosmsg.ROS1), t)
            doc = {"header": {"stamp": {"sec": 1, "nanosec": i}, "frame_id": "g"}, "raw": [0.5 * i] * 20, "layout": "glove20"}
            w.add_message(tac, t, json.dumps(doc).encode(), t)
            w.add_message(junk, t, b"\x00\x01", t)
        w.finish()
    src = open_source(path)
    assert src.topics["/cam/compressed"] == "sensor_msgs/msg/CompressedImage"
    recs = list(src.read({"camera": "/cam/compressed", "tactile": "/glove/tactile", "session_info": "/junk"}))
    cams = [r for r in recs if r.role == "camera"]
    tacs = [r for r in recs if r.role == "tactile"]
    assert [r.stamp_ns for r in cams] == [1_000_000_000 + i * 5_000_000 for i in range(5)]
    assert cams[0].payload.format == "jpeg" and cams[0].payload.data == b"\xff\xd8abc"
    assert [r.stamp_ns for r in tacs] == [1_000_000_000 + i for i in range(5)]
    np.testing.assert_array_equal(tacs[3].payload.values, np.full(20, 1.5, np.float32))
    assert src.stats.undecodable == 5 and not [r for r in recs if r.role == "session_info"]
    peeked = [r.stamp_ns for r in src.read({"camera": "/cam/compressed"}, stamps_only=frozenset({"camera"}))]
    assert peeked == [r.stamp_ns for r in cams]  # ROS1 serialisation inside MCAP


# -- external samples ---------------------------------------------------------------------------------

SAMPLE_SOURCES = find_sources([SAMPLES]) if SAMPLES.is_dir() else []
REFUSED = {"rosbag2/rosbag2_tests/resources/mcap/wrong_rmw_test"}


@pytest.mark.parametrize("path", SAMPLE_SOURCES or [None], ids=lambda p: str(p.relative_to(SAMPLES.resolve())) if p else "absent")
def test_every_sample_opens_or_fails_cleanly(samples_dir, path):
    rel = str(path.relative_to(samples_dir.resolve()))
    try:
        src = open_source(path)
    except SourceError as exc:
        assert rel in REFUSED and str(path) in str(exc)
        return
    assert rel not in REFUSED
    scan = src.scan()
    assert {t: s.count for t, s in scan.items()} == src.counts
    assert set(src.topics) == set(src.counts) and all("/" in t for t in src.topics.values())
    assert src.format in FORMATS
    if not sum(src.counts.values()):
        assert any("no messages" in w for w in src.stats.warnings)


def test_samples_metadata_traps(samples_dir):
    r = samples_dir / "rosbag2" / "rosbag2_py" / "test" / "resources"
    for storage in ("mcap", "sqlite3"):
        talker = open_source(r / storage / "talker")
        assert talker.stats.repaired and talker.counts == {"/rosout": 10, "/parameter_events": 0, "/topic": 10}
        texts = [rec.payload for rec in talker.read({"session_info": "/topic"})]
        assert len(texts) == 10 and texts[0].startswith("Hello")
        convert = open_source(r / storage / "convert_a")
        assert convert.stats.repaired and sum(convert.counts.values()) == 150
        split = open_source(r / storage / "reindex_test_bags" / "multiple_files")
        assert split.counts == {"/chatter": 3177} and len(split.files()) == 3  # no metadata.yaml: not a repair
        assert not split.stats.repaired and any("no metadata.yaml" in w for w in split.stats.warnings)
        log = [rec.log_ns for rec in split.read({"session_info": "/chatter"})]
        assert len(log) == 3177 and log == sorted(log)
    t = samples_dir / "rosbag2" / "rosbag2_tests" / "resources"
    with pytest.raises(SourceError, match="wrong_format"):
        open_source(t / "mcap" / "wrong_rmw_test")
    wrong = open_source(t / "sqlite3" / "wrong_rmw_test")  # storage says cdr: it wins, metadata is flagged
    assert wrong.stats.repaired and any("wrong_format" in w for w in wrong.stats.warnings) and sum(wrong.counts.values()) == 7
    empty = open_source(samples_dir / "rosbag2" / "ros2bag" / "test" / "resources" / "empty_bag")
    assert sum(empty.counts.values()) == 0 and set(empty.topics) == {"/rosout", "/parameter_events"}
    assert list(empty.read({"x": "/rosout"})) == []
    zbag = open_source(samples_dir / "rosbag2_older" / "compressed_bag")
    assert zbag.format == "ros2-sqlite3" and zbag.topics["/rosout"] == "rcl_interfaces/msg/Log"
    zbag.close()


def test_samples_ros1_bags(samples_dir):
    bag = open_source(samples_dir / "rosbag2_older" / "test_bag.bag")
    assert bag.format == "ros1"
    assert bag.counts == {"rosout": 5, "string_topic": 3, "int_topic": 3}
    assert bag.topics == {"rosout": "rosgraph_msgs/msg/Log", "string_topic": "std_msgs/msg/String", "int_topic": "std_msgs/msg/Int32"}
    assert [r.payload for r in bag.read({"session_info": "string_topic"})][0]
    v2 = open_source(samples_dir / "rosbag2_older" / "rosbag_v2_test.bag")
    assert v2.counts == {"string_test_topic": 3, "int_test_topic": 2}


def test_undecodable_service_events_are_counted(samples_dir):
    src = open_source(samples_dir / "rosbag2" / "rosbag2_cpp" / "test" / "rosbag2_cpp" / "bags" / "only_services.mcap")
    assert list(src.read({"x": "/add_two_ints/_service_event"})) == []
    assert src.stats.undecodable == 12 and src.stats.warnings


# -- vtdata probe -------------------------------------------------------------------------------------


def test_probe_cli(sessions, tmp_path, capsys):
    assert cli_main(["probe", str(sessions["ros1"][1])]) == 0
    out = capsys.readouterr().out
    assert "format ros1" in out and "vtdex_msgs/msg/Tactile" in out and "tactile       -> /glove/tactile" in out
    tactile_row = next(line for line in out.splitlines() if line.strip().startswith("/glove/tactile"))
    count, rate = tactile_row.split()[-2:]
    assert count == "400" and abs(float(rate) - 200) < 2
    text = tmp_path / "x.mcap"
    text.write_text("nope")
    assert cli_main(["probe", str(text)]) == 1
    assert str(text) in capsys.readouterr().err
    assert cli_main(["probe", "--json", str(sessions["mcap"][1])]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["roles"]["camera"] == "/camera/color/image_raw/compressed"
    assert report["messages"] == sum(open_source(sessions["mcap"][1]).counts.values())


def test_probe_reports_profile_mismatch_and_damage(sessions, tmp_path, capsys):
    path = rechunk(sessions["mcap"][1], tmp_path / "t.mcap")
    damage.truncate(path)
    assert cli_main(["probe", str(path)]) == 0
    out = capsys.readouterr().out
    assert "truncated" in out
    if SAMPLES.is_dir():
        assert cli_main(["probe", str(SAMPLES / "rosbag2_older" / "test_bag.bag")]) == 0
        out = capsys.readouterr().out
        assert "no match" in out and "required role" in out and "string_topic" in out
