"""Samples and full-rate streams in the store's form, shared by ingest and the importers.

:func:`frames_of` turns a session's encoded pictures into :class:`~vtdata.store.shard.Frame` samples
(JPEG, binary and raw tactile, joints, mask, the original JPEG; a JSON of the sample's keys; the frames
row's ``action`` when the recording has actions) and returns what it counted (:class:`FrameCounts`)
when it is done; :func:`streams_table` builds the ``streams`` table from buffers.
"""

from __future__ import annotations

import json
from collections.abc import Generator, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np
import pyarrow as pa

from vtdata.store.shard import Frame, npy_bytes
from vtdata.tables import list_column, numpy_column, repeated_string, table_schema

T = TypeVar("T")
R = TypeVar("R")


@dataclass
class Aligned:
    """The candidate frames of a session, by rank: camera stamps and what was aligned to them."""

    frame_stamps: np.ndarray  # int64, strictly increasing (ingest moves equal camera times 1 ns apart)
    tactile_raw: np.ndarray | None  # (n, sensors) float32; None: a session without touch
    tactile: np.ndarray | None  # (n, sensors) uint8: contact events
    proprio: np.ndarray | None  # (n, joints) float32, or None without joint states
    extras: list = field(default_factory=list, kw_only=True)
    """The cameras beside the clock (:class:`vtdata.ingest.cameras.ExtraCamera`): a member each per frame."""
    action: np.ndarray | None = field(default=None, kw_only=True)
    """(n, actions) float32: the command in force at each frame (a NaN row: none yet), or None when the
    recording has no actions (the frames' ``action`` stays null)."""


@dataclass(frozen=True)
class FrameCounts:
    """What :func:`frames_of` counted: frames written, frames left out as undecodable, frames stored
    without the mask recorded for them, and the stamps of the first and last frame written (None when none was)."""

    written: int = 0
    dropped_decode: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    masks_dropped: int = 0


class Returning(Generic[T, R]):
    """Iterate a generator and keep what it returns: ``value``, once the iteration has ended."""

    def __init__(self, gen: Generator[T, None, R]):
        self._gen = gen
        self.value: R | None = None

    def __iter__(self) -> Iterator[T]:
        self.value = yield from self._gen


def make_frame(aligned: Aligned, r: int, index: int, session_id: str, task_id: int | None, jpg: bytes | None,
               png: bytes | None = None, original: bytes | None = None) -> Frame:
    """Sample ``index`` of a session, from candidate frame ``r``: its frames row and its shard members."""
    members = {"jpg": jpg} if jpg is not None else {}  # None: a store without camera
    if aligned.tactile is not None:
        members["tactile.npy"] = npy_bytes(aligned.tactile[r])
    if aligned.tactile_raw is not None:
        members["tactile_raw.npy"] = npy_bytes(aligned.tactile_raw[r])
    stamp = int(aligned.frame_stamps[r])
    meta = {"session_id": session_id, "frame_index": index, "timestamp_ns": stamp, "task_id": task_id}
    if aligned.proprio is not None:
        members["proprio.npy"] = npy_bytes(aligned.proprio[r])
    if png is not None:
        members["mask.png"] = png
    for cam in aligned.extras:
        if (data := cam.get(r)) is not None:
            members[f"{cam.name}.{cam.ext}"] = data
    if original is not None:
        members["orig.jpg"] = original
    members["json"] = json.dumps(meta, sort_keys=True).encode()
    row = {"timestamp_ns": stamp, "task_id": task_id,
           "tactile_raw": aligned.tactile_raw[r].tolist() if aligned.tactile_raw is not None else None,
           "tactile": aligned.tactile[r].tolist() if aligned.tactile is not None else None,
           "proprio": None if aligned.proprio is None else aligned.proprio[r].tolist(), "has_mask": png is not None}
    if aligned.action is not None and not np.isnan(aligned.action[r]).all():
        row["action"] = aligned.action[r].tolist()
    return Frame(row, members)


def frames_of(encoded: Iterable[tuple[int, bytes | None, bytes | None, bytes | None]], aligned: Aligned,
              session_id: str, task_id: int | None, camera: bool = True) -> Generator[Frame, None, FrameCounts]:
    """A session's samples from its candidate frames' pictures, ``(rank, jpg, png, original)`` in time
    order; a frame whose ``jpg`` is None (undecodable) is counted and left out, one whose ``png`` is empty
    (a recorded mask that could not be stored) is counted and stored without a mask. Without a ``camera``
    (the touch stream is the clock) every frame is stored without a picture. Returns the counts."""
    written, dropped, masks_dropped, first, last = 0, 0, 0, None, None
    for r, jpg, png, original in encoded:
        if jpg is None and camera:
            dropped += 1
            continue
        if png is not None and not png:  # images.MASK_DROPPED: a mask recorded, not stored
            masks_dropped += 1
            png = None
        frame = make_frame(aligned, r, written, session_id, task_id, jpg, png, original)
        last = frame.row["timestamp_ns"]
        first = last if first is None else first
        yield frame
        written += 1
    return FrameCounts(written, dropped, first, last, masks_dropped)


def streams_table(session_id: str, tac_t, tac_dev, tac_v, jnt_t=None, jnt_dev=None, jnt_v=None) -> pa.Table:
    """The full-rate streams (tactile unless ``tac_t`` is None, then joints if given) built in the table's
    schema from buffers (a cast would copy every value once more): times on the camera clock and on the
    device's own."""
    parts = [("tactile", tac_t, tac_dev, tac_v)] if tac_t is not None else []
    if jnt_t is not None:
        parts.append(("joints", jnt_t, jnt_dev, jnt_v))
    schema = table_schema("streams")
    if not parts:
        return schema.empty_table()
    tables = [pa.Table.from_arrays([repeated_string(session_id, len(t)), repeated_string(name, len(t)),
                                    numpy_column(t, pa.int64()), numpy_column(d, pa.int64()), list_column(v)], schema=schema)
              for name, t, d, v in parts]
    return pa.concat_tables(tables)
