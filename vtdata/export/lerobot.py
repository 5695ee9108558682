"""``vtdata export STORE --format lerobot --out DIR``: a store as a LeRobot dataset v3.0.

One episode per session, its task the session's. The camera as LeRobot image features holding the
stored JPEG bytes (nothing re-encoded), or with ``video=True`` one MP4 per episode (MPEG-4 Part 2,
:data:`~vtdata.export.lerobot_format.VIDEO_CODEC`, decoded by the FFmpeg-based readers LeRobot uses).
Frames sit on LeRobot's 1/fps grid (``timestamp = frame_index / fps``, fps the median frame rate); the
true camera time is the ``time_ns`` feature. Features (those every exported frame has):

- ``observation.image``; ``observation.state`` (joints, ``proprio``); ``observation.tactile`` (the
  frame's contact events as 0/1), ``observation.tactile_raw`` (the raw values aligned to the frame), and
  ``observation.tactile_window`` (K, sensors): the K most recent raw samples of the full-rate stream at or
  before the frame (K: the most samples between two frames of a session, so every sample up to the last
  frame lies in some window; rows before the first sample are NaN) with ``observation.tactile_window_dt`` (K) their times before the frame in seconds;
- ``observation.environment_state`` (a simulator's privileged state, ``state``), ``observation.h_ipl``;
- ``action`` (DAgger rounds: the expert's label; sim rollouts: the action applied), ``next.reward``,
  ``next.done``, ``time_ns``.

The dataset is written under a temporary name beside ``--out`` and renamed into place: an interrupted
export leaves nothing under the final name. ``meta/info.json`` carries a ``vtdex`` key (store, layout,
session ids) that ``vtdata import-lerobot`` reads back; LeRobot ignores it.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from vtdata.export import lerobot_format as fmt
from vtdata.export.errors import ExportError
from vtdata.jsonio import write_json
from vtdata.layout import store_layout_of
from vtdata.store.copy import session_parts
from vtdata.store.manifest import load_manifest
from vtdata.store.remote import store_root

EPISODE_FIELDS = ("session_id", "split", "kind", "subject", "object", "world")
"""Session fields kept per episode (``vtdex/<field>`` columns of the episodes table) for import-lerobot."""
STAT_SAMPLES = 100  # decoded pictures per episode for the image statistics (LeRobot samples too)


def export_lerobot(store, out, sessions: Sequence[str] | None = None, video: bool = False,
                   repo_id: str | None = None, progress=print) -> list[str]:
    """Write the LeRobot dataset; returns the report's lines (``progress`` gets one line per episode)."""
    root = store_root(store)
    doc = load_manifest(root)
    if doc is None:
        raise ExportError(f"{root}: not a vtdex store (no manifest.json)")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ExportError(f"{out}: exists and is not an empty folder; export into a new one")
    import vtdata

    ds = vtdata.open(root)
    chosen = list(sessions or doc["sessions"])
    unknown = [s for s in chosen if s not in set(doc["sessions"])]
    if unknown:
        raise ExportError(f"{root}: no session {unknown[0]} in this store (`vtdata info` lists them)")
    if not chosen:
        raise ExportError(f"{root}: the store holds no session to export")
    frames = ds.frames(pandas=True)
    frames = frames[frames.session_id.isin(chosen)]
    layout = store_layout_of(doc)
    plan = _plan(frames, ds.sessions.loc[chosen], layout, doc, _window(ds, frames, chosen) if len(layout) else 0)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        _write(root, doc, chosen, plan, tmp, video, progress)
        write_json(tmp / fmt.INFO, _info(plan, chosen, video, doc, root), indent=4)
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    ds.close()
    return [f"{out}: LeRobot dataset {fmt.CODEBASE_VERSION}, {len(chosen)} episode(s), {plan['total']} frames at "
            f"{plan['fps']} fps, features: {', '.join(k for k in plan['features'] if k not in fmt.DEFAULT_FEATURES)}"
            + (f" ({fmt.VIDEO_CODEC} video)" if video else ""),
            *([f"{out}: left out (not in every frame): {', '.join(plan['missing'])}"] if plan["missing"] else [])]


