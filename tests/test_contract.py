"""The data contract in schemas/: layout order and grid mapping, table schemas, manifest, profiles."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from vtdata.contract import schemas_dir
from vtdata.layout import load_layout
from vtdata.profiles import ProfileMismatch, detect, load_profile
from vtdata.store.manifest import ManifestError, validate_manifest
from vtdata.tables import arrow_type, table_schema
from vtdata.tasks import task_names

LAYOUT = load_layout("glove20")


def test_layout_order_is_the_design_order():
    expected = [f"{f}_{s}" for f in ("lf", "rf", "mf", "ff", "th") for s in ("distal", "middle", "proximal")]
    expected += [f"{f}_knuckle" for f in ("lf", "rf", "mf", "ff")] + ["palm"]
    assert LAYOUT.names == expected
    assert [s.index for s in LAYOUT.sensors] == list(range(20))


def test_layout_grid_cells():
    # rows distal, middle, proximal, knuckle; columns little..thumb; [3][4] is the palm
    assert LAYOUT.sensors[LAYOUT.index("palm")].grid == (3, 4)
    assert LAYOUT.sensors[LAYOUT.index("lf_distal")].grid == (0, 0)
    assert LAYOUT.sensors[LAYOUT.index("th_proximal")].grid == (2, 4)
    assert LAYOUT.sensors[LAYOUT.index("ff_knuckle")].grid == (3, 3)
    cells = {s.grid for s in LAYOUT.sensors}
    assert len(cells) == 20  # every sensor its own cell, all 20 cells used


@given(arrays(np.float32, (3, 20), elements=st.floats(-10, 10, width=32)))
def test_grid_vector_round_trip(vectors):
    grid = LAYOUT.vector_to_grid(vectors)
    assert grid.shape == (3, 4, 5)
    np.testing.assert_array_equal(LAYOUT.grid_to_vector(grid), vectors)


def test_grid_to_vector_reads_named_cells():
    grid = np.zeros((4, 5))
    grid[1, 2] = 7.0  # middle segment of the middle finger
    vec = LAYOUT.grid_to_vector(grid)
    assert vec[LAYOUT.index("mf_middle")] == 7.0 and vec.sum() == 7.0


def test_layout_rejects_bad_shapes_and_ids():
    with pytest.raises(ValueError, match="grid of shape"):
        LAYOUT.grid_to_vector(np.zeros((5, 4)))
    with pytest.raises(ValueError, match="length 20"):
        LAYOUT.vector_to_grid(np.zeros(19))
    with pytest.raises(ValueError, match="bad layout id"):
        load_layout("../etc/passwd")
    with pytest.raises(KeyError, match="known: glove20"):
        load_layout("glove99")


def test_calibration_law_round_trip():
    force = np.array([0.5, 1.0, 3.0, 7.5])
    volts = LAYOUT.calibration.volts(force)
    np.testing.assert_allclose(volts[1], 0.7216 + 0.0398)
    np.testing.assert_allclose(LAYOUT.calibration.newtons(volts), force, rtol=1e-9)


def test_table_schemas_are_built_from_json():
    frames = table_schema("frames")
    assert frames.field("tactile").type == pa.list_(pa.uint8())  # any layout's width since version 3
    assert frames.field("tactile_raw").type == pa.list_(pa.float32())
    assert table_schema("frames", 2).field("tactile").type == pa.list_(pa.uint8(), 20)  # glove20 only until 2
    assert frames.field("timestamp_ns").type == pa.int64()
    assert frames.metadata[b"vtdex.schema_version"] == b"6"
    v1 = table_schema("frames", 1)  # an earlier version: the fields added since left out, the rest unchanged
    assert "h_ipl" not in v1.names and "state" not in v1.names and v1.names == [n for n in frames.names if n in v1.names]
    assert frames.field("tactile").nullable and not table_schema("frames", 2).field("tactile").nullable  # nullable_since 3
    with pytest.raises(ValueError, match="schema version 7"):
        table_schema("frames", 7)
    assert table_schema("frames", 5).remove_metadata().equals(frames.remove_metadata())  # 6 changed the manifest only
    assert "world" in table_schema("sessions").names and "world" not in table_schema("sessions", 4).names
    for name in ("sessions", "frames", "streams"):
        doc = json.loads((schemas_dir() / "tables" / f"{name}.json").read_text())
        assert [f["name"] for f in doc["fields"]] == table_schema(name).names
    with pytest.raises(ValueError, match="bad field type"):
        arrow_type("float16[x]")


def _good_manifest():
    return {
        "format": "vtdex-store", "schema_version": 1, "layout": "glove20", "created_by": "test",
        "sessions": ["0123456789abcdef"],
        "tables": [{"name": "tables/frames/part-0.parquet", "kind": "frames", "bytes": 10, "sha256": "a" * 64, "rows": 3}],
        "shards": [{"name": "shards/train-000000.tar", "bytes": 100, "sha256": "b" * 64, "split": "train", "samples": 3}],
    }


def test_manifest_schema_accepts_a_good_manifest():
    validate_manifest(_good_manifest())


@pytest.mark.parametrize(
    "breakage, field",
    [
        (lambda m: m.pop("shards"), "shards"),
        (lambda m: m["shards"][0].update(samples=-1), "shards/0/samples"),
        (lambda m: m["shards"][0].update(sha256="xyz"), "shards/0/sha256"),
        (lambda m: m["shards"][0].update(name="../../etc/passwd"), "shards/0/name"),
        (lambda m: m["shards"][0].update(split="test"), "shards/0/split"),
        (lambda m: m.update(schema_version="1"), "schema_version"),
        (lambda m: m.update(sessions=["not-an-id"]), "sessions/0"),
    ],
)
def test_manifest_schema_rejects_bad_manifests(breakage, field):
    doc = _good_manifest()
    breakage(doc)
    with pytest.raises(ManifestError) as err:
        validate_manifest(doc, source="store/manifest.json")
    assert "store/manifest.json" in str(err.value)
    assert field in str(err.value) or field == "shards" and "'shards' is a required property" in str(err.value)


def test_profiles_load_and_detect_by_type():
    ros2 = load_profile("glove-ros2")
    assert ros2.roles["camera"].required and ros2.roles["tactile"].required
    topics = {  # other topic names, same types: detection by message type
        "/rgb/compressed": "sensor_msgs/msg/CompressedImage",
        "/hand/seg_mask": "sensor_msgs/msg/CompressedImage",
        "/pressure": "std_msgs/msg/Float32MultiArray",
        "/hand/joint_states": "sensor_msgs/msg/JointState",
        "/rosout": "rcl_interfaces/msg/Log",
    }
    roles = detect(topics, source="x.mcap")
    assert roles["camera"] == "/rgb/compressed"
    assert roles["segmentation"] == "/hand/seg_mask"
    assert roles["tactile"] == "/pressure" and roles["joints"] == "/hand/joint_states"
    ros1 = detect({"/usb_cam/image_raw/compressed": "sensor_msgs/CompressedImage", "/glove/tactile": "vtdex_msgs/Tactile"},
                  load_profile("glove-ros1"))
    assert ros1 == {"camera": "/usb_cam/image_raw/compressed", "tactile": "/glove/tactile"}


def test_optional_roles_are_never_taken_by_message_type_alone():
    """A second colour camera is not a segmentation mask, a lone String topic is not session info: those
    roles take the profile's topic or a topic named for them, never a topic of a matching type."""
    base = {"/cam_front/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
            "/glove/tactile": "vtdex_msgs/msg/Tactile"}
    roles = detect({**base, "/wrist_view/compressed": "sensor_msgs/msg/CompressedImage",
                    "/operator/notes": "std_msgs/msg/String"})
    assert roles == {"camera": "/cam_front/image_raw/compressed", "tactile": "/glove/tactile"}
    named = detect({**base, "/cam_front/mask/compressed": "sensor_msgs/msg/CompressedImage",
                    "/recording/session": "std_msgs/msg/String"})
    assert named["segmentation"] == "/cam_front/mask/compressed" and named["session_info"] == "/recording/session"


