"""Ingest one recording's two streaming passes: pass 1 (stamps and the small streams) plans its frames,
pass 2 reads its camera frames in that plan's order (:func:`vtdata.ingest.pass2.planned_camera`; the samples:
:mod:`vtdata.ingest.frames`).

Every camera frame pass 1 reads is either stored or counted: pass 1 gives each frame a time
(:func:`~vtdata.ingest.align.camera_times`: the header stamp, or the log time where the stamp is 0,
went backwards or jumped ahead; counted as ``frames_stamp_fallback``), sorts the frames by it and moves a frame whose
time equals an earlier one's 1 ns after it (``frames_stamp_nudged``: two frames never merge); frames
without tactile within tolerance are ``frames_dropped_sync``. Pass 2 meets the frames in the file's
order and hands them on in the plan's: a frame that came before an earlier one waits (in memory up to
:data:`vtdata.ingest.pass2.HELD_BYTES`, then in a temporary file), however long; a planned frame pass 2 never meets is
counted (the session's ``frames_dropped_decode``). The plan's warnings say each of these, with the
counts and why, in the ingest report.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from array import array
from collections import Counter
from collections.abc import Collection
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
    roles_lost: list[str] = field(default_factory=list)
    """Roles whose topic lists messages none of which could be read (:func:`roles_lost`)."""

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


def split_for(session_id: str, seed: int, val_fraction: float, others: Collection[str] = (), last: bool = False,
              fixed: str | None = None) -> str:
    """Seeded hash split: a session is never split, and the same seed gives the same assignment; ``fixed``
    (``--split``) puts the session there instead.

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
    if fixed is not None:
        return fixed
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
    seen: Counter = Counter()  # messages read per role (valid or not): a role with none read is lost
    for rec in source.read(wanted, stamps_only=frozenset({"camera"})):
        seen[rec.role] += 1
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
    lost = roles_lost(source, wanted, seen, warnings)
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
                copy.deepcopy(source.stats), (cam_raw_a, cam_log_a), rank, roles_lost=lost, action=action)


def roles_lost(source, wanted: dict[str, str], seen: Counter, warnings: list[str]) -> list[str]:
    """The roles whose topic the recording lists with messages of which pass 1 read none (a summary that
    names a channel differently from its chunks, every payload undecodable...), each with a warning: the
    session is stored without them, and the run's exit status says so."""
    lost = []
    for role, topic in wanted.items():
        listed = int(source.counts.get(topic, 0) or 0)
        if listed and not seen[role]:
            name = "tactile" if role == "tactile_fields" else role
            lost.append(name)
            warnings.append(f"{source.path}: topic {topic} ({name}): the recording lists {listed} messages but none "
                            f"could be read; the session is stored without its {name}")
    return sorted(lost)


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
def task_of(opts: IngestOptions, plan: Plan) -> tuple[str | None, int | None]:
    name = opts.task or plan.session_info.get("task")
    if not name:
        return None, None
    try:
        return name, task_info(name).id
    except KeyError:
        return name, None
