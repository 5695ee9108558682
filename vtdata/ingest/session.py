"""Ingest one recording's two streaming passes: pass 1 (stamps and the small streams) plans its frames,
pass 2 reads its camera frames in that plan's order (:func:`planned_camera`; the samples: :mod:`vtdata.ingest.frames`).

Every camera frame pass 1 reads is either stored or counted: pass 1 gives each frame a time
(:func:`~vtdata.ingest.align.camera_times`: the header stamp, or the log time where the stamp is 0,
went backwards or jumped ahead; counted as ``frames_stamp_fallback``), sorts the frames by it and moves a frame whose
time equals an earlier one's 1 ns after it (``frames_stamp_nudged``: two frames never merge); frames
without tactile within tolerance are ``frames_dropped_sync``. Pass 2 meets the frames in the file's
order and hands them on in the plan's: a frame that came before an earlier one waits (in memory up to
:data:`HELD_BYTES`, then in a temporary file), however long; a planned frame pass 2 never meets is
counted (the session's ``frames_dropped_decode``). The plan's warnings say each of these, with the
counts and why, in the ingest report.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import tempfile
from array import array
from collections import deque
from collections.abc import Collection, Generator
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from vtdata.ingest.align import (
    STAMP_BACKWARDS,
    STAMP_JUMPED,
    STAMP_UNSET,
    SyncStats,
    camera_times,
    count_reordered,
    estimate_offset,
    hold_per_frame,
    latest_per_frame,
    max_gap,
    strictly_increasing,
    tactile_per_frame,
)
from vtdata.ingest.frames import Aligned, streams_table
from vtdata.ingest.options import Binarizer, IngestOptions
from vtdata.ingest.record import check_session_info
from vtdata.layout import Layout
from vtdata.readers.payload import PayloadError, get, values_at
from vtdata.readers.records import Tactile
from vtdata.store.staged import StagedTable
from vtdata.tasks import task_info

HELD_BYTES = 64 << 20
"""Pass 2 keeps at most this many bytes of pictures (camera images and their masks) in memory for frames
that wait for an earlier one (arrived out of stamp order); the others wait in an anonymous temporary file."""


@dataclass
class Plan(Aligned):
    """What pass 1 learned: frame times in order (the camera stamps of the frames to store), aligned
    tactile/joints, counts, warnings."""

    streams: pa.Table | StagedTable  # staged on disk by the ingest once planned
    sync: SyncStats
    counts: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    session_info: dict = field(default_factory=dict)
    camera_info: dict | None = None
    read_stats: object = None  # the reader's stats after pass 1 (pass 2 restarts them)
    camera_keys: tuple[np.ndarray, np.ndarray] | None = None
    """Pass 1's camera messages in arrival order: (stamp as read: header or log time, log time), int64;
    pass 2 finds each message it meets among them (:class:`_Arrivals`)."""
    camera_rank: np.ndarray | None = None
    """int64 per message of ``camera_keys``: its frame's rank (index into ``frame_stamps``), -1 if not stored."""

    @property
    def messages_invalid(self) -> int:
        """Tactile, joint and action messages that pass 1 dropped as invalid (wrong length, NaN/inf)."""
        c = self.counts
        return c["tactile_wrong_length"] + c["tactile_nonfinite"] + c["joints_bad"] + c.get("actions_bad", 0)


class _Rows:
    """Append-only float32 rows of a fixed width, stored in numpy blocks."""

    def __init__(self, width: int, block: int = 8192):
        self.width, self.block = width, block
        self._blocks: list[np.ndarray] = []
        self._n = 0

    def append(self, row: np.ndarray) -> None:
        if self._n % self.block == 0:
            self._blocks.append(np.empty((self.block, self.width), np.float32))
        self._blocks[-1][self._n % self.block] = row
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def array(self) -> np.ndarray:
        if not self._blocks:
            return np.zeros((0, self.width), np.float32)
        return np.concatenate(self._blocks)[: self._n]


def session_id_for(source_sha256: str) -> str:
    return source_sha256[:16]


