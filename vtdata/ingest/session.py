"""Ingest one recording's two streaming passes: pass 1 (stamps and the small streams) plans its frames,
pass 2 reads its camera frames in that plan's order (:func:`vtdata.ingest.pass2.planned_camera`; the samples:
:mod:`vtdata.ingest.frames`).

Every camera frame pass 1 reads is either stored or counted: pass 1 gives each frame a time
(:func:`~vtdata.ingest.align.camera_times`: the header stamp, or the log time where the stamp is 0,
went backwards, jumped ahead, froze or is one for every frame; counted as ``frames_stamp_fallback``), sorts the frames by it and moves a frame whose
time equals an earlier one's 1 ns after it (``frames_stamp_nudged``: two frames never merge); frames
without tactile within tolerance are ``frames_dropped_sync``. Pass 2 meets the frames in the file's
order and hands them on in the plan's: a frame that came before an earlier one waits (in memory up to
:data:`vtdata.ingest.pass2.HELD_BYTES`, then in a temporary file), however long; a planned frame pass 2 never meets is
counted (the session's ``frames_dropped_decode``). The plan's warnings say each of these, with the
counts and why, in the ingest report.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from vtdata.ingest.align import (
    STAMP_BACKWARDS,
    STAMP_CONSTANT,
    STAMP_FROZEN,
    STAMP_JUMPED,
    STAMP_UNSET,
    SyncStats,
    align_frames,
    camera_times,
    count_reordered,
)
from vtdata.ingest.frames import Aligned, streams_table
from vtdata.ingest.options import Binarizer, IngestOptions
from vtdata.ingest.streams import collect
from vtdata.layout import Layout
from vtdata.store.record import check_session_info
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


def session_id_for(source_sha256: str) -> str:
    return source_sha256[:16]


def plan_session(source, roles: dict[str, str], layout: Layout, opts: IngestOptions, binarize: Binarizer,
                 session_id: str = "") -> Plan:
    """Pass 1: everything but image pixels. Invalid tactile messages are dropped and counted.

    Camera frames get their times here (:func:`camera_times`: header stamp or log time) and are sorted
    by them, equal times moved apart (:func:`strictly_increasing`); ``counts`` says how many frames took
    their log time (``frames_stamp_fallback``), were moved (``frames_stamp_nudged``) or came after a
    frame of a later time (``camera_reordered``), and ``warnings`` says why, for the report.

    Actions (the ``actions`` role: commanded joint targets, e.g. a demonstration's policy output) are
    aligned to the frames as the latest command at or before each frame (:func:`latest_per_frame`),
    on the camera clock through their own estimated offset (like the glove's, from arrival times).

    The messages are read per role by :func:`vtdata.ingest.streams.collect` and put on the frames by
    :func:`vtdata.ingest.align.align_frames`."""
    counts = {"tactile_wrong_length": 0, "tactile_nonfinite": 0, "joints_bad": 0, "actions_bad": 0}
    warnings: list[str] = []
    got = collect(source, roles, layout, opts, counts, warnings)
    info = got.session_info
    if got.session_info_topic is not None:  # JSON of the wrong shape fails this recording (ValueError), here
        check_session_info(info, f"{source.path}: topic {got.session_info_topic}: session info")

    cam_raw_a, cam_log_a = np.asarray(got.camera.stamp, np.int64), np.asarray(got.camera.log, np.int64)
    cam_header_a = np.asarray(got.camera.header, bool)
    cam_stamp_a, cam_why = camera_times(cam_raw_a, cam_log_a, cam_header_a)  # arrival order
    *tac, dropped = got.tactile.finite()
    if dropped:
        counts["tactile_nonfinite"] = dropped
        warnings.append(f"{source.path}: topic {roles['tactile']}: NaN/inf tactile values in {dropped} "
                        "messages; they are dropped")
    *jnt, dropped = got.joints.finite()
    counts["joints_bad"] += dropped
    *act, dropped = got.actions.finite()
    counts["actions_bad"] += dropped
    if "camera" not in roles:  # the touch stream is the frame clock: a store without images
        cam_stamp_a = cam_raw_a = cam_log_a = touch_frames(tac[0], frame_rate(opts))
        cam_header_a, cam_why = np.ones(len(cam_stamp_a), bool), np.zeros(len(cam_stamp_a), np.int8)
    touch = "tactile" in roles  # a session without touch keeps every camera frame (nothing to align them to)
    tol = int(opts.tolerance_ms * 1e6)
    offset = None if opts.clock_offset_ms is None else int(opts.clock_offset_ms * 1e6)
    if "camera" not in roles:
        offset = 0  # frames on the touch's own clock
    al = align_frames((cam_stamp_a, cam_log_a), bool(cam_header_a.all()), tuple(tac), tuple(jnt), tuple(act), touch,
                      offset, tol, opts.tactile_align)
    streams = streams_table(session_id, *(al.tactile if touch else (None, None, None)),
                            *(al.joints or (None, None, None)))
    fallback = {why: int((cam_why == why).sum())
                for why in (STAMP_UNSET, STAMP_BACKWARDS, STAMP_JUMPED, STAMP_FROZEN, STAMP_CONSTANT)}
    jnt_v, act_v = jnt[2], act[2]
    counts.update(camera=len(got.camera), tactile=len(tac[2]), joints=len(jnt_v) if jnt_v is not None else 0,
                  actions=len(act_v) if act_v is not None else 0, frames_stamp_fallback=sum(fallback.values()),
                  frames_stamp_nudged=al.nudged, camera_reordered=count_reordered(cam_stamp_a))
    warnings += _camera_warnings(f"{source.path}: topic {roles.get('camera')}", counts, fallback,
                                 al.sync.frames_dropped_sync, tol)
    valid = al.valid
    rank = np.full(len(al.order), -1, np.int64)
    rank[al.order[valid]] = np.arange(int(valid.sum()))
    raw_kept = None if al.raw is None else al.raw[valid]
    binary = None if al.raw is None else binarize.for_session(info)(raw_kept)  # None: a layout without thresholds
    return Plan(al.frames[valid], raw_kept, binary, al.proprio, streams, al.sync, counts, warnings, info,
                got.camera_info, copy.deepcopy(source.stats), (cam_raw_a, cam_log_a), rank,
                roles_lost=got.roles_lost, action=al.action)


def frame_rate(opts: IngestOptions) -> float | None:
    """The frame rate of a recording without a camera: ``--frame-rate``, else the profile's ``frame_rate``."""
    if opts.frame_rate:
        return opts.frame_rate
    if opts.profile:
        from vtdata.profiles import load_profile

        return load_profile(opts.profile).frame_rate
    return None


def touch_frames(touch_stamps: np.ndarray, rate: float | None) -> np.ndarray:
    """The frame times of a session without a camera, on the touch's own clock: one per touch message
    (its stamp), or with ``rate`` one every 1/rate s from the first touch sample to the last (each frame
    then holds the window-max of the touch since the frame before)."""
    t = np.unique(np.asarray(touch_stamps, np.int64))
    if rate is None or len(t) == 0:
        return t
    period = 1e9 / float(rate)
    n = int((t[-1] - t[0]) // period) + 1
    return t[0] + np.round(np.arange(n) * period).astype(np.int64)


def _camera_warnings(where: str, counts: dict, fallback: dict, dropped_sync: int, tol_ns: int) -> list[str]:
    """The report's lines on what pass 1 did to the camera frames' times (each names its count's key)."""
    n, out = counts["camera"], []
    why = {STAMP_UNSET: "a header stamp of 0 (unset)", STAMP_BACKWARDS: "a header stamp that went backwards "
           "while the log time went forward", STAMP_JUMPED: "a header stamp that jumped ahead of the log time "
           "by more than 1 s", STAMP_FROZEN: "a frozen header stamp (the stamp of the frame before it, 3 or more "
           "frames in a row, logged more than half a frame period after the first of them)",
           STAMP_CONSTANT: "one header stamp for every frame (constant: the camera is on the recorder's clock)"}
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
