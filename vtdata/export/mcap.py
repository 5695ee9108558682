"""``vtdata export STORE --format mcap --out DIR``: one MCAP per session, ``DIR/<session_id>.mcap``, that
Foxglove opens and ``vtdata ingest DIR`` reads back with its default profile (``glove-ros2``).

Each file is written the way ``vtdata synth --format mcap`` writes one, through the same writer
(:class:`vtdata.recording.RecordingWriter`: mcap's ``Writer`` with zstd chunks and the ``ros2`` profile, ROS 2
CDR messages serialised by the rosbags type store, their ``ros2msg`` schemas embedded), on the glove-ros2 topics:

- the frames' stored JPEGs, copied (not re-encoded), as ``sensor_msgs/msg/CompressedImage`` at the frame times;
- the full-rate streams: tactile (raw values, ``vtdex_msgs/msg/Tactile`` with the session's layout) and joints
  (``sensor_msgs/msg/JointState``, positions), each at its device's own stamps; a session stored without a
  full-rate stream gets the frames' values (``tactile_raw``, ``proprio``) at the frame times instead;
- the stored segmentation PNGs, copied, as CompressedImage (format png); the frames' actions as JointState on
  ``/hand/action``; ``sessions.camera_info`` as ``sensor_msgs/msg/CameraInfo``;
- the session info as one JSON ``std_msgs/msg/String``: kind, task, subject, object, world (the columns ingest
  reads back), layout, seed, success, round, split and where the session came from (``vtdata_export``).

Log times are the camera-clock times (all moved by one constant when one is negative: MCAP's are unsigned),
header stamps the devices' own, so ingest's clock-offset estimate (median of log time minus stamp per stream)
gives back the stored offset exactly and every sample lands on its stored camera-clock time. Nothing is
hand-written: the masks go through :meth:`RecordingWriter.message` only because ``segmentation()`` encodes
labels, and the stored PNG is copied instead. A file is written under a temporary name and renamed into place.
What does not carry over: docs/interop.md.
"""

from __future__ import annotations

import heapq
import json
import os
from pathlib import Path

import numpy as np

from vtdata.export.errors import ExportError

REPRODUCED = frozenset({"jpg", "mask.png", "json", "tactile.npy", "tactile_raw.npy", "proprio.npy"})
"""Shard members that the MCAP carries or that ingest makes again from what it carries."""
LEFT_OUT_COLUMNS = ("expert_action", "reward", "episode_step", "is_first", "is_last", "is_terminal", "state", "h_ipl")
"""Frames columns with no topic in the glove-ros2 profile (simulated and DAgger data)."""
CAMERA, TACTILE, JOINTS = 0, 1, 2


def export_mcap(store, out, sessions=None) -> list[str]:
    """Write the sessions of ``store`` (a folder or URL; ``sessions``: these ids only) to ``out``, one MCAP
    each; the report's lines (one per session, then a summary). :class:`ExportError` in one line when the
    store, ``--out`` or a ``--session`` is refused (then nothing is written)."""
    from tqdm import tqdm

    import vtdata
    from vtdata.dataset import StoreError
    from vtdata.names import BadName, check_session_id
    from vtdata.store.manifest import ManifestError
    from vtdata.store.remote import is_url

    if is_url(str(out)):
        raise ExportError(f"--out {out}: a local folder is needed (the MCAP files are written here)")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out}: not a folder")
    if out.is_dir() and (held := sorted(p.name for p in out.iterdir())):
        raise ExportError(f"--out {out}: holds {len(held)} file(s) ({held[0]}{', ...' if len(held) > 1 else ''}); "
                          "give a new or empty folder")
    try:
        st = vtdata.open(store).stores[0]
        stored = list(st.manifest["sessions"])
        wanted = stored if sessions is None else list(dict.fromkeys(sessions))
        for sid in wanted:
            check_session_id(sid, "--session" if sessions is not None else f"{st.root}: manifest")
            if sid not in stored:
                raise ExportError(f"--session {sid}: no such session in {st.root} ({len(stored)} sessions; "
                                  f"`vtdata info {st.root}` lists them)")
    except (StoreError, ManifestError, BadName) as exc:
        raise ExportError(str(exc)) from None
    if not wanted:
        raise ExportError(f"{st.root}: the store holds no sessions; nothing to export")
    out.mkdir(parents=True, exist_ok=True)
    lines, frames = [], 0
    for sid in tqdm(wanted, desc="export", unit="session", disable=None):
        path, line, n = _export_session(st.root, st.manifest, sid, out)
        lines.append(f"{path}: {line}")
        frames += n
    lines.append(f"{len(wanted)} sessions, {frames} frames -> {out} (one MCAP per session; `vtdata ingest {out}` "
                 "reads them back)")
    return lines


def _export_session(root, doc: dict, sid: str, out: Path) -> tuple[Path, str, int]:
    """One session into ``out/<sid>.mcap`` by way of a temporary name; (path, report line, frames)."""
    from vtdata.recording import RecordingWriter
    from vtdata.store.copy import session_parts

    try:
        record, frames, streams = session_parts(root, sid, doc)
    except ValueError as exc:
        raise ExportError(str(exc)) from None
    final = out / f"{sid}.mcap"  # sid: checked against the contract's pattern (16 hex digits)
    tmp = out / f".{sid}.mcap.tmp-{os.getpid()}"
    try:
        with RecordingWriter(tmp, "mcap") as rec:
            got = _write_session(rec, record, frames, streams, f"{root}: session {sid}")
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        frames.close()
    return final, got[0], got[1]


