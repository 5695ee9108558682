"""ROS message types for reading and writing recordings (rosbags type stores + our own messages).

Our message definitions live in ``schemas/msg/<package>/msg/<Type>.msg`` and are registered into the
rosbags type stores, so writers embed the same definition text that readers parse.
"""

from __future__ import annotations

import functools
from typing import Any

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from vtdata.contract import schemas_dir

ROS1 = 1
ROS2 = 2


def normalize_type(msgtype: str) -> str:
    """``sensor_msgs/CompressedImage`` and ``sensor_msgs/msg/CompressedImage`` -> the ROS2 form."""
    parts = msgtype.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return msgtype.strip()


def own_message_definitions() -> dict[str, str]:
    """``{"vtdex_msgs/msg/Tactile": "<.msg text>", ...}`` from ``schemas/msg``."""
    defs = {}
    for path in sorted((schemas_dir() / "msg").glob("*/msg/*.msg")):
        defs[f"{path.parent.parent.name}/msg/{path.stem}"] = path.read_text(encoding="utf-8")
    return defs


@functools.cache
def typestore(ros_version: int = ROS2) -> Typestore:
    """A type store with the standard messages of ROS1 Noetic or ROS2 Humble plus ours."""
    store = get_typestore(Stores.ROS1_NOETIC if ros_version == ROS1 else Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in own_message_definitions().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def msgdef(msgtype: str, ros_version: int = ROS2) -> tuple[str, str]:
    """Concatenated definition text (ros2msg / ROS1 connection format) and its ROS1 md5."""
    return typestore(ros_version).generate_msgdef(normalize_type(msgtype), ros_version=ros_version)


def serialize(msg: Any, msgtype: str, ros_version: int = ROS2) -> bytes:
    store = typestore(ros_version)
    name = normalize_type(msgtype)
    if ros_version == ROS1:
        return bytes(store.serialize_ros1(msg, name))
    return bytes(store.serialize_cdr(msg, name))


def header(stamp_ns: int, frame_id: str, ros_version: int = ROS2, seq: int = 0) -> Any:
    store = typestore(ros_version)
    time = store.types["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))
    header_cls = store.types["std_msgs/msg/Header"]
    if ros_version == ROS1:
        return header_cls(seq=seq, stamp=time, frame_id=frame_id)
    return header_cls(stamp=time, frame_id=frame_id)


def stamp_ns(header_msg: Any) -> int:
    return int(header_msg.stamp.sec) * 1_000_000_000 + int(header_msg.stamp.nanosec)
