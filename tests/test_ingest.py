"""vtdata ingest: recordings of every format into a store; alignment, idempotence, bad input, crashes."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from tests import cli
from vtdata.ingest.options import IngestOptions, OptionError
from vtdata.ingest.run import ingest
from vtdata.layout import load_layout
from vtdata.recording import open_recording
from vtdata.store.validate import validate_store
from vtdata.synth import SynthConfig, synth_session

LAYOUT = load_layout()
SMALL = SynthConfig(seconds=2.0, width=128, height=96)
OPTS = IngestOptions(image_size=64, shard_bytes=200_000)


def _table(store: Path, kind: str):
    import pyarrow as pa

    return pa.concat_tables([pq.read_table(p) for p in sorted((store / "tables" / kind).glob("*.parquet"))])


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _cli(*args: str) -> subprocess.CompletedProcess:
    return cli.run("vtdata", *args)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    truths = {}
    for i, fmt in enumerate(["mcap", "ros1", "ros2-sqlite3", "ros2-mcap"]):
        truths[fmt] = synth_session(out / f"s{i}_{fmt}", fmt, seed=20 + i, task="faucet", cfg=SMALL)
    return out, truths


@pytest.fixture(scope="module")
def store(recordings, tmp_path_factory):
    src, _ = recordings
    root = tmp_path_factory.mktemp("store") / "store"
    report = ingest([src], root, OPTS, progress=False)
    assert report.failed == 0, [o.message for o in report.outcomes]
    return root, report


def test_every_format_is_ingested_and_the_store_validates(store, recordings):
    root, report = store
    _, truths = recordings
    assert report.count("ingested") == 4
    assert validate_store(root) == []
    assert not list(root.rglob("*.tmp*"))  # staged streams and temporary parts are gone
    sessions = _table(root, "sessions").to_pylist()
    assert sorted(s["source_format"] for s in sessions) == ["mcap", "ros1", "ros2-mcap", "ros2-sqlite3"]
    by_format = {s["source_format"]: s for s in sessions}
    for fmt, truth in truths.items():
        s = by_format[fmt]
        assert s["n_frames"] + s["frames_dropped_sync"] + s["frames_dropped_decode"] == truth.frames_written
        assert s["n_tactile"] == truth.tactile_written and s["task"] == "faucet" and s["task_id"] == 1
        assert s["messages_reordered"] == truth.tactile_reordered
        assert abs(s["clock_offset_ns"] - truth.clock_offset_ns) < 15e6  # estimated up to the latency difference
        assert s["split"] in ("train", "val") and len(s["session_id"]) == 16
    frames = _table(root, "frames")
    assert frames.num_rows == sum(s["n_frames"] for s in sessions)
    import pyarrow.compute as pc

    one = frames.filter(pc.equal(frames["session_id"], sessions[0]["session_id"]))
    assert np.all(np.diff(one["timestamp_ns"].to_numpy()) > 0)
    streams = _table(root, "streams")
    assert streams.filter(pc.equal(streams["stream"], "tactile")).num_rows == sum(s["n_tactile"] for s in sessions)


def test_window_max_tactile_matches_the_ground_truth(store, recordings):
    """Binary tactile per frame = any contact in the truth since the previous frame (camera clock)."""
    root, _ = store
    _, truths = recordings
    truth = truths["mcap"]
    sessions = {s["source_format"]: s for s in _table(root, "sessions").to_pylist()}
    sid = sessions["mcap"]["session_id"]
    frames = _table(root, "frames").to_pandas()
    frames = frames[frames.session_id == sid]
    t_true = truth.tactile_true_ns
    checked = 0
    for prev, (_, row) in zip(frames.timestamp_ns.shift(1), frames.iterrows()):
        if np.isnan(prev):
            continue
        # skip frames whose window edge lies within the offset-estimation error of a sample
        window = (t_true > prev + 15e6) & (t_true <= row.timestamp_ns - 15e6)
        edge = (np.abs(t_true - prev) <= 15e6) | (np.abs(t_true - row.timestamp_ns) <= 15e6)
        certain = truth.tactile_contact[window].any(axis=0)
        maybe = certain | truth.tactile_contact[edge].any(axis=0)
        got = np.asarray(row.tactile, bool)
        assert np.all(got[certain]) and not np.any(got & ~maybe)
        checked += certain.sum()
    assert checked > 20


def test_samples_in_shards_match_the_tables(store):
    import webdataset as wds

    root, _ = store
    doc = json.loads((root / "manifest.json").read_text())
    frames = {r["key"]: r for r in _table(root, "frames").to_pylist()}
    shard = doc["shards"][0]
    n = 0
    for sample in wds.WebDataset(str(root / shard["name"]), shardshuffle=False):
        row = frames[sample["__key__"]]
        assert np.array_equal(np.load(__import__("io").BytesIO(sample["tactile.npy"])), np.array(row["tactile"], np.uint8))
        img = cv2.imdecode(np.frombuffer(sample["jpg"], np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (64, 64, 3)
        assert "mask.png" in sample and "proprio.npy" in sample
        n += 1
    assert n == shard["samples"]


def test_reingest_is_idempotent_and_fresh_ingest_is_deterministic(store, recordings, tmp_path):
    root, _ = store
    src, _ = recordings
    before = _digest(root)
    report = ingest([src], root, OPTS, progress=False)
    assert report.count("present") == 4 and report.count("ingested") == 0
    assert _digest(root) == before
    again = tmp_path / "again"
    ingest([src], again, OPTS, progress=False)
    assert _digest(again) == before


def test_two_workers_write_the_same_bytes(store, recordings, tmp_path):
    root, _ = store
    src, _ = recordings
    report = ingest([src], tmp_path / "w2", OPTS, workers=2, progress=False)
    assert report.count("ingested") == 4
    assert _digest(tmp_path / "w2") == _digest(root)


def test_window_max_keeps_a_contact_shorter_than_a_frame(tmp_path):
    """A 10 ms touch between two frames: window-max stores it on the next frame, hold loses it."""
    jpg = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))[1].tobytes()
    base = 1_700_000_000_000_000_000
    with open_recording(tmp_path / "pulse", "mcap") as rec:
        for k in range(30):
            rec.image(base + k * 33_333_333, jpg)
        for j in range(200):
            t = base + j * 5_000_000
            v = np.full(20, 0.04, np.float32)
            if 500_000_000 <= t - base < 510_000_000:  # frames at 466.7 and 500.0 ms... pulse at 500-510 ms
                v[7] = 1.5
            rec.tactile(t, v)
    pulse_frame = int(np.ceil(510e6 / 33_333_333))  # first frame after the pulse ends
    for mode, expect in [("window-max", True), ("hold", False)]:
        store = tmp_path / mode
        ingest([tmp_path / "pulse.mcap"], store, IngestOptions(image_size=32, tactile_align=mode, clock_offset_ms=0), progress=False)
        frames = _table(store, "frames").to_pylist()
        hits = [r["frame_index"] for r in frames if r["tactile"][7]]
        assert (hits == [pulse_frame]) if expect else (hits == [] or hits == [15])
        assert bool(hits and hits[0] == pulse_frame) == expect


def test_bad_inputs_fail_clearly_and_the_rest_goes_on(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    synth_session(src / "good", "mcap", seed=1, cfg=SMALL)
    synth_session(src / "notactile", "mcap", seed=2, cfg=SynthConfig(seconds=1, width=96, height=72, damage="missing-tactile"))
    (src / "empty.mcap").write_bytes(b"")
    (src / "notes.mcap").write_text("this is not a recording\n")
    res = _cli("ingest", str(src), "--out", str(tmp_path / "store"), "--image-size", "32", "--no-progress")
    assert res.returncode == 1
    assert "1 ingested" in res.stdout and "3 failed" in res.stdout
    err = res.stderr
    assert "notactile.mcap" in err and "tactile" in err and "/camera/color/image_raw/compressed" in err
    assert "empty.mcap" in err and "notes.mcap" in err
    assert "Traceback" not in err
    assert validate_store(tmp_path / "store") == []


@pytest.mark.parametrize("workers", [1, 2])
def test_a_session_with_no_decodable_frame_fails_and_the_others_are_stored(tmp_path, workers):
    src = tmp_path / "src"
    src.mkdir()
    good = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))[1].tobytes()
    t0 = 1_700_000_000_000_000_000
    for name, jpg in [("a", good), ("b", b"\xff\xd8 not a jpeg"), ("c", good)]:
        with open_recording(src / name, "mcap") as rec:
            for k in range(40):
                rec.image(t0 + k * 33_333_333, jpg)
            for j in range(300):
                rec.tactile(t0 + j * 5_000_000, np.full(20, 0.1 + ord(name) / 1000, np.float32))
    res = _cli("ingest", str(src), "--out", str(tmp_path / "store"), "--image-size", "32", "--no-progress",
               "--workers", str(workers))
    assert res.returncode == 1, res.stdout
    assert "2 ingested" in res.stdout and "1 failed" in res.stdout
    assert "b.mcap" in res.stderr and "none of the 40 planned frames" in res.stderr and "Traceback" not in res.stderr
    store = tmp_path / "store"
    assert validate_store(store) == []
    assert sorted(Path(s["source_path"]).name for s in _table(store, "sessions").to_pylist()) == ["a.mcap", "c.mcap"]
    assert not list(store.rglob("*.tmp*"))


def test_an_unexpected_error_keeps_the_sessions_already_written(recordings, tmp_path, monkeypatch):
    """A bug or an unforeseen exception in one session ends the run with that exception, but the complete
    sessions before it are published (as after Ctrl-C), and the next run continues."""
    import vtdata.ingest.run as run_module

    src, _ = recordings
    real, calls = run_module.planned_camera, []

    def fails_on_the_second(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("a decoder bug")
        return real(*args, **kw)

    monkeypatch.setattr(run_module, "planned_camera", fails_on_the_second)
    store, opts = tmp_path / "store", dataclasses.replace(OPTS, shard_bytes=10**9)  # the first session's shard stays open
    with pytest.raises(RuntimeError, match="decoder bug"):
        ingest([src], store, opts, progress=False)
    assert validate_store(store) == []
    assert len(json.loads((store / "manifest.json").read_text())["sessions"]) == 1
    monkeypatch.setattr(run_module, "planned_camera", real)
    report = ingest([src], store, opts, progress=False)
    assert report.count("present") == 1 and report.count("ingested") == 3 and validate_store(store) == []


@pytest.mark.parametrize("damage", ["wrong-length", "nan"])
def test_invalid_tactile_messages_are_dropped_and_counted(tmp_path, damage):
    truth = synth_session(tmp_path / "d", "mcap", seed=3, cfg=SynthConfig(seconds=2, width=96, height=72, damage=damage, damage_fraction=0.05))
    report = ingest([truth.path], tmp_path / "store", IngestOptions(image_size=32), progress=False)
    assert report.count("ingested") == 1
    s = _table(tmp_path / "store", "sessions").to_pylist()[0]
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(truth.path, "rb") as fh:
        raws = [np.asarray(m.raw) for _, c, _, m in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/glove/tactile"])]
    bad = sum(len(r) != 20 or not np.all(np.isfinite(r)) for r in raws)
    assert bad > 0 and s["messages_dropped"] == bad and s["n_tactile"] == len(raws) - bad
    assert any("tactile" in w and "/glove/tactile" in w for w in report.outcomes[0].warnings)
    frames = _table(tmp_path / "store", "frames")
    assert np.all(np.isfinite(np.stack(frames["tactile_raw"].to_numpy(zero_copy_only=False))))


def test_truncated_and_corrupt_recordings_are_recovered(tmp_path):
    res = _cli("synth", "--seconds", "3", "--size", "320x240", "--out", str(tmp_path / "src"), "--damage", "truncate")
    assert res.returncode == 0, res.stderr
    res = _cli("synth", "--seconds", "3", "--size", "320x240", "--seed", "5", "--out", str(tmp_path / "src"), "--damage", "corrupt-chunk")
    assert res.returncode == 0, res.stderr
    res = _cli("ingest", str(tmp_path / "src"), "--out", str(tmp_path / "store"), "--image-size", "32", "--no-progress")
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr and "2 ingested" in res.stdout
    sessions = {Path(s["source_path"]).name: s for s in _table(tmp_path / "store", "sessions").to_pylist()}
    cut = sessions["session_000_truncate.mcap"]
    assert cut["truncated"] and 0 < cut["n_frames"] < 90
    bad = sessions["session_000_corrupt-chunk.mcap"]
    assert bad["messages_lost"] > 0 and not bad["truncated"]
    assert validate_store(tmp_path / "store") == []


def _descendants(pid: int) -> set[int]:
    parent = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parent[int(stat.parent.name)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parent.items() if pp in frontier} - found
        found |= frontier
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.fixture(scope="module")
def six_sessions(tmp_path_factory) -> Path:
    src = tmp_path_factory.mktemp("six")
    for k in range(6):
        synth_session(src / f"s{k}", "mcap", seed=40 + k, cfg=SynthConfig(seconds=2, width=320, height=240))
    return src


@pytest.mark.parametrize("workers", [1, 2])
def test_kill_minus_9_leaves_a_valid_store_and_the_next_run_continues(six_sessions, tmp_path, workers):
    """... and leaves no process behind: the image workers (children of a fork server, not of the main
    process) end with the main process."""
    src = six_sessions
    store = tmp_path / "store"
    args = [sys.executable, "-m", "vtdata.cli", "ingest", str(src), "--out", str(store), "--image-size", "96",
            "--shard-mb", "0.05", "--no-progress", "--workers", str(workers)]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (store / "manifest.json").exists():
        time.sleep(0.05)
    helpers = _descendants(proc.pid)
    assert workers == 1 or len(helpers) >= 3, helpers  # the fork server and its two workers at least
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 15
    while any(_alive(p) for p in helpers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [p for p in helpers if _alive(p)]
    assert validate_store(store) == []
    first = len(json.loads((store / "manifest.json").read_text())["sessions"])
    assert 1 <= first < 6
    res = _cli(*args[3:])  # the next run: in this process
    assert res.returncode == 0, res.stderr
    assert f"{6 - first} ingested, {first} already present" in res.stdout
    assert validate_store(store) == []
    assert not list(store.rglob("*.tmp*"))  # the killed run's temporaries (staged streams, open shards) are gone


def test_validate_cli_exit_status(store, tmp_path):
    root, _ = store
    assert _cli("validate", str(root)).returncode == 0
    res = _cli("validate", str(tmp_path / "nothing"))
    assert res.returncode == 1 and "missing" in res.stderr


def test_real_sample_bags_without_camera_or_tactile_fail_clearly(samples_dir, tmp_path):
    """Every file in ../shared/samples lacks the glove roles: each fails with what was found, none crashes."""
    res = _cli("ingest", str(samples_dir), "--out", str(tmp_path / "store"), "--no-progress")
    assert res.returncode == 1
    assert "Traceback" not in res.stderr
    assert "0 ingested" in res.stdout
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) >= 10
    role_errors = [e for e in errors if "no topic for required role" in e]
    assert role_errors and all("Found:" in e for e in role_errors)
    assert any("/chatter" in e or "std_msgs/msg/String" in e for e in role_errors)


@pytest.fixture(scope="module")
def one_recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("one")
    return synth_session(out / "s", "mcap", seed=31, task="lever", cfg=SynthConfig(seconds=2, width=160, height=120))


def _frames_of(store: Path):
    return _table(store, "frames").to_pylist()


def test_thresholds_calibration_and_options(one_recording, tmp_path):
    """Binary tactile follows the threshold: global, per sensor, or in newtons through a calibration file."""
    path = one_recording.path
    base = tmp_path / "base"
    ingest([path], base, IngestOptions(image_size=32), progress=False)
    rows = _frames_of(base)
    raw = np.array([r["tactile_raw"] for r in rows], np.float32)
    np.testing.assert_array_equal(np.array([r["tactile"] for r in rows]), (raw / LAYOUT.full_scale_v > 0.2).astype(np.uint8))
    per = [0.2] * 10 + [5.0] * 10  # the second half can never fire
    ingest([path], tmp_path / "per", IngestOptions(image_size=32, threshold=tuple(per)), progress=False)
    tac = np.array([r["tactile"] for r in _frames_of(tmp_path / "per")])
    assert tac[:, 10:].sum() == 0 and tac[:, :10].sum() == np.array([r["tactile"] for r in rows])[:, :10].sum()
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"a": 0.7216, "b": 0.5025, "c": 0.0398}))
    ingest([path], tmp_path / "cal", IngestOptions(image_size=32, calibration=str(cal), threshold=(3.0,)), progress=False)
    newtons = LAYOUT.calibration.newtons(raw)
    np.testing.assert_array_equal(np.array([r["tactile"] for r in _frames_of(tmp_path / "cal")]), (newtons > 3.0).astype(np.uint8))
    session = _table(tmp_path / "cal", "sessions").to_pylist()[0]
    assert json.loads(session["calibration"])["a"] == [0.7216] * 20
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"a": 0.7, "b": 0.5}))
    with pytest.raises(OptionError, match=r"--calibration: calibration file .*bad\.json: missing field 'c'"):
        ingest([path], tmp_path / "badcal", IngestOptions(image_size=32, calibration=str(bad)), progress=False)
    assert not (tmp_path / "badcal").exists()  # refused before any work, once for the whole run


def test_keep_original_crop_and_given_clock_offset(one_recording, tmp_path):
    import webdataset as wds

    ingest([one_recording.path], tmp_path / "s", IngestOptions(image_size=40, crop="none", keep_original=True,
                                                                clock_offset_ms=one_recording.clock_offset_ns / 1e6), progress=False)
    session = _table(tmp_path / "s", "sessions").to_pylist()[0]
    assert session["clock_offset_ns"] == pytest.approx(one_recording.clock_offset_ns, abs=1)
    shard = json.loads((tmp_path / "s" / "manifest.json").read_text())["shards"][0]["name"]
    sample = next(iter(wds.WebDataset(str(tmp_path / "s" / shard), shardshuffle=False)))
    orig = cv2.imdecode(np.frombuffer(sample["orig.jpg"], np.uint8), cv2.IMREAD_COLOR)
    assert orig.shape == (120, 160, 3)  # the recording's own frame
    assert cv2.imdecode(np.frombuffer(sample["jpg"], np.uint8), cv2.IMREAD_COLOR).shape == (40, 40, 3)


def test_profile_file_maps_other_topic_names(tmp_path):
    """A recording with its own topic names: auto-detection by type, or a profile file naming them."""
    jpg = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))[1].tobytes()
    prof = json.loads((Path(__file__).parents[1] / "schemas" / "profiles" / "glove-ros2.json").read_text())
    prof["name"] = "lab-rig"
    prof["roles"]["camera"]["topic"] = "/rig/cam"
    prof["roles"]["tactile"]["topic"] = "/rig/touch"
    (tmp_path / "lab.json").write_text(json.dumps(prof))
    from vtdata.recording import RecordingWriter

    rec = RecordingWriter(tmp_path / "rig.mcap", "mcap", profile=str(tmp_path / "lab.json"))
    for k in range(10):
        rec.image(k * 33_333_333, jpg)
    for j in range(70):
        rec.tactile(j * 5_000_000, np.full(20, 0.04, np.float32))
    rec.close()
    for opts in (IngestOptions(image_size=32), IngestOptions(image_size=32, profile=str(tmp_path / "lab.json"))):
        store = tmp_path / f"st-{opts.profile is not None}"
        report = ingest([tmp_path / "rig.mcap"], store, opts, progress=False)
        assert report.count("ingested") == 1, report.outcomes[0].message
        topics = json.loads(_table(store, "sessions").to_pylist()[0]["topics"])
        assert topics["camera"] == "/rig/cam" and topics["tactile"] == "/rig/touch"


def test_the_actions_role_takes_only_a_topic_named_for_commands():
    """``actions`` shares JointState with ``joints``: a second joint-state topic of a glove recording is not a
    command stream; a topic named for commands is, and the joints never take it."""
    from vtdata.profiles import detect

    base = {"/camera/color/image_raw/compressed": "sensor_msgs/msg/CompressedImage", "/glove/tactile": "vtdex_msgs/msg/Tactile"}
    roles = detect({**base, "/glove/joint_states": "sensor_msgs/msg/JointState", "/hand/action": "sensor_msgs/msg/JointState"})
    assert roles["actions"] == "/hand/action" and roles["joints"] == "/glove/joint_states"
    roles = detect({**base, "/robot/joint_states": "sensor_msgs/msg/JointState", "/robot/joint_command": "sensor_msgs/msg/JointState"})
    assert roles["actions"] == "/robot/joint_command" and roles["joints"] == "/robot/joint_states"
    roles = detect({**base, "/glove/joint_states": "sensor_msgs/msg/JointState", "/robot/joint_states": "sensor_msgs/msg/JointState"})
    assert roles["joints"] == "/glove/joint_states" and "actions" not in roles
