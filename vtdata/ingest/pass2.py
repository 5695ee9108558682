"""Pass 2 of one recording: its camera frames in the plan's order (:func:`planned_camera`).

Pass 2 meets the frames in the file's order and hands them on in the plan's (pass 1's, :mod:`vtdata.ingest.session`):
a frame that came before an earlier one waits (in memory up to :data:`HELD_BYTES`, then in a temporary
file), however long; a planned frame pass 2 never meets is counted (the session's ``frames_dropped_decode``).
"""

from __future__ import annotations

import dataclasses
import tempfile
from collections import deque
from collections.abc import Generator

import numpy as np

from vtdata.ingest.session import Plan
from vtdata.ingest.streams import _stamp

HELD_BYTES = 64 << 20
"""Pass 2 keeps at most this many bytes of pictures (camera images and their masks) in memory for frames
that wait for an earlier one (arrived out of stamp order); the others wait in an anonymous temporary file."""


def planned_camera(source, roles: dict[str, str], plan: Plan, held_bytes: int | None = None) -> Generator[tuple, None, int]:
    """Pass 2's input: ``((rank, record), image, mask)`` of each planned frame, in rank (time) order.
    Returns how many planned frames never came (pass 2 read past them or ended without them: lost since
    pass 1), each counted once and named in a warning.

    Each camera message is found among pass 1's (:class:`_Arrivals`), so its rank is the plan's, also for
    frames of equal or zero stamps. A frame waits for its mask (same stamp as read) until the next camera
    message, then for the frames ranked before it: in memory up to ``held_bytes`` (default
    :data:`HELD_BYTES`) of pictures, in a temporary file beyond (:class:`_Held`), for as long as it takes.
    """
    keys, rank_of = plan.camera_keys, plan.camera_rank
    arrivals = _Arrivals(*keys)
    arrival_of = np.empty(len(plan.frame_stamps), np.int64)  # rank -> its message's arrival index
    arrival_of[rank_of[rank_of >= 0]] = np.flatnonzero(rank_of >= 0)
    wanted = {r: roles[r] for r in ("camera", "segmentation") if r in roles}
    masks = _Masks()
    held = _Held(HELD_BYTES if held_bytes is None else held_bytes)
    n = len(plan.frame_stamps)
    state = {"next": 0, "seen": -1, "missing": 0}  # next rank to hand on, latest arrival index met

    def sealed(r: int, rec):
        """A camera message whose mask had its chance: hand it on, or keep it until its turn."""
        mask = masks.take(_stamp(rec))
        if r < state["next"]:  # not planned (-1), or already counted as never come
            return
        if r == state["next"]:
            yield (r, rec), rec.payload, mask
            state["next"] += 1
        else:
            held.put(r, rec, mask)
        yield from ready(False)

    def ready(final: bool):
        while state["next"] < n:
            r = state["next"]
            if r in held:
                rec, mask = held.take(r)
                yield (r, rec), rec.payload, mask
            elif final or arrival_of[r] < state["seen"]:  # read past (or to the end) without meeting it
                state["missing"] += 1
            else:
                return
            state["next"] += 1

    last = None  # (rank, record) of the latest camera message, until the next one (its mask may follow it)
    try:
        for rec in source.read(wanted):
            if rec.role == "segmentation":
                masks.add(_stamp(rec), rec.payload)
                continue
            if last is not None:
                yield from sealed(*last)
                last = None
            a = arrivals.find(_stamp(rec), rec.log_ns)
            if a is None:  # not among pass 1's messages (nothing planned for it)
                continue
            state["seen"] = max(state["seen"], a)
            last = (int(rank_of[a]), rec)
        if last is not None:
            yield from sealed(*last)
        yield from ready(True)
    finally:
        held.close()
    if state["missing"]:
        plan.warnings.append(f"{source.path}: topic {roles.get('camera')}: {state['missing']} of {n} planned camera "
                             "frames did not come when the images were read (lost since the first read); counted "
                             "as not stored (frames_dropped_decode)")
    return state["missing"]