def test_detect_names_found_topics_when_a_role_is_missing():
    with pytest.raises(ProfileMismatch) as err:
        detect({"/chatter": "std_msgs/msg/String", "/camera/color/image_raw/compressed": "sensor_msgs/msg/CompressedImage"},
               load_profile("glove-ros2"), source="talker.db3")
    msg = str(err.value)
    assert "talker.db3" in msg and "tactile" in msg and "/chatter [std_msgs/msg/String]" in msg
    assert "vtdex_msgs/msg/Tactile" in msg


def test_tactile_message_definition_is_in_schemas():
    text = (schemas_dir() / "msg" / "vtdex_msgs" / "msg" / "Tactile.msg").read_text()
    assert "float32[] raw" in text and "string layout" in text and "std_msgs/Header header" in text


def test_tasks_have_stable_ids():
    assert task_names() == ["bottle_cap", "faucet", "lever", "tabletop_reorient", "inhand_reorient"]


@pytest.mark.parametrize("edit, key", [
    (lambda d: d["roles"]["camera"].update(typez=["x/y"]), "roles/camera"),
    (lambda d: d["roles"].update(force={"topic": "/ft", "types": ["geometry_msgs/msg/WrenchStamped"]}), "roles"),
    (lambda d: d["roles"]["tactile"].update(topic="/glove//tactile"), "roles/tactile/topic"),  # relative names are legal
    (lambda d: d.update(layout="glove99"), "layout"),
    (lambda d: [d["roles"].pop(r) for r in ("camera", "tactile")], "roles"),  # without a camera, touch is needed
])
def test_a_profile_file_with_a_mistake_is_refused_naming_the_key(tmp_path, edit, key):
    from vtdata.ingest.options import IngestOptions, OptionError, check_options

    doc = json.loads((schemas_dir() / "profiles" / "glove-ros2.json").read_text())
    edit(doc)
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(OptionError) as err:
        check_options(IngestOptions(profile=str(path)))
    text = str(err.value)
    assert str(path) in text and f"{key}:" in text and "\n" not in text
    load_profile.cache_clear()


def test_every_built_in_profile_fits_the_profile_schema():
    from vtdata.profiles import available_profiles, check_profile

    for name in available_profiles():
        check_profile(json.loads((schemas_dir() / "profiles" / f"{name}.json").read_text()), name)
