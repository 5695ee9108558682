"""``vtdata export --format lerobot`` and ``vtdata import-lerobot``: the LeRobot v3 layout, LeRobot's own
reader on the export (in its own environment: tests/lerobot_env.py), and the round trip."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import vtdata
from tests.cli import run as run_cli
from tests.lerobot_env import lerobot_python
from tests.records import session_record
from vtdata.export import lerobot_format as fmt
from vtdata.images import decode_rgb
from vtdata.store.shard import Frame, npy_bytes
from vtdata.store.validate import validate_store

HERE = Path(__file__).parent


@pytest.fixture(scope="module")
def glove(tmp_path_factory):
    """Two synthetic glove sessions (200 Hz tactile, joints, masks), as ingest stores them."""
    base = tmp_path_factory.mktemp("glove")
    run_cli("vtdata", "synth", "--sessions", 2, "--seconds", 0.6, "--size", "64x48", "--seed", 3, "--out", base / "rec",
            check=True)
    run_cli("vtdata", "ingest", *sorted((base / "rec").glob("*.mcap")), "--out", base / "store", "--image-size", 32,
            "--no-progress", check=True)
    return base / "store"


@pytest.fixture(scope="module")
def dagger(tmp_path_factory):
    """A DAgger-like store written with vtdata.Writer: proprio, the expert's label, reward, done."""
    import cv2

    root = tmp_path_factory.mktemp("dagger") / "store"
    rng = np.random.default_rng(0)
    with vtdata.Writer(root, image_size=(32, 32)) as w:
        for k, sid in enumerate(("00000000000000a1", "00000000000000b2")):
            def frames(n=5):
                for i in range(n):
                    tac = (rng.random(20) > 0.6).astype(np.uint8)
                    row = {"timestamp_ns": i * 50_000_000, "task_id": 0, "tactile": tac.tolist(),
                           "tactile_raw": rng.random(20).astype(np.float32).tolist(),
                           "proprio": rng.random(24).astype(np.float32).tolist(),
                           "action": rng.random(20).astype(np.float32).tolist(),
                           "expert_action": rng.random(20).astype(np.float32).tolist(),
                           "reward": float(i), "is_last": i == n - 1,
                           "state": rng.random(14).astype(np.float32).tolist()}
                    img = cv2.imencode(".jpg", rng.integers(0, 255, (32, 32, 3), dtype=np.uint8))[1].tobytes()
                    yield Frame(row, {"jpg": img, "tactile.npy": npy_bytes(tac)})
            w.add_session(session_record(sid, kind="dagger", task="lever" if k else "faucet", world="sim"), frames())
    return root


def _store_frames(store) -> tuple:
    ds = vtdata.open(store)
    order = list(ds.sessions.session_id)  # export order: the manifest's
    f = ds.frames(pandas=True)
    f["_order"] = f.session_id.map(order.index)
    f = f.sort_values(["_order", "frame_index"])
    return ds, f


