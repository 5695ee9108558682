"""vtpolicy demos: a scripted episode written as a glove-like MCAP recording, then ingested."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

from collections import Counter  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from vtdata.layout import load_layout  # noqa: E402
from vtpolicy.cli import main  # noqa: E402
from vtpolicy.demos import record_episode  # noqa: E402


def test_episode_is_a_glove_like_recording(tmp_path):
    s = record_episode("lever", tmp_path / "ep", seed=1, size=64, episode_steps=30)
    assert s.steps == 30 and s.frames == 16  # initial frame + one every other 60 Hz step
    with open(s.path, "rb") as fh:
        reader = make_reader(fh)
        msgs = list(reader.iter_messages())
    topics = Counter(ch.topic for _, ch, _ in msgs)
    assert topics["/glove/tactile"] == s.tactile_samples in (100, 101)  # 0.5 s at 200 Hz (both ends)
    assert topics["/camera/color/image_raw/compressed"] == 16
    assert topics["/camera/segmentation/compressed"] == 16
    assert topics["/glove/joint_states"] == 31
    info = next(m for _, ch, m in msgs if "session" in ch.topic)
    assert b'"kind": "sim"' in info.data and b'"layout": "glove20"' in info.data
    stamps = [m.log_time for _, ch, m in msgs if ch.topic == "/glove/tactile"]
    assert np.all(np.diff(stamps) == 5_000_000)  # 200 Hz, int64 ns
    # The last segmentation mask (PNG payload at the end of the CDR message) holds hand and object labels.
    seg = [m.data for _, ch, m in msgs if ch.topic == "/camera/segmentation/compressed"][-1]
    png = seg[seg.index(b"\x89PNG"):]
    labels = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert labels.shape == (64, 64) and {1, 2} <= set(np.unique(labels).tolist())
    # Tactile raw values are glove volts: at rest (no force) the calibration offset c.
    assert load_layout().calibration.c > 0


def test_cli_demos_then_ingest(tmp_path, capsys):
    assert main(["demos", "--task", "bottle_cap", "--episodes", "1", "--out", str(tmp_path / "rec"),
                 "--format", "mcap", "--size", "64", "--steps", "12"]) == 0
    assert "success=" in capsys.readouterr().out
    summary = json.loads((tmp_path / "rec" / "bottle_cap_summary.json").read_text())
    assert summary[0]["object"] == "cap_r22" and summary[0]["steps"] == 12
    from vtdata.cli import build_parser
    from vtdata.cli import main as vtdata_main

    commands = {c for a in build_parser()._subparsers._group_actions for c in a.choices}
    if "ingest" not in commands:
        pytest.skip("vtdata ingest is not wired into the vtdata CLI yet")
    rc = vtdata_main(["ingest", str(tmp_path / "rec"), "--out", str(tmp_path / "store"), "--image-size", "64",
                      "--no-progress"])
    assert rc == 0
    import vtdata

    assert vtdata.open(tmp_path / "store").sessions["world"].tolist() == ["sim"]  # the store says where it came from


@pytest.mark.parametrize("task", ["bottle_cap", "faucet", "lever", "tabletop_reorient", "inhand_reorient"])
def test_scripted_hand_succeeds_on_every_task(task):
    """A stuck part (the faucet handle once overlapped its pipe and was locked by contact) shows up here."""
    from vtpolicy.envs import make
    from vtpolicy.scripted import ScriptedHand

    env = make(task, image_size=0)
    obs, info = env.reset(seed=0)
    hand = ScriptedHand(env)
    for _ in range(env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else 1000):
        obs, _, terminated, truncated, info = env.step(hand(obs))
        if info["is_success"] or terminated or truncated:
            break
    assert info["is_success"], f"{task}: progress {info['progress']:.3f} of {env.success_threshold}"


def test_ingest_binarises_a_demo_at_the_envs_threshold(tmp_path):
    """The store's binary tactile of a sim demo is the env's ``force > env.tactile_threshold``, frame by frame.

    The demo writes force as glove volts and its threshold in the session info; ingest (``hold``
    alignment: each frame takes the latest 200 Hz sample) binarises at that force, not at the glove's
    default normalised-volts threshold (about 0.26 N). Recomputed here from a second run of the env."""
    import vtdata
    from vtdata.cli import build_parser
    from vtdata.cli import main as vtdata_main
    from vtdata.ingest.options import Binarizer, IngestOptions
    from vtpolicy.demos import TACTILE_HZ
    from vtpolicy.envs import make
    from vtpolicy.scripted import ScriptedHand

    commands = {c for a in build_parser()._subparsers._group_actions for c in a.choices}
    if "ingest" not in commands:
        pytest.skip("vtdata ingest is not wired into the vtdata CLI yet")
    steps, thr = 40, 0.03  # in-hand: the object rests on the palm, many light contacts (below 0.26 N)
    record_episode("inhand_reorient", tmp_path / "rec" / "ep", seed=0, size=32, episode_steps=steps, tactile_threshold=thr)
    assert vtdata_main(["ingest", str(tmp_path / "rec"), "--out", str(tmp_path / "store"), "--image-size", "32",
                        "--tactile-align", "hold", "--no-progress"]) == 0
    frames = vtdata.open(tmp_path / "store").frames(columns=["timestamp_ns", "tactile_raw", "tactile"], pandas=True)
    stored = np.stack(frames.tactile.to_numpy())
    raw = np.stack(frames.tactile_raw.to_numpy()).astype(np.float32)

    env = make("inhand_reorient", image_size=0, record_substeps=True, tactile_threshold=thr, episode_steps=steps)
    obs, _ = env.reset(seed=0)
    hand, forces = ScriptedHand(env), []
    for _ in range(steps):
        obs, *_ = env.step(hand(obs))
        forces.append(env.last_substep_forces.copy())
    forces = np.stack(forces)  # (step, substep, 20) newtons
    step_ns = int(round(env.control_dt * 1e9))
    ticks = np.arange(0, steps * step_ns, 10**9 // TACTILE_HZ)  # the demo's 200 Hz sample times
    t = frames.timestamp_ns.to_numpy() - frames.timestamp_ns.to_numpy()[0]
    tick = ticks[np.searchsorted(ticks, t, side="right") - 1]  # hold: the latest sample at or before the frame
    step, within = tick // step_ns, tick % step_ns  # sample and hold of the substep at or before the tick
    sub = np.minimum((within // (step_ns / env.substeps)).astype(int), env.substeps - 1)
    force = forces[step, sub]
    np.testing.assert_array_equal(raw, env.layout.calibration.volts(force).astype(np.float32))
    np.testing.assert_array_equal(stored, (force > env.tactile_threshold).astype(np.uint8))
    assert env.tactile_threshold == thr and stored.any()  # contact happened: the comparison is not vacuous
    default = Binarizer(env.layout, IngestOptions())(raw)  # what ingest did before: about 0.26 N
    assert not np.array_equal(default, stored)


def test_binarizer_follows_a_sessions_threshold_unless_told_otherwise():
    from vtdata.ingest.options import Binarizer, IngestOptions

    layout = load_layout()
    force = np.array([0.0, 0.005, 0.0101, 0.2, 1.0] + [0.0] * 15, np.float32)
    volts = layout.calibration.volts(force).astype(np.float32)
    b = Binarizer(layout, IngestOptions())
    for thr in (0.0, 0.01, 0.1):
        np.testing.assert_array_equal(b.for_session({"tactile_threshold_n": thr})(volts), force > thr)
    assert b.for_session({"kind": "glove"}) is b  # glove sessions keep the normalised default
    told = Binarizer(layout, IngestOptions(threshold=(0.2,)))
    assert told.for_session({"tactile_threshold_n": 0.01}) is told  # --threshold wins
    with pytest.raises(ValueError, match="tactile_threshold_n"):
        b.for_session({"tactile_threshold_n": -1})


def test_a_demo_ingested_has_the_commanded_action_per_frame(tmp_path):
    """The scripted hand's 20 actions go into the recording (one JointState per control step on the actions
    topic) and ingest stores, per frame, the command in force at the frame's time: the latest one at or
    before it (the step's action, chosen from that frame's observation; the last frame holds the last
    step's). A glove recording in the same run keeps ``action`` null."""
    import vtdata
    from vtdata.ingest.options import IngestOptions
    from vtdata.ingest.run import ingest
    from vtdata.synth import SynthConfig, synth_session
    from vtpolicy.envs import make
    from vtpolicy.scripted import ScriptedHand

    steps = 12
    env = make("lever", image_size=0)
    hand, commanded = ScriptedHand(env), []  # open loop: the same actions as in the recording's env

    def policy(obs):
        commanded.append(hand(obs))
        return commanded[-1]

    s = record_episode("lever", tmp_path / "rec" / "ep", seed=2, size=32, episode_steps=steps, policy=policy)
    synth_session(tmp_path / "rec" / "glove", "mcap", seed=4, cfg=SynthConfig(seconds=1, width=96, height=72))
    report = ingest([tmp_path / "rec"], tmp_path / "store", IngestOptions(image_size=32), progress=False)
    assert report.count("ingested") == 2, [o.message for o in report.outcomes]
    ds = vtdata.open(tmp_path / "store")
    topics = {sid: json.loads(t) for sid, t in ds.sessions.topics.items()}
    (demo,) = [sid for sid, t in topics.items() if "actions" in t]
    assert topics[demo]["actions"] == "/hand/action"
    frames = ds.frames(columns=["session_id", "timestamp_ns", "action"], pandas=True)
    mine = frames[frames.session_id == demo]
    assert len(mine) == s.frames and mine.action.notna().all()
    step_ns = int(round(env.control_dt * 1e9))  # the demo's step times
    t = mine.timestamp_ns.to_numpy() - mine.timestamp_ns.to_numpy()[0]
    k = np.searchsorted(np.arange(steps) * step_ns, t, side="right") - 1  # the latest command at or before
    stored = np.stack(mine.action.to_numpy())
    expected = np.stack(commanded).astype(np.float32)[k]
    assert stored.shape == (s.frames, 20) and stored.dtype == np.float32
    np.testing.assert_array_equal(stored, expected)
    assert frames[frames.session_id != demo].action.isna().all()  # the glove session has no actions


def test_corpus_episodes_vary_and_do_not_depend_on_the_worker_count(tmp_path):
    """--randomize --perturb: the episodes of one call differ in look and in touch; recorded in two processes
    they are the same bytes as in one."""
    import hashlib

    from vtpolicy.demos import record

    kw = dict(fmt="mcap", seed=3, size=32, episode_steps=12, randomize=True, perturb=0.2)
    one = record("lever", 2, tmp_path / "one", workers=1, **kw)
    two = record("lever", 2, tmp_path / "two", workers=2, **kw)
    from pathlib import Path

    digest = lambda p: hashlib.sha256(Path(p).read_bytes()).hexdigest()  # noqa: E731
    assert [digest(s.path) for s in one] == [digest(s.path.replace("/two/", "/one/")) for s in two]
    plain = record("lever", 1, tmp_path / "plain", fmt="mcap", seed=3, size=32, episode_steps=12)
    assert digest(plain[0].path) != digest(one[0].path)
    with open(one[0].path, "rb") as fh:
        info = next(m for _, ch, m in make_reader(fh).iter_messages() if "session" in ch.topic)
    assert b'"world": "sim"' in info.data and b'"randomized": true' in info.data and b'"perturb": 0.2' in info.data