def _stream(streams, name: str, where: str):
    """``(camera-clock times, device stamps, values (n, width) float32)`` of one full-rate stream in time order;
    None when the session has none."""
    import pyarrow.compute as pc

    t = streams.filter(pc.equal(streams["stream"], name)).sort_by("timestamp_ns")
    if t.num_rows == 0:
        return None
    lists = t["values"].combine_chunks()
    lengths = pc.list_value_length(lists)
    lo, hi = pc.min_max(lengths).values()
    if lo.as_py() != hi.as_py():
        raise ExportError(f"{where}: streams.values of the {name} stream hold {lo} to {hi} values; one width expected")
    values = lists.flatten().to_numpy(zero_copy_only=False).astype(np.float32, copy=False).reshape(t.num_rows, -1)
    return t["timestamp_ns"].to_numpy(), t["stamp_ns"].to_numpy(), values


def session_info(record) -> dict:
    """The session info of an exported session: what ingest reads back and what it keeps beside it."""
    info = {k: getattr(record, k) for k in ("kind", "task", "subject", "object", "world", "layout", "seed",
                                               "success", "round", "split")}
    info["generator"] = "vtdata.export"
    info["vtdata_export"] = {"session_id": record.session_id, "source_path": record.source_path,
                             "source_format": record.source_format}
    return info


def _names(prefix: str, n: int) -> list[str]:
    return [f"{prefix}_{i:02d}" for i in range(n)]


def _write_session(rec, record, frames, streams, where: str) -> tuple[str, int]:
    """Every message of one session, merged in log-time order; (the report line's counts, frames)."""
    from vtdata import rosmsg

    tac, jnt = _stream(streams, "tactile", where), _stream(streams, "joints", where)
    lowest = min([int(record.start_ns)] + [int(s[0][0]) for s in (tac, jnt) if s is not None])
    shift = max(0, -lowest)  # MCAP log times are unsigned: every one moved alike keeps the offset estimate
    rec.session_info(session_info(record), stamp_ns=lowest + shift)
    if record.camera_info:
        try:
            cam = json.loads(record.camera_info)
            rec.camera_info(lowest + shift, int(cam["width"]), int(cam["height"]), cam["k"])
        except (KeyError, TypeError, ValueError):
            raise ExportError(f"{where}: sessions.camera_info is not {{width, height, k: 9 numbers}}") from None

    def frame_events():
        for f in frames:
            yield int(f.row["timestamp_ns"]) + shift, CAMERA, f

    def stream_events(kind, s):
        for t, stamp, v in zip(s[0].tolist(), s[1].tolist(), s[2]):
            yield t + shift, kind, (stamp, v)

    events = [frame_events()] + [stream_events(k, s) for k, s in ((TACTILE, tac), (JOINTS, jnt)) if s is not None]
    seg_topic = rec.profile.topic("segmentation")
    image_cls = rec.types["sensor_msgs/msg/CompressedImage"]
    n = {"frames": 0, "no image": 0, "masks": 0, "actions": 0, "tactile": 0, "joints": 0}
    left_out: dict[str, int] = {}
    for log, kind, item in heapq.merge(*events, key=lambda e: e[0]):
        if log < 0:
            raise ExportError(f"{where}: a frame's time ({log - shift} ns) is before sessions.start_ns")
        if kind == TACTILE:
            rec.tactile(item[0], item[1], log_ns=log, layout=record.layout)
            n["tactile"] += 1
            continue
        if kind == JOINTS:
            rec.joints(item[0], _names("joint", len(item[1])), item[1], np.zeros(0), log_ns=log)
            n["joints"] += 1
            continue
        row, members, ts = item.row, item.members, log - shift
        n["frames"] += 1
        if members.get("jpg"):
            rec.image(ts, members["jpg"], log_ns=log)
        else:
            n["no image"] += 1
        if mask := members.get("mask.png"):
            msg = image_cls(header=rosmsg.header(ts, "camera"), format="png", data=np.frombuffer(mask, np.uint8))
            rec.message(seg_topic, "sensor_msgs/msg/CompressedImage", msg, log)
            n["masks"] += 1
        if row.get("action") is not None:
            rec.actions(ts, _names("action", len(row["action"])), np.asarray(row["action"], np.float32), log_ns=log)
            n["actions"] += 1
        if tac is None and row.get("tactile_raw") is not None:  # no full-rate stream: the frame's own values
            rec.tactile(ts, np.asarray(row["tactile_raw"], np.float32), log_ns=log, layout=record.layout)
            n["tactile"] += 1
        if jnt is None and row.get("proprio") is not None:
            rec.joints(ts, _names("joint", len(row["proprio"])), np.asarray(row["proprio"]), np.zeros(0), log_ns=log)
            n["joints"] += 1
        for name in [m for m in members if m not in REPRODUCED] + [c for c in LEFT_OUT_COLUMNS if row.get(c) is not None]:
            left_out[name] = left_out.get(name, 0) + 1
    line = ", ".join(f"{v} {k}" for k, v in n.items() if v or k in ("frames", "tactile", "joints"))
    if tac is None and n["tactile"]:
        line += " (tactile at the frames: the store has no full-rate stream)"
    if left_out:
        line += "; left out: " + ", ".join(f"{k} ({v})" for k, v in sorted(left_out.items()))
    return line, n["frames"]
