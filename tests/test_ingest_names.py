"""Topic names as ROS allows them, and ``vtdata profile init`` failing cleanly.

A ROS1 bag (written by rosbags' ROS1 writer) whose topics are relative names (``raspicam_node/...``, no
leading '/') gets a draft profile naming them as they are, ingests with it, and is probed. A profile's
``/a/b`` is never taken for a recording's ``a/b`` (ROS1 resolves relative names against a namespace), but
the warning or refusal says that the other spelling is there. When ``profile init`` cannot draft, stdout
stays empty, so ``profile init REC > FILE`` leaves FILE empty, and ``ingest --profile FILE`` says so.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import vtdata
from tests.cli import run
from vtdata import rosmsg
from vtdata.profiles import ProfileMismatch, check_profile, detect, load_profile
from vtdata.recording import open_recording

CAM = "raspicam_node/camera/image/compressed"
TAC = "glove/tactile"
FRAMES = 12


def _relative_bag(path: Path) -> Path:
    """A ROS1 bag: JPEG frames on ``CAM`` at 30 Hz and 20-value Float32MultiArray touch on ``TAC`` at 100 Hz."""
    from rosbags.rosbag1 import Writer

    store = rosmsg.typestore(rosmsg.ROS1)
    types = store.types
    rng = np.random.default_rng(7)
    t0 = 1_700_000_000_000_000_000
    with Writer(path) as w:
        cam = w.add_connection(CAM, "sensor_msgs/msg/CompressedImage", typestore=store)
        tac = w.add_connection(TAC, "std_msgs/msg/Float32MultiArray", typestore=store)
        msgs = []
        for k in range(FRAMES):
            t = t0 + k * 33_000_000
            jpeg = cv2.imencode(".jpg", cv2.GaussianBlur(rng.integers(0, 255, (48, 64, 3), np.uint8), (5, 5), 2))[1]
            m = types["sensor_msgs/msg/CompressedImage"](header=rosmsg.header(t, "cam", rosmsg.ROS1, k), format="jpeg",
                                                         data=jpeg.reshape(-1))
            msgs.append((t, cam, rosmsg.serialize(m, "sensor_msgs/msg/CompressedImage", rosmsg.ROS1)))
        layout = types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        for k in range(FRAMES * 4):
            t = t0 - 20_000_000 + k * 10_000_000
            m = types["std_msgs/msg/Float32MultiArray"](layout=layout, data=np.full(20, k, np.float32))
            msgs.append((t, tac, rosmsg.serialize(m, "std_msgs/msg/Float32MultiArray", rosmsg.ROS1)))
        for t, conn, data in sorted(msgs, key=lambda m: m[0]):
            w.write(conn, t, data)
    return path


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return _relative_bag(tmp_path_factory.mktemp("names") / "raspi.bag")


@pytest.fixture(scope="module")
def draft(bag) -> dict:
    r = run("vtdata", "profile", "init", bag, "--name", "raspi")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _profile_file(path: Path, doc: dict) -> Path:
    path.write_text(json.dumps(doc))
    load_profile.cache_clear()  # a file of the same name from another test
    return path


def test_profile_init_drafts_relative_topics_that_ingest_stores(bag, draft, tmp_path):
    assert draft["roles"]["camera"]["topic"] == CAM and draft["roles"]["tactile"]["topic"] == TAC
    assert draft["layout"] == "glove20"
    prof = _profile_file(tmp_path / "draft.json", draft)
    r = run("vtdata", "ingest", bag, "--out", tmp_path / "store", "--profile", prof, "--image-size", "32", "--no-progress")
    assert r.returncode == 0 and "1 ingested" in r.stdout, r.stdout + r.stderr
    assert "namespace" not in r.stderr  # the profile spells the topics as the recording does: nothing to say
    ds = vtdata.open(tmp_path / "store")
    (sid,) = ds.sessions.session_id.tolist()
    assert json.loads(ds.sessions.topics.iloc[0]) == {"camera": CAM, "tactile": TAC}
    assert ds.sessions.n_frames.iloc[0] == FRAMES and ds.sessions.n_tactile.iloc[0] == FRAMES * 4
    assert ds.image(sid, 0).shape == (32, 32, 3)


def test_probe_lists_relative_topics_and_matches_a_profile_naming_them(bag, draft, tmp_path):
    r = run("vtdata", "probe", bag)
    assert r.returncode == 0 and CAM in r.stdout and TAC in r.stdout, r.stdout + r.stderr
    prof = _profile_file(tmp_path / "draft.json", draft)
    (report,) = map(json.loads, run("vtdata", "probe", bag, "--profile", prof, "--json", check=True).stdout.splitlines())
    assert report["roles"] == {"camera": CAM, "tactile": TAC} and report["profile_warnings"] == []


def test_a_leading_slash_is_not_equated_with_a_relative_name_but_named(bag, draft, tmp_path):
    doc = json.loads(json.dumps(draft))
    doc["roles"]["camera"]["topic"] = "/" + CAM
    prof = _profile_file(tmp_path / "slash.json", doc)
    # the one camera topic is still taken by its type, and the warning says the names differ by the '/'
    r = run("vtdata", "probe", bag, "--profile", prof, check=True)
    (line,) = [w for w in r.stdout.splitlines() if "namespace" in w]
    assert line.strip().startswith("warning: role camera: took") and repr("/" + CAM) in line and repr(CAM) in line
    r = run("vtdata", "ingest", bag, "--out", tmp_path / "store", "--profile", prof, "--image-size", "32", "--no-progress")
    assert r.returncode == 0 and "1 ingested" in r.stdout, r.stderr
    assert any(repr("/" + CAM) in w and "namespace" in w for w in r.stderr.splitlines())
    # where the type does not decide (two cameras), the refusal says the other spelling is there
    with pytest.raises(ProfileMismatch, match=r"ambiguous.*'raspicam_node/camera/image/compressed' is \(a relative"):
        detect({CAM: "sensor_msgs/msg/CompressedImage", "usb_cam/image/compressed": "sensor_msgs/msg/CompressedImage",
                TAC: "std_msgs/msg/Float32MultiArray"}, load_profile(str(prof)), source="two.bag")
    # and the other way round: a relative name in the profile, an absolute one in the recording
    doc["roles"]["camera"].update(topic="cam/image", hints="^nothing$", hinted_only=True)
    with pytest.raises(ProfileMismatch, match=r"no topic for required role\(s\) camera.*Note: .*'/cam/image' is"):
        detect({"/cam/image": "sensor_msgs/msg/CompressedImage", TAC: "std_msgs/msg/Float32MultiArray"},
               load_profile(str(_profile_file(tmp_path / "rel.json", doc))), source="abs.bag")


@pytest.mark.parametrize("topic", ["a/b", "/a/b", CAM, "/cam-1.front/image_raw"])
def test_relative_and_absolute_topic_names_are_legal(topic):
    doc = {"name": "p", "roles": {"camera": {"topic": topic, "types": ["sensor_msgs/msg/CompressedImage"]}}}
    check_profile(doc, "p.json")


@pytest.mark.parametrize("topic", ["/camera//image", "/my camera/image", "", "/", "/camera/", "cam\timage",
                                   "/camera/image\n", "/cam\x07era"])
def test_a_profile_topic_that_is_no_name_is_refused_in_one_line(bag, draft, tmp_path, topic):
    doc = json.loads(json.dumps(draft))
    doc["roles"]["camera"]["topic"] = topic
    prof = _profile_file(tmp_path / "bad.json", doc)
    r = run("vtdata", "ingest", bag, "--out", tmp_path / "store", "--profile", prof, "--no-progress")
    assert r.returncode == 2 and r.stdout == "" and not (tmp_path / "store").exists()
    (line,) = r.stderr.strip().splitlines()
    assert f"--profile: {prof}: roles/camera/topic: {topic!r} is not a topic name: names separated by single '/'" in line
    assert "single '/'" in line and "whitespace" in line
    r = run("vtdata", "probe", bag, "--profile", prof)
    assert r.returncode == 1 and r.stdout == "" and len(r.stderr.strip().splitlines()) == 1
    assert "roles/camera/topic" in r.stderr


def test_profile_init_that_cannot_draft_prints_nothing_and_ingest_says_the_file_is_empty(bag, tmp_path):
    nocam = tmp_path / "chatter.mcap"  # no camera, no touch: only a message type no role takes
    with open_recording(nocam, "mcap") as rec:
        for k in range(3):
            rec.message("/chatter", "std_msgs/msg/String", rec.types["std_msgs/msg/String"](data=f"hi {k}"), k * 10**8)
    spaced = tmp_path / "spaced.mcap"  # a camera whose channel name no profile can hold
    with open_recording(spaced, "mcap") as rec:
        rec.raw_image(0, bytes(12), 2, 2, "rgb8", topic="/front cam/image_raw")
    cases = {nocam: (1, "no camera topic"), spaced: (1, "is not a topic name"),
             tmp_path / "missing.bag": (2, "does not exist"), tmp_path / "empty_dir": (2, "no recordings")}
    (tmp_path / "empty_dir").mkdir()
    for rec_path, (code, why) in cases.items():
        r = run("vtdata", "profile", "init", rec_path)
        assert (r.returncode, r.stdout) == (code, ""), (rec_path, r.stdout, r.stderr)
        (line,) = r.stderr.strip().splitlines()
        assert line.startswith("vtdata profile init: ") and why in line, line
    # `vtdata profile init REC > draft.json` left draft.json as it wrote it: empty
    r = run("vtdata", "profile", "init", nocam)
    for name, text in (("draft.json", r.stdout), ("blank.json", " \n\t\n")):
        prof = _profile_file(tmp_path / name, {})
        prof.write_text(text)
        r = run("vtdata", "ingest", bag, "--out", tmp_path / "store", "--profile", prof, "--no-progress")
        assert r.returncode == 2 and r.stdout == "" and not (tmp_path / "store").exists()
        (line,) = r.stderr.strip().splitlines()
        assert f"{prof}: the file is empty" in line and f"vtdata profile init RECORDING > {prof}" in line, line
        assert "not JSON" not in line