class _Arrivals:
    """Pass 1's camera messages by (stamp as read, log time), in arrival order: :meth:`find` gives the
    arrival index of a message pass 2 meets, the first one of those keys not yet given (so messages of
    one key keep their order). Pass 2 reads the same file in the same order, so the next index is
    tried first; a message pass 2 lost makes one search of all (numpy)."""

    def __init__(self, stamp: np.ndarray, log: np.ndarray):
        self.stamp, self.log = stamp, log
        self.taken = np.zeros(len(stamp), bool)
        self.next = 0

    def find(self, stamp: int, log: int) -> int | None:
        k = self.next
        if not (k < len(self.stamp) and self.stamp[k] == stamp and self.log[k] == log and not self.taken[k]):
            hits = np.flatnonzero((self.stamp == stamp) & (self.log == log) & ~self.taken)
            if not len(hits):
                return None
            k = int(hits[0])
        self.taken[k] = True
        self.next = k + 1
        return k


class _Masks:
    """Segmentation masks by stamp until their frame takes them: first come, first taken among one
    stamp's; at most ``limit`` kept (the oldest go: masks whose frame never came)."""

    def __init__(self, limit: int = 512):
        self.limit, self.n = limit, 0
        self.by_stamp: dict[int, deque] = {}

    def add(self, stamp: int, mask) -> None:
        self.by_stamp.setdefault(stamp, deque()).append(mask)
        self.n += 1
        if self.n > self.limit:
            self.take(next(iter(self.by_stamp)))

    def take(self, stamp: int):
        q = self.by_stamp.get(stamp)
        if not q:
            return None
        mask = q.popleft()
        self.n -= 1
        if not q:
            del self.by_stamp[stamp]
        return mask


class _Held:
    """Frames waiting for their turn, by rank: their pictures' bytes in memory up to ``budget`` bytes
    (copies: a reader's view would keep its whole chunk alive), beyond that in an anonymous temporary
    file (gone when closed or when the process dies). ``in_memory``: the bytes held in memory now."""

    def __init__(self, budget: int):
        self.budget, self.in_memory, self.spilled = budget, 0, 0
        self._frames: dict[int, tuple] = {}
        self._file = None

    def __contains__(self, rank: int) -> bool:
        return rank in self._frames

    def __len__(self) -> int:
        return len(self._frames)

    def put(self, rank: int, rec, mask) -> None:
        pictures = [rec.payload] + ([mask] if mask is not None else [])
        size = sum(len(p.data) for p in pictures)
        where = self._spill(pictures) if self.in_memory + size > self.budget else None
        if where is None:  # within the budget, or the temporary file cannot be written (then memory it is)
            copies = [dataclasses.replace(p, data=bytes(p.data)) for p in pictures]
            self.in_memory += size
        else:
            copies = [dataclasses.replace(p, data=b"") for p in pictures]
            self.spilled += 1
        rec = dataclasses.replace(rec, payload=copies[0])
        self._frames[rank] = (rec, copies[1] if mask is not None else None, size, where)

    def _spill(self, pictures: list) -> list[int] | None:
        """Append the pictures' bytes to the temporary file: their offsets (start, ends), or None if it failed."""
        try:
            if self._file is None:
                self._file = tempfile.TemporaryFile(prefix="vtdata-frames-")  # noqa: SIM115 (closed in close())
            f = self._file
            where = [f.seek(0, 2)]
            for p in pictures:
                f.write(p.data)
                where.append(where[-1] + len(p.data))
            return where
        except OSError:
            return None

    def take(self, rank: int) -> tuple:
        rec, mask, size, where = self._frames.pop(rank)
        if where is None:
            self.in_memory -= size
            return rec, mask
        self._file.seek(where[0])
        rec = dataclasses.replace(rec, payload=dataclasses.replace(rec.payload, data=self._file.read(where[1] - where[0])))
        if mask is not None:
            mask = dataclasses.replace(mask, data=self._file.read(where[2] - where[1]))
        self.spilled -= 1
        if self.spilled == 0:  # nothing left in the file: start it again
            self._file.seek(0)
            self._file.truncate()
        return rec, mask

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        self._frames.clear()
        self.in_memory = self.spilled = 0
