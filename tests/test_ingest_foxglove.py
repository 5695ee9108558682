"""MCAP files written without ROS: Foxglove's CompressedImage and RawImage in protobuf and in JSON
encoding, through the mcap writers, ingested with the camera-ros2 profile; stamps from the message's
``timestamp``."""

from __future__ import annotations

import base64
import json

import cv2
import numpy as np
import pytest

import vtdata
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest

H, W = 48, 64


def _pictures(n: int):
    rng = np.random.default_rng(4)
    return [cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), np.uint8), (7, 7), 2) for _ in range(n)]


def _write_protobuf(path, pictures, raw: bool) -> None:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from mcap_protobuf.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        for k, bgr in enumerate(pictures):
            t = 1_000_000_000 + k * 33_000_000
            if raw:
                msg = RawImage(frame_id="cam", width=W, height=H, encoding="rgb8", step=W * 3,
                               data=np.ascontiguousarray(bgr[..., ::-1]).tobytes())
            else:
                msg = CompressedImage(frame_id="cam", format="jpeg", data=cv2.imencode(".jpg", bgr)[1].tobytes())
            msg.timestamp.seconds, msg.timestamp.nanos = divmod(t, 1_000_000_000)
            w.write_message("/cam/image", msg, log_time=t + 5_000_000, publish_time=t)  # arrives 5 ms after its stamp
        w.finish()


def _write_json(path, pictures) -> None:
    from mcap.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("foxglove.CompressedImage", "jsonschema", json.dumps({"type": "object"}).encode())
        cid = w.register_channel("/cam/image", "json", sid)
        for k, bgr in enumerate(pictures):
            t = 1_000_000_000 + k * 33_000_000
            doc = {"timestamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}, "frame_id": "cam",
                   "format": "jpeg", "data": base64.b64encode(cv2.imencode(".jpg", bgr)[1].tobytes()).decode()}
            w.add_message(cid, log_time=t + 5_000_000, data=json.dumps(doc).encode(), publish_time=t)
        w.finish()


@pytest.mark.parametrize("kind", ["protobuf-compressed", "protobuf-raw", "json-compressed"])
def test_foxglove_cameras_are_ingested_with_their_own_stamps(tmp_path, kind):
    pictures = _pictures(6)
    path = tmp_path / f"{kind}.mcap"
    if kind == "json-compressed":
        _write_json(path, pictures)
    else:
        _write_protobuf(path, pictures, raw=kind == "protobuf-raw")
    report = ingest([path], tmp_path / "store", IngestOptions(profile="camera-ros2", image_size=H), progress=False)
    (o,) = report.outcomes
    assert o.status == "ingested" and o.frames == 6, o.message
    ds = vtdata.open(tmp_path / "store")
    sid = ds.sessions.session_id.iloc[0]
    t = ds.frames(columns=["timestamp_ns"], pandas=True).timestamp_ns.to_numpy()
    np.testing.assert_array_equal(t, 1_000_000_000 + np.arange(6) * 33_000_000)  # the message's timestamp, not log time
    x0 = (W - H) // 2
    want = pictures[2][:, x0:x0 + H, ::-1].astype(int)
    assert np.abs(ds.image(sid, 2).astype(int) - want).mean() < 4
