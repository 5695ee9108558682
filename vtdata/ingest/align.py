"""Align multi-rate streams on camera frames: clock offset, tactile per frame, sync statistics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SyncStats:
    clock_offset_ns: int = 0
    tactile_gap_max_ns: int = 0
    frames_dropped_sync: int = 0
    messages_reordered: int = 0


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
