"""Decoders for the two high-rate message types, tactile (200 Hz) and joint states (100 Hz), straight
from little-endian CDR bytes.

rosbags' generated deserialisers were most of an ingest's first pass on these messages (JointState
decodes its 24 names again in every message; figures in the README). These read the fixed layout with
``struct`` and ``numpy.frombuffer`` and reuse the names when their bytes repeat. They are used only
when the channel's schema declares exactly the expected fields, and the first message of every
channel is checked against rosbags (any difference, and rosbags decodes that channel).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import numpy as np

_HEAD = struct.Struct("<iII")  # sec, nanosec, frame_id length (after the 4-byte encapsulation header)
_U32 = struct.Struct("<I")

TACTILE_FIELDS = [("std_msgs/Header", "header"), ("float32[]", "raw"), ("string", "layout")]
JOINT_STATE_FIELDS = [("std_msgs/Header", "header"), ("string[]", "name"), ("float64[]", "position"),
                      ("float64[]", "velocity"), ("float64[]", "effort")]


def top_level_fields(msgdef: str) -> list[tuple[str, str]]:
    """(type, name) of the first definition in a ros2msg text (constants and sub-definitions left out)."""
    out = []
    for line in msgdef.splitlines():
        if line.startswith("==="):
            break
        line = line.split("#", 1)[0].strip()
        parts = line.split()
        if len(parts) >= 2 and "=" not in line:
            out.append((parts[0].replace("/msg/", "/"), parts[1]))
    return out


def _align(pos: int, n: int) -> int:
    return pos + (-(pos - 4) % n)  # CDR aligns relative to the payload, after the encapsulation header


def _string(b, pos: int) -> tuple[str, int]:
    pos = _align(pos, 4)
    (n,) = _U32.unpack_from(b, pos)
    return bytes(b[pos + 4 : pos + 3 + n]).decode("utf-8"), pos + 4 + n  # n counts the trailing NUL


def _header(b) -> tuple[SimpleNamespace, int]:
    if len(b) < 16 or b[1] != 1:
        raise ValueError("not little-endian CDR")
    sec, nsec, _ = _HEAD.unpack_from(b, 4)
    frame_id, pos = _string(b, 12)
    return SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nsec), frame_id=frame_id), pos


def _array(b, pos: int, dtype: np.dtype) -> tuple[np.ndarray, int]:
    pos = _align(pos, 4)
    (count,) = _U32.unpack_from(b, pos)
    pos += 4
    if count == 0:
        return np.empty(0, dtype), pos
    pos = _align(pos, dtype.itemsize)
    if pos + count * dtype.itemsize > len(b):
        raise ValueError(f"array of {count} runs past the message end")
    return np.frombuffer(b, dtype, count, pos), pos + count * dtype.itemsize


def decode_tactile(b) -> SimpleNamespace:
    header, pos = _header(b)
    raw, pos = _array(b, pos, np.dtype("<f4"))
    layout, _ = _string(b, pos)
    return SimpleNamespace(header=header, raw=raw, layout=layout)


class JointStateDecoder:
    """Joint states; the names are decoded once and reused while their bytes repeat."""

    def __init__(self) -> None:
        self._names_bytes: bytes | None = None
        self._names: list[str] = []

    def __call__(self, b) -> SimpleNamespace:
        header, pos = _header(b)
        pos = _align(pos, 4)
        (count,) = _U32.unpack_from(b, pos)
        start = pos = pos + 4
        known = self._names_bytes
        if known is not None and count == len(self._names) and b[start : start + len(known)] == known:
            names, pos = self._names, start + len(known)
        else:
            names = []
            for _ in range(count):
                name, pos = _string(b, pos)
                names.append(name)
            self._names_bytes, self._names = bytes(b[start:pos]), names
        f8 = np.dtype("<f8")
        position, pos = _array(b, pos, f8)
        velocity, pos = _array(b, pos, f8)
        effort, _ = _array(b, pos, f8)
        return SimpleNamespace(header=header, name=list(names), position=position, velocity=velocity, effort=effort)


def fast_decoder(name: str, msgdef: str) -> Callable[[Any], SimpleNamespace] | None:
    """A hand decoder for ``name`` when its schema declares exactly the expected fields, else None."""
    fields = top_level_fields(msgdef)
    if name == "vtdex_msgs/msg/Tactile" and fields == TACTILE_FIELDS:
        return decode_tactile
    if name == "sensor_msgs/msg/JointState" and fields == JOINT_STATE_FIELDS:
        return JointStateDecoder()
    return None


def same_message(fast: SimpleNamespace, ref: Any) -> bool:
    """Whether a hand-decoded message equals rosbags' decoding of the same bytes (every field we read)."""
    try:
        if (fast.header.stamp.sec, fast.header.stamp.nanosec, fast.header.frame_id) != (
                ref.header.stamp.sec, ref.header.stamp.nanosec, ref.header.frame_id):
            return False
        for key, value in vars(fast).items():
            if key == "header":
                continue
            other = getattr(ref, key)
            if isinstance(value, np.ndarray):
                if not np.array_equal(value, np.asarray(other), equal_nan=True):
                    return False
            elif list(value) != list(other) if isinstance(value, list) else value != other:
                return False
    except AttributeError:
        return False
    return True
