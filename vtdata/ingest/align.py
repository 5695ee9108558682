"""Align multi-rate streams on camera frames: camera frame times, clock offset, tactile per frame, sync statistics,
and all of them for one session at once (:func:`align_frames`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SyncStats:
    clock_offset_ns: int = 0
    tactile_gap_max_ns: int = 0
    frames_dropped_sync: int = 0
    messages_reordered: int = 0


STAMP_TRUSTED, STAMP_UNSET, STAMP_BACKWARDS, STAMP_JUMPED, STAMP_FROZEN, STAMP_CONSTANT = 0, 1, 2, 3, 4, 5
"""Why a camera frame has the time it has (:func:`camera_times`): its header stamp, or its log time
because the header stamp is 0 (unset), went backwards, jumped ahead of the recorder's clock, is frozen
(:func:`frozen_stamps`), or is one stamp for every frame of the camera (constant)."""

FROZEN_RUN = 3
"""Frames of one header stamp in a row (arrival order) from which on the stamp is frozen
(:func:`frozen_stamps`); two frames of one stamp are kept, 1 ns apart (:func:`strictly_increasing`)."""

STAMP_JUMP_NS = 1_000_000_000
"""A header stamp that runs ahead of the recorder's log time by more than this from one frame to the
next is a clock step, not a frame (a stall delays frames, so it makes stamps run ahead by at most the
frame intervals of the burst, one interval per frame)."""


def frozen_stamps(stamp: np.ndarray, log: np.ndarray, unset: np.ndarray) -> np.ndarray:
    """Per frame (arrival order): its header stamp is frozen, a repeat of a stamp that stopped moving.

    A run is a stretch of frames in a row with one (set) header stamp. In a run of at least
    :data:`FROZEN_RUN` frames, a frame logged more than half a frame period after the run's first frame
    is frozen (the frame period: the median of the log-time steps that go forward). The run's first
    frame keeps its stamp (it was new then), and so do the frames logged with it (within half a period:
    a burst, a duplicate): they are moved 1 ns apart later. False everywhere when no stamp repeats the
    one before it (the common case: one vectorised check)."""
    s, g = np.asarray(stamp, np.int64), np.asarray(log, np.int64)
    out = np.zeros(len(s), bool)
    if len(s) < FROZEN_RUN:
        return out
    rep = np.zeros(len(s), bool)
    rep[1:] = (s[1:] == s[:-1]) & ~unset[1:] & ~unset[:-1]
    if not rep.any():
        return out
    dg = np.diff(g)
    if not (dg > 0).any():
        return out  # no recorder's clock to judge by
    period = int(np.median(dg[dg > 0]))
    starts = np.flatnonzero(~rep)  # each run of one stamp begins at a frame that is no repeat
    length = np.diff(np.append(starts, len(s)))
    first_log, run_len = np.repeat(g[starts], length), np.repeat(length, length)
    return rep & (run_len >= FROZEN_RUN) & (2 * (g - first_log) > period)


def camera_times(stamp: np.ndarray, log: np.ndarray, header: np.ndarray | None = None,
                 jump_ns: int = STAMP_JUMP_NS) -> tuple[np.ndarray, np.ndarray]:
    """Each camera frame's time (int64, arrival order) and why it is that (``STAMP_*``, int8).

    ``stamp``: the header stamps (the log time where a message has no header: ``header`` False there,
    all True when None); ``log``: the recorder's times. A frame takes its header stamp, unless

    - the stamp is 0 or below (unset: a driver that never fills it in),
    - the stamp went backwards from the frame before it (arrival order) while the log time went forward
      (a camera clock stepping back, e.g. a driver restart),
    - the stamp ran ahead of the frame before it by more than ``jump_ns`` beyond what the log time did
      (a clock stepping forward; without this one glitch would make every later stamp "go backwards"),
    - the stamp is frozen (:func:`frozen_stamps`: the same stamp for 3 or more frames in a row, logged
      more than half a frame period after the first of them, which keeps it), or
    - every frame that has a stamp has the same one, and some of them are frozen (constant: the stamps
      carry no time at all, so none is kept, the first frame's neither).

    Those frames take their log time, moved onto the camera clock by the latency (log - stamp) of the
    latest frame that kept its stamp (the first one for frames before it; 0 when none did: a constant
    stamp puts the camera on the recorder's clock, as stamps that are all unset do). Where the
    log time did not go forward (the file is not in time order, or one log time for several messages),
    the recorder's clock cannot judge the stamps: they are kept, and the frames are put in stamp order
    later (the sort of the plan). The common case (every stamp kept) is one vectorised check."""
    s, g = np.asarray(stamp, np.int64), np.asarray(log, np.int64)
    why = np.zeros(len(s), np.int8)
    unset = s <= 0 if header is None else np.asarray(header, bool) & (s <= 0)
    if len(s) == 0:
        return s.copy(), why
    ds, dg = np.diff(s), np.diff(g)
    frozen = frozen_stamps(s, g, unset)
    if not unset.any() and not frozen.any() and not ((dg > 0) & ((ds < 0) | (ds - dg > jump_ns))).any():
        return s.copy(), why  # compared with the stamp before: exact while every stamp is kept
    if frozen.any() and len(np.unique(s[~unset])) == 1:  # one stamp for every frame: constant
        why[~unset] = STAMP_CONSTANT
    t = s.copy()
    lat = None  # log - stamp of the latest frame that kept its stamp
    for i in range(len(s)):
        if unset[i]:
            why[i] = STAMP_UNSET
        elif why[i] == STAMP_CONSTANT:
            pass
        elif frozen[i]:
            why[i] = STAMP_FROZEN
        elif lat is not None and g[i] > g[i - 1]:  # a clock to compare with, and the recorder's went forward
            d = int(s[i]) - int(t[i - 1])
            if d < 0:
                why[i] = STAMP_BACKWARDS
            elif d - int(g[i] - g[i - 1]) > jump_ns:
                why[i] = STAMP_JUMPED
        if why[i]:
            t[i] = g[i] - (lat or 0)
        else:
            lat = int(g[i] - s[i])
    kept = np.flatnonzero(why == STAMP_TRUSTED)
    if len(kept) and kept[0] > 0:  # the frames before the first kept stamp: onto its clock
        t[: kept[0]] = g[: kept[0]] - int(g[kept[0]] - s[kept[0]])
    return t, why


def strictly_increasing(t_sorted: np.ndarray) -> tuple[np.ndarray, int]:
    """Sorted times made strictly increasing: a time equal to (or, after a nudge, below) the one
    before it becomes that one + 1 ns, so frames of one time keep their order (the sort's: arrival)
    and none merges with another. Returns the times and how many were moved."""
    t = np.asarray(t_sorted, np.int64)
    if len(t) < 2 or (np.diff(t) > 0).all():
        return t, 0
    k = np.arange(len(t), dtype=np.int64)
    out = np.maximum.accumulate(t - k) + k
    return out, int((out != t).sum())


def count_reordered(stamps_in_arrival_order: np.ndarray) -> int:
    """Messages whose stamp is earlier than the one delivered before it."""
    s = np.asarray(stamps_in_arrival_order, dtype=np.int64)
    return int(np.sum(s[1:] < s[:-1])) if len(s) > 1 else 0


def estimate_offset(cam_log: np.ndarray, cam_stamp: np.ndarray, dev_log: np.ndarray, dev_stamp: np.ndarray) -> int:
    """Device clock minus camera clock, from each stream's median (arrival - stamp).

    Both streams arrive on the recorder's clock; the difference of their medians is the clock offset up
    to the difference of their transport latencies (a few ms).
    """
    if len(cam_log) == 0 or len(dev_log) == 0:
        return 0
    return int(np.median(cam_log - cam_stamp) - np.median(dev_log - dev_stamp))


def tactile_per_frame(frame_t: np.ndarray, tac_t: np.ndarray, tac_v: np.ndarray, mode: str = "window-max",
                      tolerance_ns: int = 50_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Raw tactile per frame and a validity mask.

    ``window-max``: per-sensor maximum over samples in (previous frame, this frame], so a contact
    shorter than a frame interval is not lost; an empty window falls back to ``hold``.
    ``hold``: the latest sample at or before the frame. A frame is valid when its latest sample is
    within ``tolerance_ns``. ``tac_t`` must be sorted; times on the camera clock.
    """
    if mode not in ("window-max", "hold"):
        raise ValueError(f"tactile alignment {mode!r}: expected 'window-max' or 'hold'")
    n, d = len(frame_t), tac_v.shape[1] if tac_v.ndim == 2 else 0
    out = np.zeros((n, d), np.float32)
    if len(tac_t) == 0:
        return out, np.zeros(n, bool)
    last = np.searchsorted(tac_t, frame_t, side="right") - 1  # latest sample at or before the frame
    valid = (last >= 0) & (frame_t - tac_t[np.maximum(last, 0)] <= tolerance_ns)
    out[valid] = tac_v[last[valid]]
    if mode == "window-max":
        first = np.concatenate([[0], last[:-1] + 1])  # first sample after the previous frame
        first = np.maximum(first, 0)
        for k in np.flatnonzero(valid & (last >= first)):
            out[k] = tac_v[first[k] : last[k] + 1].max(axis=0)
    return out, valid


def hold_per_frame(frame_t: np.ndarray, t: np.ndarray, v: np.ndarray, tolerance_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Latest sample at or before each frame (joints), with validity within ``tolerance_ns``."""
    return tactile_per_frame(frame_t, t, v, "hold", tolerance_ns)


def latest_per_frame(frame_t: np.ndarray, t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The latest sample at or before each frame, at any age; a NaN row for a frame before the first
    sample. ``t`` sorted, on the camera clock.

    For commands (actions): a joint-target command holds until the next one, so the command in force
    when a frame is taken is the latest one at or before it -- nearest-before, not nearest (a command
    sent just after a frame was chosen from that frame's observation or a later one, and was not yet
    acting on the frame's state), not interpolated (targets are step functions) and not given up after
    a tolerance (the hand holds its last target)."""
    out = np.full((len(frame_t), v.shape[1] if v.ndim == 2 else 0), np.nan, np.float32)
    if len(t) == 0:
        return out
    last = np.searchsorted(t, frame_t, side="right") - 1
    ok = last >= 0
    out[ok] = v[last[ok]]
    return out


def max_gap(t: np.ndarray) -> int:
    return int(np.max(np.diff(t))) if len(t) > 1 else 0


@dataclass
class FrameAlignment:
    """A session's streams on its camera frames (:func:`align_frames`)."""

    frames: np.ndarray
    """Every camera frame's time, sorted and strictly increasing (frames of one time in arrival order)."""
    order: np.ndarray
    """The arrival index of each frame of ``frames``."""
    nudged: int
    """Frames moved 1 ns after an earlier one of the same time (:func:`strictly_increasing`)."""
    valid: np.ndarray
    """Per frame of ``frames``: a tactile sample within tolerance (every frame, without touch)."""
    raw: np.ndarray | None
    """Raw tactile per frame of ``frames`` (:func:`tactile_per_frame`); None without touch."""
    proprio: np.ndarray | None
    """Joint positions per valid frame; None without joint states."""
    action: np.ndarray | None
    """The command in force at each valid frame (:func:`latest_per_frame`); None without actions."""
    tactile: tuple[np.ndarray, np.ndarray, np.ndarray]
    """The tactile samples in time order: (time on the camera clock, the device's stamp, values)."""
    joints: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    """The joint states in time order, likewise; None without any."""
    sync: SyncStats


def align_frames(camera: tuple[np.ndarray, np.ndarray], camera_has_header: bool,
                 tactile: tuple[np.ndarray, np.ndarray, np.ndarray],
                 joints: tuple[np.ndarray, np.ndarray, np.ndarray | None],
                 actions: tuple[np.ndarray, np.ndarray, np.ndarray | None], touch: bool,
                 clock_offset_ns: int | None, tolerance_ns: int, tactile_align: str) -> FrameAlignment:
    """The streams of one session on its camera frames. Each stream is (stamps, log times, values) in
    arrival order (values None: no such stream); ``camera`` is (frame times from :func:`camera_times`, log
    times). ``touch``: the session has a tactile role (without it every frame is kept, nothing to align to).

    The clock offset (device minus camera) is ``clock_offset_ns`` when given, else estimated from arrival
    times (:func:`estimate_offset`) when the camera has header stamps: the glove's, or without a glove the
    joints'. Actions get their own offset the same way (0 without header stamps)."""
    cam_stamp, cam_log = camera
    tac_stamp, tac_log, tac_v = tactile
    jnt_stamp, jnt_log, jnt_v = joints
    act_stamp, act_log, act_v = actions
    sync = SyncStats()
    sync.messages_reordered = count_reordered(cam_stamp) + count_reordered(tac_stamp) + count_reordered(jnt_stamp)
    if clock_offset_ns is not None:
        sync.clock_offset_ns = clock_offset_ns
    elif camera_has_header and len(tac_stamp):
        sync.clock_offset_ns = estimate_offset(cam_log, cam_stamp, tac_log, tac_stamp)
    elif camera_has_header and not touch and len(jnt_stamp):  # no glove: the joints' own clock, by their arrivals
        sync.clock_offset_ns = estimate_offset(cam_log, cam_stamp, jnt_log, jnt_stamp)
    off = sync.clock_offset_ns

    if len(tac_stamp) > 1 and (np.diff(tac_stamp) < 0).any():  # sort only when needed: a copy of every row
        order = np.argsort(tac_stamp, kind="stable")
        tac_stamp, tac_v = tac_stamp[order], tac_v[order]
    tac_t = tac_stamp - off
    sync.tactile_gap_max_ns = max_gap(tac_t)
    cam_order = np.argsort(cam_stamp, kind="stable")  # by time; frames of one time in arrival order
    frames, nudged = strictly_increasing(cam_stamp[cam_order])  # two frames never merge
    if touch:
        raw, valid = tactile_per_frame(frames, tac_t, tac_v, tactile_align, tolerance_ns)
    else:
        raw, valid = None, np.ones(len(frames), bool)
    sync.frames_dropped_sync = int((~valid).sum())
    proprio, joint_rows = None, None
    if jnt_v is not None and len(jnt_v):
        jo = np.argsort(jnt_stamp, kind="stable")
        jnt_dev = jnt_stamp[jo]
        jnt_t, jnt_v = jnt_dev - off, jnt_v[jo]
        proprio, _ = hold_per_frame(frames, jnt_t, jnt_v, tolerance_ns)
        proprio = proprio[valid]
        joint_rows = (jnt_t, jnt_dev, jnt_v)
    action = None
    if act_v is not None and len(act_v):
        act_off = estimate_offset(cam_log, cam_stamp, act_log, act_stamp) if camera_has_header else 0
        ao = np.argsort(act_stamp, kind="stable")
        action = latest_per_frame(frames, act_stamp[ao] - act_off, act_v[ao])[valid]
    return FrameAlignment(frames, cam_order, nudged, valid, raw, proprio, action, (tac_t, tac_stamp, tac_v),
                          joint_rows, sync)
