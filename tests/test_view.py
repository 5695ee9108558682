"""``vtdata view``: a stored session logged to rerun, read back from the saved .rrd by rerun's own reader."""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

import vtdata
from tests.cli import run


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    """Two synthetic glove sessions of one second at 32 px: frames, masks, 200 Hz tactile, joints."""
    tmp = tmp_path_factory.mktemp("view")
    run("vtdata", "synth", "--out", tmp / "rec", "--sessions", 2, "--seconds", 1, "--size", "64x48", "--seed", 3,
        check=True)
    run("vtdata", "ingest", tmp / "rec", "--out", tmp / "store", "--image-size", 32, check=True)
    return tmp / "store"


def entities(path: Path) -> dict[str, pa.Table]:
    """The recording in ``path`` as one table per entity path, rows in time order."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert len(reader.store()) > 0  # a complete file: its footer's manifest lists the chunks
    batches = defaultdict(list)
    for chunk in reader.stream():
        batches[chunk.entity_path].append(pa.Table.from_batches([chunk.to_record_batch()]))
    tables = {e: pa.concat_tables(b, promote_options="default") for e, b in batches.items()}
    return {e: t.sort_by("camera_time") if "camera_time" in t.column_names else t for e, t in tables.items()}


def column(table: pa.Table, name: str) -> list:
    """A component column, one value per row (each row holds one instance)."""
    return [v[0] for v in table[name].to_pylist()]


def view(store, out: Path, *args) -> dict[str, pa.Table]:
    result = run("vtdata", "view", store, "--save", out, *args)
    assert result.returncode == 0, result.stderr
    assert str(out) in result.stdout and out.stat().st_size > 0
    return entities(out)


def test_saved_recording_holds_the_session(store, tmp_path):
    ds = vtdata.open(store)
    sid = ds.sessions.session_id.iloc[0]  # the default: the store's first session
    frames = ds.frames(columns=["frame_index", "timestamp_ns", "tactile", "has_mask"], filter={"session": [sid]},
                       pandas=True).sort_values("frame_index", ignore_index=True)
    t_tac, tactile = ds.stream(sid, "tactile")
    t_joint, joints = ds.stream(sid, "joints")
    layout = ds.layout
    got = view(store, tmp_path / "s.rrd")

    names = [f"/tactile/raw/{n}" for n in layout.names]
    assert {"/camera/image", "/camera/mask", "/tactile/contact", *names} <= set(got)
    assert {e for e in got if e.startswith("/joints/")} == {f"/joints/j{k:02d}" for k in range(joints.shape[1])}

    image = got["/camera/image"]
    assert image.num_rows == len(frames) > 20
    assert column(image, "EncodedImage:media_type") == ["image/jpeg"] * len(frames)
    blobs = [bytes(b) for b in column(image, "EncodedImage:blob")]
    assert blobs == [ds.image_bytes(sid, i) for i in range(len(frames))]  # the stored bytes, not re-encoded
    assert image["camera_time"].cast(pa.int64()).to_pylist() == frames.timestamp_ns.tolist()
    assert image["frame"].to_pylist() == frames.frame_index.tolist()

    for k, path in enumerate(names):
        series = got[path]
        assert series.num_rows == len(t_tac) >= 190  # 200 Hz for one second, the full-rate stream
        assert series["camera_time"].cast(pa.int64()).to_pylist() == t_tac.tolist()
        np.testing.assert_allclose(column(series, "Scalars:scalars"), tactile[:, k], rtol=1e-6)
    assert got["/joints/j03"].num_rows == len(t_joint)
    np.testing.assert_allclose(column(got["/joints/j03"], "Scalars:scalars"), joints[:, 3], rtol=1e-6)

    contact = got["/tactile/contact"]
    assert contact.num_rows == len(frames)
    fmt = column(contact, "SegmentationImage:format")[0]
    assert (fmt["height"], fmt["width"]) == layout.grid_shape == (4, 5)
    grids = np.array([np.asarray(b, np.uint8).reshape(4, 5) for b in column(contact, "SegmentationImage:buffer")])
    expected = layout.vector_to_grid(np.stack(frames.tactile.to_numpy()).astype(np.uint8))
    np.testing.assert_array_equal(grids, expected)

    masks = got["/camera/mask"]
    assert masks.num_rows == int(frames.has_mask.sum()) > 0
    import cv2

    first = np.asarray(column(masks, "SegmentationImage:buffer")[0], np.uint8).reshape(32, 32)
    stored = cv2.imdecode(np.frombuffer(ds.member_bytes(sid, 0, "mask.png"), np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(first, stored)
    assert set(np.unique(first)) == {0, 1, 2}
    ds.close()


def test_session_option_picks_the_session(store, tmp_path):
    ds = vtdata.open(store)
    sid = ds.sessions.session_id.iloc[1]
    got = view(store, tmp_path / "second.rrd", "--session", sid)
    assert bytes(column(got["/camera/image"], "EncodedImage:blob")[0]) == ds.image_bytes(sid, 0)
    assert "/camera/attention" not in got
    ds.close()


def test_attention_maps_overlay_their_frames(store, tmp_path):
    from vtmae.attention import AttentionMaps, save_npz

    ds = vtdata.open(store)
    sid = ds.sessions.session_id.iloc[0]
    picked = np.arange(0, int(ds.sessions.n_frames.iloc[0]), 3)  # like `vtmae attention --stride 3`
    n = len(picked)
    maps = np.zeros((n, 2, 4, 4), np.float32)  # two heads, averaged by the view
    maps[:, :, 0, 0] = 1.0  # all the attention on the top-left patch
    save_npz(tmp_path / "att" / "attention.npz", AttentionMaps(
        maps, np.ones((n, 2), np.float32), np.zeros((n, 2), np.float32), None, ("frame", "head", "y", "x"), [1],
        "each", session_id=np.array([sid] * n), frame_index=picked, timestamps_ns=np.zeros(n, np.int64)))
    got = view(store, tmp_path / "att.rrd", "--attention", tmp_path / "att")
    att = got["/camera/attention"]
    assert att["frame"].to_pylist() == picked.tolist()
    fmt = column(att, "Image:format")[0]
    assert (fmt["height"], fmt["width"]) == (32, 32)
    rgb = np.asarray(column(att, "Image:buffer")[0], np.uint8).reshape(32, 32, 3)
    assert rgb[0, 0, 0] > 100 and rgb[0, 0, 2] < 30  # jet: (dark) red where the map peaks
    assert rgb[-1, -1, 2] > 100 and rgb[-1, -1, 0] < 30  # dark blue where it is 0

    other = ds.sessions.session_id.iloc[1]
    result = run("vtdata", "view", store, "--session", other, "--save", tmp_path / "x.rrd", "--attention", tmp_path / "att")
    assert result.returncode == 1 and len(result.stderr.splitlines()) == 1
    assert f"no attention maps of session {other}" in result.stderr and sid in result.stderr
    ds.close()


def test_unknown_session_is_one_line(store, tmp_path):
    result = run("vtdata", "view", store, "--session", "0123456789abcdef", "--save", tmp_path / "x.rrd")
    assert result.returncode == 1 and result.stdout == ""
    assert len(result.stderr.splitlines()) == 1, result.stderr
    assert str(store) in result.stderr and "no session '0123456789abcdef'" in result.stderr
    assert not (tmp_path / "x.rrd").exists()


def test_without_rerun_the_command_names_the_extra(store, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` raises ImportError, as when not installed
    result = run("vtdata", "view", store, "--save", tmp_path / "x.rrd")
    assert result.returncode == 1 and len(result.stderr.splitlines()) == 1, result.stderr
    assert "pip install 'vtdex[viz]'" in result.stderr


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the display check is Linux's (X11, Wayland)")
def test_without_a_display_the_viewer_is_one_line(store, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    result = run("vtdata", "view", store)
    assert result.returncode == 1 and len(result.stderr.splitlines()) == 1, result.stderr
    assert "--save FILE.rrd" in result.stderr
