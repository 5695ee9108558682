"""Sensors of any message type: a ROS1 bag of a custom nested message (a Shadow Hand BioTac log:
``sr_robot_msgs/BiotacAll``, 5 fingertips of pac0, pac1, pdc, tac, tdc and 19 electrodes) without a camera,
read through profile field paths with ``[*]``, into a store of its own layout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import vtdata
from tests.cli import run
from vtdata.readers.payload import PayloadError, values_at
from vtdata.store.validate import validate_store

BIOTAC = """int16 pac0
int16 pac1
int16 pdc
int16 tac
int16 tdc
int16[] electrodes
"""
BIOTAC_ALL = """std_msgs/Header header
Biotac[5] tactiles
"""
FINGERS = ("ff", "mf", "rf", "lf", "th")
N = 60  # 0.6 s at 100 Hz


def _bag(path: Path) -> np.ndarray:
    """A ROS1 bag (rosbags' writer) of BiotacAll at 100 Hz on the relative topic ``tactile``; returns
    (N, 5, 20) of each fingertip's pdc then its 19 electrodes."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    store.register({**get_types_from_msg(BIOTAC, "sr_robot_msgs/msg/Biotac"),
                    **get_types_from_msg(BIOTAC_ALL, "sr_robot_msgs/msg/BiotacAll")})
    types = store.types
    rng = np.random.default_rng(2)
    values = rng.integers(1500, 1600, (N, 5, 20)).astype(np.int16)
    values[20:40, 0, 0] = 3000  # index finger pressing (pdc up)
    values[20:40, 0, 5] = 3500
    t0 = 1_600_000_000_000_000_000
    with Writer(path) as w:
        conn = w.add_connection("tactile", "sr_robot_msgs/msg/BiotacAll", typestore=store)
        for i in range(N):
            t = t0 + i * 10_000_000
            header = types["std_msgs/msg/Header"](seq=i, stamp=types["builtin_interfaces/msg/Time"](sec=t // 10**9,
                                                  nanosec=t % 10**9), frame_id="hand")
            tips = [types["sr_robot_msgs/msg/Biotac"](pac0=0, pac1=0, pdc=int(values[i, k, 0]), tac=0, tdc=0,
                                                      electrodes=values[i, k, 1:].copy()) for k in range(5)]
            msg = types["sr_robot_msgs/msg/BiotacAll"](header=header, tactiles=tips)
            w.write(conn, t, store.serialize_ros1(msg, "sr_robot_msgs/msg/BiotacAll"))
    return values


def _layout_and_profile(folder: Path) -> Path:
    names = [f"{f}_pdc" for f in FINGERS] + [f"{f}_e{e:02d}" for f in FINGERS for e in range(19)]
    layout = {"id": "biotac100", "schema_version": 1, "description": "5 BioTacs: each tip's pdc, then every tip's "
              "19 electrodes", "sensors": [{"index": i, "name": n, "finger": n[:2]} for i, n in enumerate(names)],
              "binarize": {"threshold": 2500}}
    (folder / "biotac100.json").write_text(json.dumps(layout))
    profile = {"name": "biotac", "ros_version": 1, "layout": "biotac100", "frame_rate": 50,
               "roles": {"tactile": {"topic": "tactile", "types": ["sr_robot_msgs/BiotacAll"], "required": True,
                                     "fields": ["tactiles[*].pdc", "tactiles[*].electrodes"]}}}
    path = folder / "biotac.json"
    path.write_text(json.dumps(profile))
    return path


def test_a_nested_custom_message_without_a_camera_is_stored(tmp_path):
    values = _bag(tmp_path / "biotac.bag")
    profile = _layout_and_profile(tmp_path)
    r = run("vtdata", "ingest", tmp_path / "biotac.bag", "--profile", profile, "--out", tmp_path / "store",
            "--no-progress", check=True)
    assert "1 ingested" in r.stdout, r.stdout
    assert validate_store(tmp_path / "store", deep=True) == []
    ds = vtdata.open(tmp_path / "store")
    assert ds.layout.id == "biotac100" and len(ds.layout) == 100
    f = ds.frames(pandas=True)
    assert len(f) == 30  # 50 Hz over 0.59 s
    raw = np.stack(f.tactile_raw)
    want = np.concatenate([values[:, :, 0], values[:, :, 1:].reshape(N, -1)], axis=1)  # the fields' order
    t, v = ds.stream(f.session_id.iloc[0])
    assert v.shape == (N, 100) and np.array_equal(v, want.astype(np.float32))
    assert raw.max(axis=0)[0] == 3000 and raw.max(axis=0)[5 + 4] == 3500  # ff_pdc, ff_e04
    contact = np.stack(f.tactile)
    # samples 20..39 (0.20-0.39 s): the frames at 0.20 .. 0.40 s, whose windows (t - 0.02, t] hold one of them
    assert contact[:, 0].sum() == 11 and contact[10:21, 0].all() and contact[:, 1:5].sum() == 0


def test_profile_init_drafts_the_numeric_fields_of_an_unknown_type(tmp_path):
    _bag(tmp_path / "biotac.bag")
    r = run("vtdata", "profile", "init", tmp_path / "biotac.bag")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    role = doc["roles"]["tactile"]
    assert "camera" not in doc["roles"] and role["topic"] == "tactile"  # the ROS1 relative name as recorded
    assert role["fields"] == [f"tactiles[*].{f}" for f in ("pac0", "pac1", "pdc", "tac", "tdc", "electrodes")]
    assert "120 values per message" in doc["description"] and "tactiles[*].electrodes (95)" in role["doc"]
    # kept to the sensors the layout names, the draft ingests
    role["fields"] = ["tactiles[*].pdc", "tactiles[*].electrodes"]
    _layout_and_profile(tmp_path)
    path = tmp_path / "draft.json"
    path.write_text(json.dumps({**doc, "layout": "biotac100"}))
    run("vtdata", "ingest", tmp_path / "biotac.bag", "--profile", path, "--out", tmp_path / "s", "--no-progress", check=True)
    assert len(vtdata.open(tmp_path / "s").frames(pandas=True)) == N  # no frame_rate: one frame per message


def test_field_paths():
    msg = {"tactiles": [{"pdc": 1, "electrodes": [2, 3]}, {"pdc": 4, "electrodes": [5, 6]}], "w": {"f": {"x": 7}}}
    assert values_at(msg, ("tactiles[*].pdc",)).tolist() == [1, 4]
    assert values_at(msg, ("tactiles[*].electrodes", "w.f.x")).tolist() == [2, 3, 5, 6, 7]
    assert values_at(msg, ("tactiles[1].electrodes[0]",)).tolist() == [5]
    with pytest.raises(PayloadError):
        values_at(msg, ("tactiles[7].pdc",))
    with pytest.raises(PayloadError):
        values_at(msg, ("tactiles[*].nope",))