def split_for(session_id: str, seed: int, val_fraction: float, others: Collection[str] = (), last: bool = False) -> str:
    """Seeded hash split: a session is never split, and the same seed gives the same assignment.

    A session is val when the hash of ``seed:session_id`` falls below ``val_fraction``. A small store could
    draw no val session at all (4 sessions at 0.25: about one store in three), so when ``val_fraction > 0``,
    the run's ``last`` recording goes to val if none of ``others`` (the splits of the sessions already in
    the store and of those assigned before it in the same run; only whether there is one and whether one
    is val counts) is val but there is one: a store of two or more sessions then has a val session. A hash
    split that has a val session is never changed, and deterministic inputs give deterministic splits.
    A session keeps the split it was stored with on later appends (ingest skips stored sessions, and the
    split is in its shard and rows); so a promotion only ever adds a val session. If the run's last
    recording is already stored or fails, the next run that adds a session makes up for it.
    """
    h = int(hashlib.sha256(f"{seed}:{session_id}".encode()).hexdigest()[:8], 16) / 2**32
    if h < val_fraction or (last and val_fraction > 0 and others and "val" not in others):
        return "val"
    return "train"


def tactile_fields(opts: IngestOptions) -> tuple[str, ...]:
    """The profile's tactile field paths (empty: the message's raw/data array)."""
    if not opts.profile:
        return ()
    from vtdata.profiles import load_profile

    role = load_profile(opts.profile).roles.get("tactile")
    return role.fields if role else ()


def _stamp(rec) -> int:
    return rec.stamp_ns if rec.stamp_ns is not None else rec.log_ns


