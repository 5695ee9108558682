"""One accessor layer over every backend's decoded messages, and the role -> payload extraction.

Decoded objects differ by backend: rosbags dataclasses (``stamp.sec/nanosec``), mcap_ros2 dynamic
classes (same names), genpy-like ROS1 objects from mcap_ros1 (``stamp.secs/nsecs``) and JSON dicts.
Everything below goes through :func:`get`, so a new backend needs no new extraction code.
"""

from __future__ import annotations

import base64
import functools
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from vtdata.readers.records import CameraInfo, Image, Joints, Tactile

_MISSING = object()


class PayloadError(ValueError):
    """A decoded message lacks the fields its role needs (counted as undecodable)."""


def get(obj: Any, *names: str, default: Any = _MISSING) -> Any:
    """The first of ``names`` present on ``obj`` (attribute or mapping key)."""
    if type(obj) is not dict:  # attributes first: an isinstance(Mapping) check per field was a tenth of pass 1
        for name in names:
            value = getattr(obj, name, _MISSING)
            if value is not _MISSING:
                return value
    if isinstance(obj, Mapping):
        for name in names:
            if name in obj:
                return obj[name]
    if default is _MISSING:
        raise PayloadError(f"message of type {type(obj).__name__} has none of the fields {', '.join(names)}")
    return default


def stamp_ns(msg: Any) -> int | None:
    """The header stamp in ns, or None when the message has no header."""
    header = get(msg, "header", default=None)
    if header is None:  # Foxglove's schemas (protobuf, JSON) carry a top-level timestamp
        stamp = get(msg, "timestamp", default=None)
    else:
        stamp = get(header, "stamp", default=None)
    if stamp is None:
        return None
    if isinstance(stamp, int | np.integer):
        return int(stamp)
    sec = get(stamp, "sec", "secs", "seconds")
    nsec = get(stamp, "nanosec", "nsec", "nsecs", "nanos", default=0)
    return int(sec) * 1_000_000_000 + int(nsec)


def as_bytes(value: Any) -> bytes | memoryview:
    """The bytes of a byte-array field; a view where the decoder already gave contiguous bytes (an
    image's 50 KB copied per frame cost more than reading it)."""
    if isinstance(value, bytes | memoryview):
        return value
    if isinstance(value, bytearray):
        return bytes(value)
    if isinstance(value, np.ndarray):
        if value.dtype == np.uint8 and value.ndim == 1 and value.flags.c_contiguous:
            return memoryview(value)
        return value.astype(np.uint8, copy=False).tobytes()
    if isinstance(value, str):  # JSON channels carry byte arrays as base64
        return base64.b64decode(value)
    return bytes(bytearray(value))


def image_format(fmt: str, data: bytes) -> str:
    """CompressedImage.format is free text ("jpeg", "bgr8; jpeg compressed bgr8", ...): -> jpeg/png."""
    low = fmt.lower()
    if "png" in low:
        return "png"
    if "jpeg" in low or "jpg" in low:
        return "jpeg"
    if data[:2] == b"\xff\xd8":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    return low or "unknown"


def image(msg: Any) -> Image:
    data = as_bytes(get(msg, "data"))
    encoding = get(msg, "encoding", default=None)
    if encoding is not None and get(msg, "width", default=None) is not None:  # sensor_msgs/Image
        return Image("raw", data, int(get(msg, "height")), int(get(msg, "width")), str(encoding))
    return Image(image_format(str(get(msg, "format", default="")), data), data)


def tactile(msg: Any) -> Tactile:
    values = np.asarray(get(msg, "raw", "data"), dtype=np.float32).reshape(-1)
    layout = get(msg, "layout", default=None)  # Float32MultiArray.layout is a MultiArrayLayout, not a name
    return Tactile(values, layout if isinstance(layout, str) else None)


FIELD_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[(?:\*|[0-9]+)\])*)")


@functools.cache
def field_path(path: str) -> tuple[tuple[str, tuple[int | None, ...]], ...]:
    """A profile's field path parsed: ``tactiles[*].electrodes`` -> (("tactiles", (None,)), ("electrodes", ())).
    ``[N]`` takes element N of an array, ``[*]`` every element in order; the schema checks the syntax."""
    steps = []
    for part in path.split("."):
        m = FIELD_STEP.fullmatch(part)
        if m is None:
            raise PayloadError(f"field path {path!r}: {part!r} is not NAME, NAME[N] or NAME[*]")
        index = tuple(None if i == "*" else int(i) for i in re.findall(r"\[(\*|[0-9]+)\]", m[2]))
        steps.append((m[1], index))
    return tuple(steps)


def _leaves(obj: Any, steps) -> list:
    if not steps:
        return [obj]
    (name, index), rest = steps[0], steps[1:]
    items = [get(obj, name)]
    for i in index:
        if i is None:
            items = [e for item in items for e in item]
        else:
            try:
                items = [item[i] for item in items]
            except IndexError:
                raise PayloadError(f"field {name}: element {i} of {len(items[0])}") from None
    return [leaf for item in items for leaf in _leaves(item, rest)]


def values_at(msg: Any, paths: tuple[str, ...]) -> np.ndarray:
    """The float32 values of the fields at ``paths`` of a decoded message, in order: dotted names
    (``wrench.force.x``), ``[N]`` for element N and ``[*]`` for every element of an array of messages
    (``tactiles[*].electrodes``: each fingertip's electrodes in turn); a numeric array field gives all its
    values. A tactile layout read from any message type."""
    out = []
    for path in paths:
        for leaf in _leaves(msg, field_path(path)):
            out.append(np.asarray(leaf, dtype=np.float32).reshape(-1))
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def joints(msg: Any) -> Joints:
    names = [str(n) for n in get(msg, "name")]
    velocity = np.asarray(get(msg, "velocity", default=()), dtype=np.float64).reshape(-1)
    return Joints(names, np.asarray(get(msg, "position"), dtype=np.float64).reshape(-1),
                  velocity if len(velocity) == len(names) and len(names) else None)


def camera_info(msg: Any) -> CameraInfo:
    return CameraInfo(int(get(msg, "width")), int(get(msg, "height")), [float(v) for v in get(msg, "k", "K")])


def session_info(msg: Any) -> str:
    return str(get(msg, "data"))


EXTRACTORS = {
    "camera": image,
    "segmentation": image,
    "tactile": tactile,
    "joints": joints,
    "camera_info": camera_info,
    "session_info": session_info,
}


def extract(role: str, msg: Any) -> tuple[object, int | None]:
    """(payload, header stamp) of a decoded message for ``role``; unknown roles get the message itself."""
    fn = EXTRACTORS.get(role)
    try:
        payload = fn(msg) if fn else msg
        return payload, stamp_ns(msg)
    except PayloadError:
        raise
    except (TypeError, ValueError, AttributeError, KeyError) as exc:
        raise PayloadError(f"cannot read a {role} payload from {type(msg).__name__}: {exc}") from exc
