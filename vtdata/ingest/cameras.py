"""Cameras beside the frame clock: the profile's ``camera_<name>`` roles (a wrist camera, a depth camera).

The ``camera`` role is the frame clock: one sample per frame. Each other camera gives every sample its
frame nearest in time (within ``--tolerance-ms``) as a shard member: ``<name>.jpg`` for 8-bit pictures
(fitted to the store's size like the clock camera's), ``<name>.npy`` for depth and 16-bit or float
images (``mono16``, ``16UC1``: uint16; ``32FC1``: float32; resized with nearest-neighbour, never squashed
into 8 bits). A sample with no frame of that camera within tolerance has no such member; the report
says how many. The pictures are encoded in pass 1's thread, after planning, and wait in a temporary
file (not in memory) until their session's samples are written.
"""

from __future__ import annotations

import tempfile
from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np

from vtdata.images import DEPTH_DTYPES, decode_depth, decode_unbounded, fit, jpeg_bytes, refusal
from vtdata.profiles import extra_camera
from vtdata.store.shard import npy_bytes


def extra_roles(roles: dict[str, str]) -> dict[str, str]:
    """``{name: topic}`` of the cameras beside the clock (roles ``camera_<name>``)."""
    return {extra_camera(r): t for r, t in roles.items() if extra_camera(r)}


def nearest(frames: np.ndarray, times: np.ndarray, tol_ns: int) -> np.ndarray:
    """For each frame time, the index into ``times`` (any order) of the nearest time within ``tol_ns``, or -1."""
    if len(times) == 0:
        return np.full(len(frames), -1, np.int64)
    order = np.argsort(times, kind="stable")
    st = times[order]
    j = np.clip(np.searchsorted(st, frames), 1, len(st) - 1) if len(st) > 1 else np.zeros(len(frames), np.int64)
    left = np.where(j > 0, j - 1, 0)
    pick = np.where(np.abs(st[left] - frames) <= np.abs(st[j] - frames), left, j)
    out = order[pick]
    out[np.abs(st[pick] - frames) > tol_ns] = -1
    return out


@dataclass
class ExtraCamera:
    """One extra camera's members of a session: bytes per frame (by the frame's candidate rank), spilled."""

    name: str
    topic: str
    ext: str = "jpg"
    missing: int = 0
    """Frames stored without a picture of this camera: none within tolerance, or ``dropped``."""
    dropped: int = 0
    """Of those, the frames whose matched picture could not be decoded (``sessions.pictures_dropped``)."""
    _spans: dict[int, tuple[int, int]] = field(default_factory=dict)
    _file: object = None

    def put(self, rank: int, data: bytes) -> None:
        if self._file is None:
            self._file = tempfile.TemporaryFile(prefix="vtdata-camera-")  # noqa: SIM115 (closed in close())
        self._file.seek(0, 2)
        self._spans[rank] = (self._file.tell(), len(data))
        self._file.write(data)

    def get(self, rank: int) -> bytes | None:
        span = self._spans.get(rank)
        if span is None:
            return None
        self._file.seek(span[0])
        return self._file.read(span[1])

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def encode_extra(payload, size: int, crop: str, quality: int) -> tuple[str, bytes] | None:
    """(member extension, bytes) of one extra-camera picture, or None when it cannot be decoded."""
    if refusal(payload) is not None and (payload.encoding or "").lower() not in DEPTH_DTYPES:
        return None
    enc = (payload.encoding or "").lower()
    if payload.format == "raw" and enc in DEPTH_DTYPES:
        depth = decode_depth(payload)
        if depth is None:
            return None
        return "npy", npy_bytes(fit(depth, size, crop, cv2.INTER_NEAREST))
    img = decode_unbounded(payload)
    if img is None:
        return None
    jpg = jpeg_bytes(fit(img, size, crop, cv2.INTER_AREA), quality)
    return ("jpg", jpg) if jpg is not None else None


def plan_extra(source, roles: dict[str, str], frames: np.ndarray, camera_times, tol_ns: int, size: int, crop: str,
               quality: int, warnings: list[str]) -> list[ExtraCamera]:
    """Each extra camera's picture for every kept frame (``frames``: their times, in rank order): its
    stamps are read (times as for the clock camera, :func:`camera_times`), matched, and the matched
    messages decoded and encoded in one more pass over that topic."""
    out = []
    for name, topic in extra_roles(roles).items():
        cam = ExtraCamera(name, topic)
        stamp, log, header = [], [], []
        index_of: dict[int, deque] = {}  # log time -> pass 1's indices: pass 2 finds its messages by it
        for rec in source.read({"camera": topic}, stamps_only=frozenset({"camera"})):
            index_of.setdefault(rec.log_ns, deque()).append(len(stamp))
            stamp.append(rec.stamp_ns if rec.stamp_ns is not None else rec.log_ns)
            log.append(rec.log_ns)
            header.append(rec.stamp_ns is not None)
        times, _ = camera_times(np.asarray(stamp, np.int64), np.asarray(log, np.int64), np.asarray(header, bool))
        match = nearest(frames, times, tol_ns)
        wanted: dict[int, list[int]] = {}
        for rank, k in enumerate(match):
            if k >= 0:
                wanted.setdefault(int(k), []).append(rank)
        bad = 0
        for rec in source.read({"camera": topic}):  # (a message pass 2 cannot decode is skipped: never a shift)
            found = index_of.get(rec.log_ns)
            if not found:
                continue
            k = found.popleft()
            if k not in wanted:
                continue
            made = encode_extra(rec.payload, size, crop, quality)
            if made is None:
                bad += len(wanted[k])
                continue
            cam.ext = made[0]
            for rank in wanted[k]:
                cam.put(rank, made[1])
        cam.missing, cam.dropped = int((match < 0).sum()) + bad, bad
        if cam.missing:
            undecodable = f" ({bad} of them undecodable)" if bad else ""
            warnings.append(f"{source.path}: topic {topic} (camera {name}): {cam.missing} of {len(frames)} frames have no "
                            f"decodable picture of it within {tol_ns / 1e6:g} ms{undecodable}; they are stored without it")
        out.append(cam)
    return out