def plan_session(source, roles: dict[str, str], layout: Layout, opts: IngestOptions, binarize: Binarizer,
                 session_id: str = "") -> Plan:
    """Pass 1: everything but image pixels. Invalid tactile messages are dropped and counted.

    Camera frames get their times here (:func:`camera_times`: header stamp or log time) and are sorted
    by them, equal times moved apart (:func:`strictly_increasing`); ``counts`` says how many frames took
    their log time (``frames_stamp_fallback``), were moved (``frames_stamp_nudged``) or came after a
    frame of a later time (``camera_reordered``), and ``warnings`` says why, for the report.

    Actions (the ``actions`` role: commanded joint targets, e.g. a demonstration's policy output) are
    aligned to the frames as the latest command at or before each frame (:func:`latest_per_frame`),
    on the camera clock through their own estimated offset (like the glove's, from arrival times)."""
    n = len(layout)
    # compact columns: a Python int or small array per message would cost ~10x the bytes on long sessions
    cam_stamp, cam_log, cam_header = array("q"), array("q"), array("b")
    tac_stamp, tac_log, tac_vals = array("q"), array("q"), _Rows(n)
    jnt_stamp, jnt_log, jnt_vals, joint_names = array("q"), array("q"), None, None
    act_stamp, act_log, act_vals = array("q"), array("q"), None
    counts = {"tactile_wrong_length": 0, "tactile_nonfinite": 0, "joints_bad": 0, "actions_bad": 0}
    warnings: list[str] = []
    info, cam_info, info_topic = {}, None, None
    wanted = {r: t for r, t in roles.items()
              if r in ("camera", "tactile", "joints", "actions", "session_info", "camera_info")}
    fields = tactile_fields(opts)
    if fields and "tactile" in wanted:  # values from named fields of any message type: read the message itself
        wanted["tactile_fields"] = wanted.pop("tactile")
    for rec in source.read(wanted, stamps_only=frozenset({"camera"})):
        if rec.role == "tactile_fields":
            try:
                values = values_at(rec.payload, fields)
            except (PayloadError, TypeError, ValueError) as exc:
                if counts["tactile_wrong_length"] == 0:
                    warnings.append(f"{source.path}: topic {rec.topic}: the profile's tactile fields cannot be read "
                                    f"({exc}); such messages are dropped")
                counts["tactile_wrong_length"] += 1
                continue
            rec = dataclasses.replace(rec, role="tactile", payload=Tactile(values, None))
        if rec.role == "camera":
            cam_stamp.append(_stamp(rec))
            cam_log.append(rec.log_ns)
            cam_header.append(rec.stamp_ns is not None)
        elif rec.role == "tactile":
            v = np.asarray(rec.payload.values, dtype=np.float32)
            if v.shape != (n,):
                if counts["tactile_wrong_length"] == 0:
                    warnings.append(f"{source.path}: topic {rec.topic}: tactile array of length {v.size}, expected {n} "
                                    f"(layout {layout.id}); such messages are dropped")
                counts["tactile_wrong_length"] += 1
                continue
            tac_stamp.append(_stamp(rec))  # NaN/inf rows are dropped below, all at once
            tac_log.append(rec.log_ns)
            tac_vals.append(v)
        elif rec.role == "joints":
            pos = np.asarray(rec.payload.position, dtype=np.float32)
            if joint_names is None:
                joint_names = list(rec.payload.names)
                jnt_vals = _Rows(len(joint_names))
            if pos.shape != (len(joint_names),):
                counts["joints_bad"] += 1
                continue
            jnt_stamp.append(_stamp(rec))
            jnt_log.append(rec.log_ns)
            jnt_vals.append(pos)
        elif rec.role == "actions":  # the decoded message: JointState (position) or Float32MultiArray (data)
            try:
                a = np.asarray(get(rec.payload, "position", "data"), dtype=np.float32).reshape(-1)
            except (PayloadError, TypeError, ValueError):
                a = np.zeros(0, np.float32)
            if act_vals is None and a.size:
                act_vals = _Rows(a.size)
            if act_vals is None or a.shape != (act_vals.width,):
                if counts["actions_bad"] == 0:
                    warnings.append(f"{source.path}: topic {rec.topic}: an action of {a.size} values, expected "
                                    f"{act_vals.width if act_vals else 'at least one'}; such messages are dropped")
                counts["actions_bad"] += 1
                continue
            act_stamp.append(_stamp(rec))
            act_log.append(rec.log_ns)
            act_vals.append(a)
        elif rec.role == "session_info":
            try:
                info, info_topic = json.loads(rec.payload), rec.topic
            except (TypeError, json.JSONDecodeError):
                warnings.append(f"{source.path}: topic {rec.topic}: session info is not JSON; ignored")
        elif rec.role == "camera_info":
            cam_info = {"width": rec.payload.width, "height": rec.payload.height, "k": list(map(float, rec.payload.k))}
    if info_topic is not None:  # JSON of the wrong shape fails this recording (ValueError), here, not at publishing
        check_session_info(info, f"{source.path}: topic {info_topic}: session info")

    cam_raw_a, cam_log_a = np.asarray(cam_stamp, np.int64), np.asarray(cam_log, np.int64)
    cam_header_a = np.asarray(cam_header, bool)
    cam_has_header = bool(cam_header_a.all())
    cam_stamp_a, cam_why = camera_times(cam_raw_a, cam_log_a, cam_header_a)  # arrival order
    tac_stamp_a, tac_log_a = np.asarray(tac_stamp, np.int64), np.asarray(tac_log, np.int64)
    tac_v = tac_vals.array()
    finite = np.isfinite(tac_v).all(axis=1)
    if not finite.all():
        counts["tactile_nonfinite"] = int((~finite).sum())
        warnings.append(f"{source.path}: topic {roles['tactile']}: NaN/inf tactile values in {counts['tactile_nonfinite']} "
                        "messages; they are dropped")
        tac_stamp_a, tac_log_a, tac_v = tac_stamp_a[finite], tac_log_a[finite], tac_v[finite]
    jnt_stamp_a = np.asarray(jnt_stamp, np.int64)
    jnt_v = jnt_vals.array() if jnt_vals is not None else None
    if jnt_v is not None:
        ok = np.isfinite(jnt_v).all(axis=1)
        counts["joints_bad"] += int((~ok).sum())
        jnt_stamp_a, jnt_v = jnt_stamp_a[ok], jnt_v[ok]
    act_stamp_a, act_log_a = np.asarray(act_stamp, np.int64), np.asarray(act_log, np.int64)
    act_v = act_vals.array() if act_vals is not None else None
    if act_v is not None:
        ok = np.isfinite(act_v).all(axis=1)
        counts["actions_bad"] += int((~ok).sum())
        act_stamp_a, act_log_a, act_v = act_stamp_a[ok], act_log_a[ok], act_v[ok]
    sync = SyncStats()
    sync.messages_reordered = count_reordered(cam_stamp_a) + count_reordered(tac_stamp_a) + count_reordered(jnt_stamp_a)
    touch = "tactile" in roles  # a session without touch keeps every camera frame (nothing to align them to)
    if opts.clock_offset_ms is not None:
        sync.clock_offset_ns = int(opts.clock_offset_ms * 1e6)
    elif cam_has_header and len(tac_stamp_a):
        sync.clock_offset_ns = estimate_offset(cam_log_a, cam_stamp_a, tac_log_a, tac_stamp_a)
    elif cam_has_header and not touch and len(jnt_stamp_a):  # no glove: the joints' own clock, by their arrivals
        sync.clock_offset_ns = estimate_offset(cam_log_a, cam_stamp_a, np.asarray(jnt_log, np.int64), jnt_stamp_a)
    off = sync.clock_offset_ns

    if len(tac_stamp_a) > 1 and (np.diff(tac_stamp_a) < 0).any():  # sort only when needed: a copy of every row
        order = np.argsort(tac_stamp_a, kind="stable")
        tac_stamp_a, tac_v = tac_stamp_a[order], tac_v[order]
    tac_t, tac_dev = tac_stamp_a - off, tac_stamp_a
    sync.tactile_gap_max_ns = max_gap(tac_t)
    cam_order = np.argsort(cam_stamp_a, kind="stable")  # by time; frames of one time in arrival order
    frames, nudged = strictly_increasing(cam_stamp_a[cam_order])  # two frames never merge
    tol = int(opts.tolerance_ms * 1e6)
    if touch:
        raw, valid = tactile_per_frame(frames, tac_t, tac_v, opts.tactile_align, tol)
    else:
        raw, valid = None, np.ones(len(frames), bool)
    sync.frames_dropped_sync = int((~valid).sum())
    proprio = None
    jnt_t = None
    if jnt_v is not None and len(jnt_v):
        jo = np.argsort(jnt_stamp_a, kind="stable")
        jnt_dev = jnt_stamp_a[jo]
        jnt_t, jnt_v = jnt_dev - off, jnt_v[jo]
        proprio, _ = hold_per_frame(frames, jnt_t, jnt_v, tol)
        proprio = proprio[valid]
    action = None
    if act_v is not None and len(act_v):
        act_off = estimate_offset(cam_log_a, cam_stamp_a, act_log_a, act_stamp_a) if cam_has_header else 0
        ao = np.argsort(act_stamp_a, kind="stable")
        action = latest_per_frame(frames, act_stamp_a[ao] - act_off, act_v[ao])[valid]
    streams = streams_table(session_id, *((tac_t, tac_dev, tac_v) if touch else (None, None, None)),
                            jnt_t, jnt_dev if jnt_t is not None else None, jnt_v)
    fallback = {why: int((cam_why == why).sum()) for why in (STAMP_UNSET, STAMP_BACKWARDS, STAMP_JUMPED)}
    counts.update(camera=len(cam_stamp), tactile=len(tac_v), joints=len(jnt_v) if jnt_v is not None else 0,
                  actions=len(act_v) if act_v is not None else 0, frames_stamp_fallback=sum(fallback.values()),
                  frames_stamp_nudged=nudged, camera_reordered=count_reordered(cam_stamp_a))
    warnings += _camera_warnings(f"{source.path}: topic {roles.get('camera')}", counts, fallback, sync.frames_dropped_sync, tol)
    rank = np.full(len(cam_order), -1, np.int64)
    rank[cam_order[valid]] = np.arange(int(valid.sum()))
    raw_kept = None if raw is None else raw[valid]
    binary = None if raw is None else binarize.for_session(info)(raw_kept)  # None: a layout without thresholds
    return Plan(frames[valid], raw_kept, binary, proprio, streams, sync, counts, warnings, info, cam_info,
                copy.deepcopy(source.stats), (cam_raw_a, cam_log_a), rank, action=action)