def test_export_writes_the_v3_layout(glove, tmp_path):
    out = tmp_path / "lr"
    r = run_cli("vtdata", "export", glove, "--format", "lerobot", "--out", out, check=True)
    assert "2 episode(s)" in r.stdout and "action (action)" in r.stdout.split("left out (not in every frame):")[1]
    info = json.loads((out / fmt.INFO).read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 2 and info["splits"] == {"train": "0:2"}
    ds, frames = _store_frames(glove)
    fps = info["fps"]
    assert info["total_frames"] == len(frames) and 28 <= fps <= 31  # the median frame rate of ~30 Hz jittered frames
    feats = info["features"]
    assert feats["observation.image"] == {"dtype": "image", "shape": [32, 32, 3], "names": ["height", "width", "channels"]}
    assert feats["observation.tactile"]["names"] == ds.layout.names and feats["observation.state"]["shape"] == [24]
    k = feats["observation.tactile_window"]["shape"][0]
    assert feats["observation.tactile_window"]["shape"] == [k, 20] and 6 <= k <= 12  # 200 Hz over ~30 fps frames
    data = pq.read_table(out / fmt.DATA_PATH.format(chunk_index=0, file_index=0)).to_pandas()
    assert data["index"].tolist() == list(range(len(frames)))
    assert np.allclose(data["timestamp"], data["frame_index"] / fps)  # LeRobot's grid; the true time beside it
    assert data["time_ns"].tolist() == frames.timestamp_ns.tolist()
    first = frames.iloc[0]
    assert data["observation.image"].iloc[0]["bytes"] == ds.image_bytes(first.session_id, 0)  # no re-encoding
    # every tactile sample up to a session's last frame is in some frame's window, once per time
    t, v = ds.stream(first.session_id)
    own = data[data.episode_index == 0]
    seen = {}
    for tn, win, dt in zip(own.time_ns, own["observation.tactile_window"], own["observation.tactile_window_dt"]):
        for row, age in zip(win, dt):
            if not np.isnan(age):
                seen[round((int(tn) - round(float(age) * 1e9)) / 1000)] = np.asarray(row)  # ints: no float32 times
    upto = t <= own.time_ns.max()
    assert len(seen) == upto.sum() and np.allclose(np.stack([seen[k] for k in sorted(seen)]), v[upto])
    stats = json.loads((out / fmt.STATS).read_text())
    assert set(stats["observation.tactile"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    assert np.asarray(stats["observation.image"]["mean"]).shape == (3, 1, 1)
    episodes = pq.read_table(out / fmt.EPISODES_PATH.format(chunk_index=0, file_index=0)).to_pandas()
    assert episodes["vtdex/session_id"].tolist() == list(ds.sessions.session_id)
    assert episodes["dataset_to_index"].iloc[-1] == len(frames)
    # refused: an --out that holds a file, an unknown session
    r = run_cli("vtdata", "export", glove, "--format", "lerobot", "--out", out)
    assert r.returncode == 1 and "not an empty folder" in r.stderr
    r = run_cli("vtdata", "export", glove, "--format", "lerobot", "--out", tmp_path / "x", "--session", "f" * 16)
    assert r.returncode == 1 and f"no session {'f' * 16}" in r.stderr and not (tmp_path / "x").exists()


def test_round_trip_keeps_frames_joints_actions_and_tactile(glove, dagger, tmp_path):
    for store, video in ((glove, False), (glove, True), (dagger, False)):
        out, back = tmp_path / f"lr-{store.parent.name}-{video}", tmp_path / f"back-{store.parent.name}-{video}"
        run_cli("vtdata", "export", store, "--format", "lerobot", "--out", out, *(["--video"] if video else []), check=True)
        r = run_cli("vtdata", "import-lerobot", out, "--out", back, check=True)
        assert "2 episode(s) imported" in r.stdout and validate_store(back, deep=True) == []
        a, fa = _store_frames(store)
        b, fb = _store_frames(back)
        assert list(a.sessions.session_id) == list(b.sessions.session_id)  # the export's ids
        assert a.sessions[["task", "split", "kind", "subject", "world"]].equals(b.sessions[["task", "split", "kind", "subject", "world"]])
        assert fa.timestamp_ns.tolist() == fb.timestamp_ns.tolist()
        for column in ("tactile", "tactile_raw", "proprio", "expert_action", "reward", "is_last", "state"):
            if fa[column].notna().all():
                assert np.array_equal(np.stack(fa[column]), np.stack(fb[column])), column
        sid = fa.session_id.iloc[0]
        if video:  # MPEG-4, decoded by OpenCV: within a few levels
            diff = np.abs(a.image(sid, 3).astype(int) - b.image(sid, 3).astype(int)).mean()
            assert diff < 10, diff
        else:
            assert a.image_bytes(sid, 3) == b.image_bytes(sid, 3)
        if store == glove:  # the 200 Hz stream back from the windows, up to the last frame
            (ta, va), (tb, vb) = a.stream(sid), b.stream(sid)
            upto = ta <= fa[fa.session_id == sid].timestamp_ns.max()
            assert np.abs(ta[upto] - tb).max() <= 10 and np.array_equal(va[upto], vb)
        # a second import adds nothing
        assert "0 episode(s) imported from" in run_cli("vtdata", "import-lerobot", out, "--out", back, check=True).stdout


def test_import_refuses_what_is_not_a_v3_dataset(tmp_path, glove):
    r = run_cli("vtdata", "import-lerobot", tmp_path, "--out", tmp_path / "s")
    assert r.returncode == 1 and "meta/info.json: missing" in r.stderr
    out = tmp_path / "lr"
    run_cli("vtdata", "export", glove, "--format", "lerobot", "--out", out, check=True)
    info = json.loads((out / fmt.INFO).read_text())
    (out / fmt.INFO).write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    r = run_cli("vtdata", "import-lerobot", out, "--out", tmp_path / "s")
    assert r.returncode == 1 and "only LeRobot datasets v3.x" in r.stderr and not (tmp_path / "s").exists()


def _lerobot_read(datasets: list[Path], tmp_path: Path) -> list[tuple[dict, dict]]:
    """Each dataset read by LeRobot's reader in its environment (one process for all)."""
    python, why = lerobot_python()
    if python is None:
        pytest.skip(f"LeRobot's environment could not be made ({why}); it comes from PyPI (lerobot, datasets, torchcodec)")
    outs = [tmp_path / f"{d.name}.npz" for d in datasets]
    r = subprocess.run([str(python), str(HERE / "lerobot_read.py"), *(str(p) for pair in zip(datasets, outs) for p in pair)],
                       capture_output=True, text=True, timeout=600,
                       env={"HF_HUB_OFFLINE": "1", "PATH": "/usr/bin:/bin", "HOME": str(Path.home())})
    assert r.returncode == 0, r.stderr[-3000:]
    metas = [json.loads(line) for line in r.stdout.strip().splitlines() if line.startswith("{")]
    return [(m, {} if "skip" in m else dict(np.load(o))) for m, o in zip(metas, outs)]


def test_lerobot_reads_the_export(glove, dagger, tmp_path):
    """LeRobot's own LeRobotDataset (offline) on the exports: frames, tactile and actions as stored."""
    cases = [(glove, False), (glove, True), (dagger, False)]
    outs = [tmp_path / f"{store.parent.name}-{'video' if video else 'images'}" for store, video in cases]
    for (store, video), out in zip(cases, outs):
        run_cli("vtdata", "export", store, "--format", "lerobot", "--out", out, *(["--video"] if video else []), check=True)
    skipped = []
    for ((store, video), out), (meta, got) in zip(zip(cases, outs), _lerobot_read(outs, tmp_path)):
        if "skip" in meta:
            skipped.append(meta["skip"])
            continue
        ds, frames = _store_frames(store)
        assert meta["frames"] == len(frames) and meta["episodes"] == 2 and meta["camera_keys"] == ["observation.image"]
        images = np.stack([decode_rgb(ds.image_bytes(s, i)) for s, i in zip(frames.session_id, frames.frame_index)])
        pictures = np.moveaxis(got["observation__image"], 1, -1).astype(int)  # (n, 3, H, W) -> (n, H, W, 3)
        diff = np.abs(pictures - images).mean()
        assert diff < (10 if video else 1.0), diff  # PIL's JPEG decode vs simplejpeg's; MPEG-4 vs JPEG
        assert np.array_equal(got["observation__tactile"], np.stack(frames.tactile).astype(np.float32))
        assert np.allclose(got["observation__tactile_raw"], np.stack(frames.tactile_raw))
        assert np.allclose(got["observation__state"], np.stack(frames.proprio))
        assert got["time_ns"].tolist() == frames.timestamp_ns.tolist()
        assert list(got["task"]) == [t for t in frames.session_id.map(ds.sessions.task)]
        if store == dagger:  # the expert's label is the action LeRobot trains on
            assert np.allclose(got["action"], np.stack(frames.expert_action)) and "action" in meta["stats_keys"]
            assert got["next__reward"].tolist() == frames.reward.tolist()
        else:
            assert got["observation__tactile_window"].shape[1:] == (json.loads((out / fmt.INFO).read_text())
                                                                    ["features"]["observation.tactile_window"]["shape"][0], 20)
    if skipped:
        pytest.skip(f"the video export was not read: {skipped[0]}")