# -- what is exported ----------------------------------------------------------------------------------
def _window(ds, frames: pd.DataFrame, chosen: list[str]) -> int:
    """K of ``observation.tactile_window``: the most tactile samples between two frames of a session (and
    at least those up to its first frame's), so that consecutive windows leave no sample out."""
    k = 0
    for sid in chosen:
        try:
            times, _ = ds.stream(sid, "tactile")
        except KeyError:  # a store without full-rate streams (written by a program: DAgger rounds)
            return 0
        if not len(times):
            continue
        t_ns = np.sort(frames.timestamp_ns[frames.session_id == sid].to_numpy())
        ends = np.searchsorted(np.sort(times), t_ns, side="right")
        k = max(k, int(np.diff(ends, prepend=0).max(initial=0)))
    return k


def _plan(frames: pd.DataFrame, sessions: pd.DataFrame, layout, doc: dict, window: int) -> dict:
    """fps, features and the columns they come from."""
    steps = np.concatenate([np.diff(g.timestamp_ns.to_numpy()) for _, g in frames.groupby("session_id") if len(g) > 1]
                           or [np.array([33_333_333])])
    fps = max(1, int(round(1e9 / float(np.median(steps)))))
    h, w = doc.get("image_size") or (int(sessions.image_height.iloc[0]), int(sessions.image_width.iloc[0]))
    features = {fmt.IMAGE_KEY: {"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]}}
    missing = []

    def vector(key: str, column: str, names=None) -> None:
        values = frames[column]
        if len(values) and values.notna().all() and values.map(len).nunique() == 1:
            n = len(values.iloc[0])
            features[key] = {"dtype": "float32", "shape": [n], "names": names if names and len(names) == n else None}
        else:
            missing.append(f"{key} ({column})")

    vector("observation.state", "proprio")
    if len(layout):
        vector("observation.tactile", "tactile", layout.names)
        vector("observation.tactile_raw", "tactile_raw", layout.names)
        if window:
            features["observation.tactile_window"] = {"dtype": "float32", "shape": [window, len(layout)],
                                                      "names": ["sample", *layout.names]}
            features["observation.tactile_window_dt"] = {"dtype": "float32", "shape": [window], "names": None}
    vector("observation.environment_state", "state")  # LeRobot's name for a simulator's privileged state
    vector("observation.h_ipl", "h_ipl")
    label = "expert_action" if frames["expert_action"].notna().all() and len(frames) else "action"
    vector("action", label)
    for key, column, dtype in (("next.reward", "reward", "float32"), ("next.done", "is_last", "bool")):
        if len(frames) and frames[column].notna().all():
            features[key] = {"dtype": dtype, "shape": [1], "names": None}
        else:
            missing.append(f"{key} ({column})")
    features["time_ns"] = {"dtype": "int64", "shape": [1], "names": None}
    features.update(fmt.DEFAULT_FEATURES)
    return {"fps": fps, "features": features, "missing": missing, "label": label, "window": window,
            "total": len(frames), "tasks": sorted({_task(t) for t in sessions.task}), "layout": layout}


def _task(task) -> str:
    return task if isinstance(task, str) and task else "unknown"


# -- writing ---------------------------------------------------------------------------------------------
def _write(root, doc: dict, chosen: list[str], plan: dict, tmp: Path, video: bool, progress) -> None:
    features = plan["features"]
    columns = [k for k in features if not (video and k == fmt.IMAGE_KEY)]
    if video:
        features[fmt.IMAGE_KEY] = dict(features[fmt.IMAGE_KEY], dtype="video", info=_video_info(plan))
    schema = pa.schema([(k, fmt.arrow_type(features[k])) for k in columns])
    tasks = {t: i for i, t in enumerate(plan["tasks"])}
    episodes, all_values, pictures = [], {k: [] for k in columns if k != fmt.IMAGE_KEY}, []
    data_file, writer, writer_path, index = 0, None, None, 0
    try:
        for ep, sid in enumerate(chosen):
            record, frames, streams = session_parts(root, sid, doc=doc)
            rows, jpegs = _episode_rows(record, list(frames), streams, plan, ep, index, tasks)
            n = len(jpegs)
            if writer is not None and writer_path.stat().st_size > fmt.DATA_FILE_MB << 20:
                writer.close()
                writer, data_file = None, data_file + 1
            if writer is None:
                writer_path = tmp / fmt.DATA_PATH.format(**fmt.chunk_file(data_file))
                writer_path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(writer_path, schema, compression="snappy")
            if not video:
                rows[fmt.IMAGE_KEY] = [{"bytes": j, "path": None} for j in jpegs]
            writer.write_table(pa.table({k: pa.array(rows[k], type=schema.field(k).type) for k in columns}, schema=schema))
            sample = _decoded(jpegs, STAT_SAMPLES)
            pictures.append(sample)
            entry = {"episode_index": ep, "tasks": [_task(record.task)], "length": n,
                     "data/chunk_index": fmt.chunk_file(data_file)["chunk_index"],
                     "data/file_index": fmt.chunk_file(data_file)["file_index"],
                     "dataset_from_index": index, "dataset_to_index": index + n,
                     "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                     **{f"vtdex/{k}": getattr(record, k) for k in EPISODE_FIELDS}}
            if video:
                entry.update(_write_video(tmp, ep, jpegs, plan["fps"]))
            for k, values in rows.items():
                if k in all_values:
                    all_values[k].append(np.asarray(values, dtype=np.float64))
            entry.update({f"stats/{k}/{s}": v for k, st in _stats(rows, all_values, sample).items() for s, v in st.items()})
            episodes.append(entry)
            index += n
            progress(f"  episode {ep}: session {sid}, {n} frames, task {_task(record.task)}")
    finally:
        if writer is not None:
            writer.close()
    path = tmp / fmt.EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(episodes).to_parquet(path, index=False)
    pd.DataFrame({"task_index": list(tasks.values())}, index=pd.Index(list(tasks), name=None)).to_parquet(tmp / fmt.TASKS)
    stats = {k: fmt.feature_stats(np.concatenate(v), keepdims=np.concatenate(v).ndim == 1) for k, v in all_values.items() if v}
    stats[fmt.IMAGE_KEY] = fmt.image_stats(np.concatenate(pictures))
    write_json(tmp / fmt.STATS, stats, indent=4)


def _stats(rows: dict, all_values: dict, sample: np.ndarray) -> dict:
    """One episode's statistics (the episodes table's ``stats/...`` columns)."""
    out = {k: fmt.feature_stats(np.asarray(rows[k], dtype=np.float64), keepdims=np.asarray(rows[k]).ndim == 1)
           for k in all_values}
    out[fmt.IMAGE_KEY] = fmt.image_stats(sample)
    return out


def _episode_rows(record, frames: list, streams: pa.Table, plan: dict, ep: int, start: int, tasks: dict):
    feats, fps = plan["features"], plan["fps"]
    n = len(frames)
    t_ns = np.array([f.row["timestamp_ns"] for f in frames], dtype=np.int64)
    rows = {"timestamp": (np.arange(n) / fps).astype(np.float32).tolist(), "frame_index": list(range(n)),
            "episode_index": [ep] * n, "index": list(range(start, start + n)),
            "task_index": [tasks[_task(record.task)]] * n, "time_ns": t_ns.tolist()}
    sources = {"observation.state": "proprio", "observation.tactile": "tactile", "observation.tactile_raw": "tactile_raw",
               "observation.environment_state": "state", "observation.h_ipl": "h_ipl",
               "action": plan["label"], "next.reward": "reward", "next.done": "is_last"}
    for key, column in sources.items():
        if key in feats:
            values = [f.row[column] for f in frames]
            rows[key] = [[float(x) for x in v] for v in values] if feats[key]["shape"] != [1] else values
    if plan["window"]:
        rows["observation.tactile_window"], rows["observation.tactile_window_dt"] = _windows(streams, t_ns, plan)
    return rows, [f.members["jpg"] for f in frames]


def _windows(streams: pa.Table, t_ns: np.ndarray, plan: dict) -> tuple[list, list]:
    """Per frame the K most recent tactile samples at or before it (NaN-padded) and their age in seconds."""
    k, width = plan["window"], len(plan["layout"])
    tac = streams.filter(pc.equal(streams["stream"], "tactile")) if streams.num_rows else streams
    times = tac["timestamp_ns"].to_numpy() if tac.num_rows else np.zeros(0, np.int64)
    values = np.array(tac["values"].to_pylist(), dtype=np.float32).reshape(-1, width) if tac.num_rows else np.zeros((0, width))
    order = np.argsort(times, kind="stable")
    times, values = times[order], values[order]
    ends = np.searchsorted(times, t_ns, side="right")
    win, dt = np.full((len(t_ns), k, width), np.nan, np.float32), np.full((len(t_ns), k), np.nan, np.float32)
    for i, end in enumerate(ends):
        got = values[max(0, end - k):end]
        if len(got):
            win[i, k - len(got):] = got
            dt[i, k - len(got):] = (t_ns[i] - times[max(0, end - k):end]) / 1e9
    return win.tolist(), dt.tolist()


def _decoded(jpegs: list[bytes], limit: int) -> np.ndarray:
    from vtdata.images import decode_rgb

    picks = np.linspace(0, len(jpegs) - 1, min(limit, len(jpegs))).round().astype(int) if jpegs else []
    return np.stack([decode_rgb(jpegs[i]) for i in sorted(set(picks))])


def _video_info(plan: dict) -> dict:
    h, w, _ = plan["features"][fmt.IMAGE_KEY]["shape"]
    return {"video.height": h, "video.width": w, "video.codec": fmt.VIDEO_CODEC, "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False, "video.fps": plan["fps"], "video.channels": 3, "has_audio": False}


def _write_video(tmp: Path, ep: int, jpegs: list[bytes], fps: int) -> dict:
    import cv2

    from vtdata.images import decode_rgb

    key = fmt.IMAGE_KEY
    path = tmp / fmt.VIDEO_PATH.format(video_key=key, **fmt.chunk_file(ep))
    path.parent.mkdir(parents=True, exist_ok=True)
    first = decode_rgb(jpegs[0])
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (first.shape[1], first.shape[0]))
    if not out.isOpened():
        raise ExportError(f"{path}: OpenCV cannot write MPEG-4 video here (its FFmpeg lacks the mp4v encoder)")
    out.set(cv2.VIDEOWRITER_PROP_QUALITY, 95)
    for jpg in jpegs:
        out.write(cv2.cvtColor(decode_rgb(jpg), cv2.COLOR_RGB2BGR))
    out.release()
    where = fmt.chunk_file(ep)
    return {f"videos/{key}/chunk_index": where["chunk_index"], f"videos/{key}/file_index": where["file_index"],
            f"videos/{key}/from_timestamp": 0.0, f"videos/{key}/to_timestamp": len(jpegs) / fps}


def _info(plan: dict, chosen: list[str], video: bool, doc: dict, root) -> dict:
    features = plan["features"]
    return {"codebase_version": fmt.CODEBASE_VERSION, "robot_type": None,
            "total_episodes": len(chosen), "total_frames": plan["total"], "total_tasks": len(plan["tasks"]),
            "chunks_size": fmt.CHUNKS_SIZE, "data_files_size_in_mb": fmt.DATA_FILE_MB, "video_files_size_in_mb": 200,
            "fps": plan["fps"], "splits": {"train": f"0:{len(chosen)}"}, "data_path": fmt.DATA_PATH,
            "video_path": fmt.VIDEO_PATH if video else None, "features": features,
            "vtdex": {"store": str(root), "schema_version": doc["schema_version"], "layout": doc["layout"],
                      "layout_doc": doc.get("layout_doc"), "sessions": chosen,
                      "action_from": plan["label"] if "action" in features else None}}