def _camera_warnings(where: str, counts: dict, fallback: dict, dropped_sync: int, tol_ns: int) -> list[str]:
    """The report's lines on what pass 1 did to the camera frames' times (each names its count's key)."""
    n, out = counts["camera"], []
    why = {STAMP_UNSET: "a header stamp of 0 (unset)", STAMP_BACKWARDS: "a header stamp that went backwards "
           "while the log time went forward", STAMP_JUMPED: "a header stamp that jumped ahead of the log time "
           "by more than 1 s"}
    parts = [f"{k} with {why[w]}" for w, k in fallback.items() if k]
    if parts:
        out.append(f"{where}: {counts['frames_stamp_fallback']} of {n} camera frames take their log time instead of "
                   f"their header stamp (frames_stamp_fallback): {'; '.join(parts)}")
    if counts["frames_stamp_nudged"]:
        out.append(f"{where}: {counts['frames_stamp_nudged']} of {n} camera frames have the time of an earlier frame; "
                   "each is kept, 1 ns after the one before it in arrival order (frames_stamp_nudged)")
    if counts["camera_reordered"]:
        out.append(f"{where}: {counts['camera_reordered']} camera frames arrived after a frame with a later time; "
                   "they are put in time order (messages_reordered)")
    if dropped_sync:
        out.append(f"{where}: {dropped_sync} of {n} camera frames have no tactile sample within {tol_ns / 1e6:g} ms "
                   "and are not stored (frames_dropped_sync)")
    return out


# -- pass 2: images ----------------------------------------------------------------------------------------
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


def task_of(opts: IngestOptions, plan: Plan) -> tuple[str | None, int | None]:
    name = opts.task or plan.session_info.get("task")
    if not name:
        return None, None
    try:
        return name, task_info(name).id
    except KeyError:
        return name, None
