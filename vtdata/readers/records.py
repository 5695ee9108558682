"""What the readers hand out: one :class:`Record` per message, with a typed payload per role.

The payloads are plain dataclasses so that alignment and the store writer never see a backend's own
message objects (rosbags dataclasses, mcap_ros2 dynamic classes, genpy-like ROS1 objects, JSON dicts).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Image:
    """A camera or segmentation frame: compressed bytes ("jpeg"/"png") or raw pixels ("raw")."""

    format: str
    data: bytes
    height: int | None = None
    width: int | None = None
    encoding: str | None = None


@dataclass
class Tactile:
    """One glove sample. ``values`` is float32 of whatever length the message held (validated later)."""

    values: np.ndarray
    layout: str | None = None


@dataclass
class Joints:
    names: list[str]
    position: np.ndarray


@dataclass
class CameraInfo:
    width: int
    height: int
    k: list[float] = field(default_factory=list)


@dataclass
class Record:
    """One message of a role's topic. ``log_ns`` is the recorder's time, ``stamp_ns`` the header's."""

    role: str
    topic: str
    log_ns: int
    stamp_ns: int | None
    payload: object
