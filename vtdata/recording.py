"""Write glove-like recordings (ROS2 MCAP, ROS1 bag, rosbag2 sqlite3/mcap) through the real writers.

One message-building path (rosbags type stores) feeds four sinks, so ``vtdata synth`` and
``vtpolicy demos`` produce recordings that read exactly like a real glove session.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vtdata import rosmsg
from vtdata.profiles import load_profile

FORMATS = ("mcap", "ros1", "ros2-sqlite3", "ros2-mcap")
SUFFIX = {"mcap": ".mcap", "ros1": ".bag", "ros2-sqlite3": "", "ros2-mcap": ""}


class _McapSink:
    """ROS2 CDR messages in a single MCAP file (zstd chunks), as ``ros2 bag record -s mcap`` would."""

    def __init__(self, path: Path, chunk_size: int):
        from mcap.writer import CompressionType, Writer

        self._fh = open(path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="vtdex")
        self._seq: dict[int, int] = {}

    def add_topic(self, topic: str, msgtype: str) -> int:
        text, _ = rosmsg.msgdef(msgtype, rosmsg.ROS2)
        schema = self._writer.register_schema(rosmsg.normalize_type(msgtype), "ros2msg", text.encode())
        return self._writer.register_channel(topic, "cdr", schema)

    def write(self, channel: int, log_ns: int, data: bytes) -> None:
        seq = self._seq.get(channel, 0)
        self._seq[channel] = seq + 1
        self._writer.add_message(channel, log_time=log_ns, data=data, publish_time=log_ns, sequence=seq)

    def close(self) -> None:
        self._writer.finish()
        self._fh.close()


class _RosbagsSink:
    """rosbags' ROS1 (bag v2.0) or rosbag2 (sqlite3 / mcap storage) writer."""

    def __init__(self, path: Path, fmt: str):
        if fmt == "ros1":
            from rosbags.rosbag1 import Writer

            self._writer = Writer(path)
            self._ros = rosmsg.ROS1
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.SQLITE3 if fmt == "ros2-sqlite3" else StoragePlugin.MCAP
            self._writer = Writer(path, version=8, storage_plugin=plugin)
            self._ros = rosmsg.ROS2
        self._writer.open()
        self._conns: list[Any] = []

    def add_topic(self, topic: str, msgtype: str) -> int:
        conn = self._writer.add_connection(topic, rosmsg.normalize_type(msgtype), typestore=rosmsg.typestore(self._ros))
        self._conns.append(conn)
        return len(self._conns) - 1

    def write(self, channel: int, log_ns: int, data: bytes) -> None:
        self._writer.write(self._conns[channel], log_ns, data)

    def close(self) -> None:
        self._writer.close()


