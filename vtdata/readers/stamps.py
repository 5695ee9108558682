"""Header stamps read straight from serialised bytes, without decoding the message.

Pass 1 of an ingest needs only the camera's times; decoding a 50 KB CompressedImage (and copying
its data) to read 8 bytes cost more than the rest of pass 1's work on a frame (figures in the README). Only for types whose first field is a
``std_msgs/Header`` (the stamp is then at a fixed place); anything else is decoded as usual.
"""

from __future__ import annotations

import struct
from collections.abc import Callable

HEADER_TYPES = {"std_msgs/Header", "std_msgs/msg/Header", "Header"}
_LE, _BE = struct.Struct("<iI"), struct.Struct(">iI")
_ROS1 = struct.Struct("<II")


def first_field_is_header(msgdef: str) -> bool:
    """True when the first field of a ros2msg/ros1msg definition text is a std_msgs Header."""
    for line in msgdef.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line or line.startswith("="):
            continue
        parts = line.split()
        return len(parts) >= 2 and "=" not in line and parts[0] in HEADER_TYPES
    return False


def cdr_stamp(data) -> int:
    """Stamp (ns) of a CDR message that starts with a Header: after the 4-byte encapsulation header,
    int32 sec and uint32 nanosec, in the byte order the encapsulation names."""
    if len(data) < 12:
        raise ValueError(f"CDR message of {len(data)} bytes is too short for a header")
    sec, nsec = (_LE if data[1] & 1 else _BE).unpack_from(data, 4)
    return sec * 1_000_000_000 + nsec


def ros1_stamp(data) -> int:
    """Stamp (ns) of a ROS1 message that starts with a Header: uint32 seq, uint32 secs, uint32 nsecs."""
    if len(data) < 12:
        raise ValueError(f"ROS1 message of {len(data)} bytes is too short for a header")
    sec, nsec = _ROS1.unpack_from(data, 4)
    return sec * 1_000_000_000 + nsec


def stamp_reader(encoding: str) -> Callable[[bytes], int] | None:
    """The peek for a message encoding ("cdr" or "ros1"), or None."""
    return {"cdr": cdr_stamp, "ros1": ros1_stamp}.get(encoding)
