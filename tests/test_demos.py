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
    assert (tmp_path / "store" / "manifest.json").exists()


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
