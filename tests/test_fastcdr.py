"""The hand CDR decoders for tactile and joint states decode exactly as rosbags does, or stand aside."""

from __future__ import annotations

import numpy as np
import pytest

from vtdata import rosmsg
from vtdata.readers import open_source
from vtdata.readers.fastcdr import JointStateDecoder, decode_tactile, fast_decoder, same_message
from vtdata.synth import SynthConfig, synth_session

STORE = rosmsg.typestore(rosmsg.ROS2)
TACTILE, JOINTS = "vtdex_msgs/msg/Tactile", "sensor_msgs/msg/JointState"


def _cdr(msgtype: str, **fields) -> bytes:
    return rosmsg.serialize(STORE.types[msgtype](**fields), msgtype, rosmsg.ROS2)


@pytest.mark.parametrize("frame_id", ["", "g", "glove", "glove_left_123"])  # every alignment of what follows
@pytest.mark.parametrize("n", [0, 1, 20, 23])
def test_tactile_matches_rosbags(frame_id, n):
    rng = np.random.default_rng(n)
    raw = np.concatenate([rng.random(n).astype(np.float32), np.array([np.nan, np.inf][: min(n, 2)], np.float32)])
    data = _cdr(TACTILE, header=rosmsg.header(1_700_000_000_123_456_789, frame_id), raw=raw, layout="glove20")
    ref = STORE.deserialize_cdr(data, TACTILE)
    assert same_message(decode_tactile(data), ref)
    assert decode_tactile(memoryview(data)).raw.tolist() == pytest.approx(ref.raw.tolist(), nan_ok=True)


@pytest.mark.parametrize("frame_id", ["", "h", "hand", "hand_xyz"])
def test_joint_states_match_rosbags_and_names_are_reused_only_when_equal(frame_id):
    dec = JointStateDecoder()
    rng = np.random.default_rng(len(frame_id))
    for names in (["j0", "joint_1", "third"], ["j0", "joint_1", "third"], ["a", "bb", "ccc", "dddd"], [], ["x"]):
        k = len(names)
        msg = dict(header=rosmsg.header(5_000_000_007, frame_id), name=names, position=rng.random(k),
                   velocity=rng.random(k) if k % 2 else np.empty(0), effort=np.empty(0))
        data = _cdr(JOINTS, **msg)
        assert same_message(dec(data), STORE.deserialize_cdr(data, JOINTS)), names


def test_only_the_expected_schemas_get_a_hand_decoder():
    text, _ = rosmsg.msgdef(TACTILE, rosmsg.ROS2)
    assert fast_decoder(TACTILE, text) is decode_tactile
    assert fast_decoder(TACTILE, text.replace("float32[] raw", "float64[] raw")) is None
    assert fast_decoder(TACTILE, "std_msgs/Header header\nfloat32[] raw\nstring layout\nint32 extra") is None
    assert isinstance(fast_decoder(JOINTS, rosmsg.msgdef(JOINTS, rosmsg.ROS2)[0]), JointStateDecoder)
    assert fast_decoder("std_msgs/msg/String", "string data") is None


def test_recordings_read_the_same_with_and_without_the_hand_decoders(tmp_path, monkeypatch):
    path = synth_session(tmp_path / "s", "mcap", seed=4, task="lever", cfg=SynthConfig(seconds=1, width=64, height=48)).path
    roles = {"tactile": "/glove/tactile", "joints": "/glove/joint_states"}

    def read():
        return [(r.role, r.stamp_ns, r.payload) for r in open_source(path).read(roles)]

    calls = {"n": 0}
    real = fast_decoder

    def counting(name, text):
        fn = real(name, text)

        def wrapped(data):
            calls["n"] += 1
            return fn(data)
        return None if fn is None else wrapped

    monkeypatch.setattr("vtdata.readers.mcap_reader.fast_decoder", counting)
    fast = read()
    assert calls["n"] >= len(fast)  # every message went through a hand decoder (the first also through rosbags)
    monkeypatch.setattr("vtdata.readers.mcap_reader.fast_decoder", lambda name, text: None)
    slow = read()
    assert len(fast) == len(slow) > 100
    for (ra, sa, pa), (rb, sb, pb) in zip(fast, slow):
        assert (ra, sa) == (rb, sb)
        if ra == "tactile":
            np.testing.assert_array_equal(pa.values, pb.values)
        else:
            assert pa.names == pb.names
            np.testing.assert_array_equal(pa.position, pb.position)