class RecordingWriter:
    """A glove-like recording. Timestamps are int64 ns; ``log_ns`` defaults to the header stamp.

    Topics follow the ``glove-ros2`` profile (``glove-ros1`` for ROS1 bags) unless ``profile`` says otherwise.
    """

    def __init__(self, path: str | Path, fmt: str = "mcap", profile: str | None = None, chunk_size: int = 1 << 20):
        if fmt not in FORMATS:
            raise ValueError(f"unknown recording format {fmt!r}; expected one of {', '.join(FORMATS)}")
        self.path = Path(path)
        self.fmt = fmt
        self.ros = rosmsg.ROS1 if fmt == "ros1" else rosmsg.ROS2
        self.profile = load_profile(profile or ("glove-ros1" if self.ros == rosmsg.ROS1 else "glove-ros2"))
        self._types = rosmsg.typestore(self.ros).types
        if self.path.exists():
            shutil.rmtree(self.path) if self.path.is_dir() else self.path.unlink()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._sink = _McapSink(self.path, chunk_size) if fmt == "mcap" else _RosbagsSink(self.path, fmt)
        self._channels: dict[str, tuple[int, str]] = {}
        self._seq = 0
        self.counts: dict[str, int] = {}

    # -- plumbing -------------------------------------------------------------------------------
    def _emit(self, role: str, msgtype: str, msg: Any, log_ns: int, topic: str | None = None) -> None:
        topic = topic or self.profile.topic(role)
        if topic not in self._channels:
            self._channels[topic] = (self._sink.add_topic(topic, msgtype), msgtype)
        channel, _ = self._channels[topic]
        self._sink.write(channel, int(log_ns), rosmsg.serialize(msg, msgtype, self.ros))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _header(self, stamp_ns: int, frame_id: str) -> Any:
        self._seq += 1
        return rosmsg.header(stamp_ns, frame_id, self.ros, self._seq)

    # -- messages -------------------------------------------------------------------------------
    def session_info(self, info: dict, stamp_ns: int = 0) -> None:
        """Session metadata (task, subject, object, layout, seed, ...) as one JSON std_msgs/String."""
        msg = self._types["std_msgs/msg/String"](data=json.dumps(info, sort_keys=True))
        self._emit("session_info", "std_msgs/msg/String", msg, stamp_ns)

    def camera_info(self, stamp_ns: int, width: int, height: int, k: Sequence[float], frame_id: str = "camera") -> None:
        k = np.asarray(k, dtype=np.float64).reshape(9)
        fields = dict(header=self._header(stamp_ns, frame_id), height=height, width=width, distortion_model="plumb_bob",
                      roi=self._types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
                      binning_x=0, binning_y=0)
        p = np.zeros(12)
        p[[0, 1, 2, 4, 5, 6, 10]] = k[[0, 1, 2, 3, 4, 5, 8]]
        if self.ros == rosmsg.ROS1:
            fields.update(D=np.zeros(5), K=k, R=np.eye(3).reshape(9), P=p)
        else:
            fields.update(d=np.zeros(5), k=k, r=np.eye(3).reshape(9), p=p)
        self._emit("camera_info", "sensor_msgs/msg/CameraInfo", self._types["sensor_msgs/msg/CameraInfo"](**fields), stamp_ns)

    def image(self, stamp_ns: int, jpeg: bytes, log_ns: int | None = None, frame_id: str = "camera") -> None:
        msg = self._types["sensor_msgs/msg/CompressedImage"](
            header=self._header(stamp_ns, frame_id), format="jpeg", data=np.frombuffer(jpeg, dtype=np.uint8)
        )
        self._emit("camera", "sensor_msgs/msg/CompressedImage", msg, stamp_ns if log_ns is None else log_ns)

    @property
    def types(self) -> dict:
        """Message classes of this recording's ROS generation by type name (``geometry_msgs/msg/Vector3`` ...)."""
        return self._types

    def message(self, topic: str, msgtype: str, msg: Any, log_ns: int) -> None:
        """Any message (made from :attr:`types`) on any topic: recordings of other sensors."""
        self._emit("other", msgtype, msg, log_ns, topic=topic)

    def raw_image(self, stamp_ns: int, data: bytes, height: int, width: int, encoding: str, log_ns: int | None = None,
                  topic: str = "/camera/color/image_raw", step: int | None = None, frame_id: str = "camera") -> None:
        """An uncompressed ``sensor_msgs/Image`` frame on the camera role (any encoding, as given)."""
        msg = self._types["sensor_msgs/msg/Image"](
            header=self._header(stamp_ns, frame_id), height=height, width=width, encoding=encoding, is_bigendian=0,
            step=step if step is not None else len(data) // max(height, 1), data=np.frombuffer(data, dtype=np.uint8))
        self._emit("camera", "sensor_msgs/msg/Image", msg, stamp_ns if log_ns is None else log_ns, topic=topic)

    def segmentation(self, stamp_ns: int, labels: np.ndarray, log_ns: int | None = None) -> None:
        """Per-pixel labels (0 background, 1 hand, 2 object) as a PNG CompressedImage."""
        ok, png = cv2.imencode(".png", np.ascontiguousarray(labels, dtype=np.uint8))
        if not ok:
            raise RuntimeError("PNG encoding of a segmentation mask failed")
        msg = self._types["sensor_msgs/msg/CompressedImage"](
            header=self._header(stamp_ns, "camera"), format="png", data=png.reshape(-1)
        )
        self._emit("segmentation", "sensor_msgs/msg/CompressedImage", msg, stamp_ns if log_ns is None else log_ns)

    def tactile(self, stamp_ns: int, raw: np.ndarray, log_ns: int | None = None, layout: str = "glove20") -> None:
        msg = self._types["vtdex_msgs/msg/Tactile"](
            header=self._header(stamp_ns, "glove"), raw=np.asarray(raw, dtype=np.float32), layout=layout
        )
        self._emit("tactile", "vtdex_msgs/msg/Tactile", msg, stamp_ns if log_ns is None else log_ns)

    def joints(self, stamp_ns: int, names: Sequence[str], position: np.ndarray, velocity: np.ndarray | None = None,
               log_ns: int | None = None, role: str = "joints", frame_id: str = "glove", topic: str | None = None) -> None:
        position = np.asarray(position, dtype=np.float64)
        velocity = np.zeros_like(position) if velocity is None else np.asarray(velocity, dtype=np.float64)
        msg = self._types["sensor_msgs/msg/JointState"](
            header=self._header(stamp_ns, frame_id), name=list(names), position=position, velocity=velocity,
            effort=np.zeros(0, dtype=np.float64),
        )
        self._emit(role, "sensor_msgs/msg/JointState", msg, stamp_ns if log_ns is None else log_ns, topic=topic)

    def actions(self, stamp_ns: int, names: Sequence[str], values: np.ndarray, log_ns: int | None = None) -> None:
        """Commanded joint targets on the ``actions`` role (a JointState: names + positions, no velocities)."""
        self.joints(stamp_ns, names, values, np.zeros(0), log_ns, role="actions", frame_id="hand")

    def close(self) -> None:
        self._sink.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_recording(path: str | Path, fmt: str = "mcap", profile: str | None = None, **kwargs: Any) -> RecordingWriter:
    """A :class:`RecordingWriter`; ``path`` gets the format's suffix when it has none."""
    path = Path(path)
    if SUFFIX[fmt] and path.suffix != SUFFIX[fmt]:
        path = path.with_name(path.name + SUFFIX[fmt])
    return RecordingWriter(path, fmt, profile, **kwargs)
