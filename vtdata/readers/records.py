"""What the readers hand out: one :class:`Record` per message, with a typed payload per role.

The payloads are plain dataclasses so that alignment and the store writer never see a backend's own
message objects (rosbags dataclasses, mcap_ros2 dynamic classes, genpy-like ROS1 objects, JSON dicts).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Origin:
    """Where a reader found a payload: message ``index`` (in arrival order) of ``topic`` in ``path``.

    For what is found wrong with it after the read (the ingest's image work refusing a frame): :meth:`note`
    adds a warning naming the message to the source's warnings (``warn`` is the source's ``stats.warn``),
    which the session's report lists."""

    path: object
    topic: str
    index: int
    stamp_ns: int
    warn: Callable[[str], None]

    def note(self, text: str) -> None:
        self.warn(f"{self.path}: {self.topic} message {self.index} (stamp {self.stamp_ns} ns): {text}")


@dataclass
class Image:
    """A camera or segmentation frame: compressed bytes ("jpeg"/"png") or raw pixels ("raw").

    ``origin``: where a reader found it (None for images made otherwise); not compared, not sent to
    other processes (see ``vtdata.ingest.images``)."""

    format: str
    data: bytes
    height: int | None = None
    width: int | None = None
    encoding: str | None = None
    origin: Origin | None = field(default=None, compare=False, repr=False)


@dataclass
class Tactile:
    """One glove sample. ``values`` is float32 of whatever length the message held (validated later)."""

    values: np.ndarray
    layout: str | None = None


@dataclass
class Joints:
    names: list[str]
    position: np.ndarray
    velocity: np.ndarray | None = None  # when the message has one velocity per name (the store keeps positions)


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
