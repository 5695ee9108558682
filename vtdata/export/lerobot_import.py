"""``vtdata import-lerobot DIR --out STORE``: a LeRobot dataset v3.0 into a store, so that V models
pretrain on LeRobot data and an export comes back.

One session per episode. The camera (``observation.image``, else the first image or video feature) as
the store's JPEGs: an image feature's JPEG bytes are kept as they are when they already have the store's
size, other pictures (PNG, other sizes, MP4 frames decoded with OpenCV) are fitted (center crop) and
encoded. ``observation.state`` becomes the joints (``proprio``), ``action`` the action (or the expert's
label, when a vtdex export says it was one), ``next.reward`` / ``next.done`` the reward and the last-frame
flag. With ``observation.tactile`` and a tactile layout (the one a vtdex export names, or a built-in one
whose sensor names the feature lists) the store takes that layout: the contact events, the raw values
and, from ``observation.tactile_window``, the full-rate stream; otherwise the store is of layout ``none``.
Frame times are ``time_ns`` when the dataset has it, else ``timestamp``. Session ids are a vtdex export's
own, else derived from the dataset's content (a second import of the same dataset adds nothing).
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from vtdata.export import lerobot_format as fmt
from vtdata.export.errors import ExportError, report
from vtdata.images import ImageFitter, jpeg_bytes, jpeg_size
from vtdata.ingest.frames import Aligned, make_frame, streams_table
from vtdata.layout import Layout, layout_from_doc, load_layout
from vtdata.readers.records import Image
from vtdata.store.record import SessionRecord
from vtdata.store.split import split_for
from vtdata.store.writer import Writer
from vtdata.tasks import task_info, task_names

MAX_META_BYTES = 64 << 20  # meta/info.json and the stats: read only below this size
JPEG_QUALITY = 90


def import_lerobot(src, out, image_size: int | None = None, val_fraction: float = 0.0, split_seed: int = 0,
                   progress=print) -> list[str]:
    """Import the dataset at ``src`` into the store ``out`` (created or appended to); the report's lines."""
    src = Path(src)
    info = _info(src)
    features = info["features"]
    camera = _camera(features, src)
    vtdex = info.get("vtdex") or {}
    layout = _layout(features, vtdex)
    episodes = _episodes(src)
    size = image_size or _square(features[camera]["shape"], src, camera)
    fitter = ImageFitter(size, "center")
    tasks = _tasks(src)
    added, present = 0, 0
    with Writer(out, image_size=(size, size), layout=layout.id, layout_doc=vtdex.get("layout_doc"),
                created_by="vtdata import-lerobot") as writer:
        for ep in episodes.to_dict("records"):
            sid = ep.get("vtdex/session_id") or _session_id(src, ep)
            if writer.has_session(sid):
                present += 1
                continue
            rows = _episode_rows(src, info, ep)
            pictures = _pictures(src, info, camera, ep, rows, fitter, size)
            record, frames, streams = _session(sid, ep, rows, pictures, features, layout, vtdex, tasks, size,
                                               split_for(sid, split_seed, val_fraction), src)
            n = writer.add_session(record, frames, streams)
            added += 1
            progress(f"  episode {ep['episode_index']}: session {sid}, {n} frames")
    return [f"{out}: {added} episode(s) imported from {src}, {present} already present; layout {layout.id}, "
            f"{size}x{size} images"]


# -- the dataset's metadata ---------------------------------------------------------------------------------
def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise ExportError(f"{path}: missing; not a LeRobot dataset v3.0 (expected meta/info.json)")
    if path.stat().st_size > MAX_META_BYTES:
        raise ExportError(f"{path}: {path.stat().st_size} bytes, more than a dataset's metadata ({MAX_META_BYTES}); "
                          "refused unread")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ExportError(f"{path}: not JSON ({exc})") from None


def _info(src: Path) -> dict:
    info = _read_json(src / fmt.INFO)
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3."):
        raise ExportError(f"{src / fmt.INFO}: codebase_version {version!r}; only LeRobot datasets v3.x are read "
                          "(LeRobot converts older ones: lerobot.datasets.v30)")
    if not isinstance(info.get("features"), dict) or not isinstance(info.get("fps"), (int, float)) or info["fps"] <= 0:
        raise ExportError(f"{src / fmt.INFO}: expected 'features' (an object) and a positive 'fps'")
    return info


def _camera(features: dict, src: Path) -> str:
    cams = [k for k, f in features.items() if f.get("dtype") in ("image", "video")]
    if not cams:
        raise ExportError(f"{src / fmt.INFO}: no image or video feature; a store needs a camera")
    return fmt.IMAGE_KEY if fmt.IMAGE_KEY in cams else cams[0]


def _square(shape, src: Path, camera: str) -> int:
    h, w = int(shape[0]), int(shape[1])
    if h != w:
        return min(h, w)  # center crop
    return h


def _layout(features: dict, vtdex: dict) -> Layout:
    """The export's layout; else a built-in layout whose names the tactile feature lists; else none."""
    if "observation.tactile" not in features:
        return load_layout("none")
    if vtdex.get("layout_doc"):
        return layout_from_doc(vtdex["layout_doc"], "meta/info.json vtdex.layout_doc")
    if vtdex.get("layout"):
        return load_layout(vtdex["layout"])
    names = features["observation.tactile"].get("names")
    for candidate in ("glove20",):
        layout = load_layout(candidate)
        if names == layout.names:
            return layout
    return load_layout("none")


def _episodes(src: Path) -> pd.DataFrame:
    files = sorted((src / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise ExportError(f"{src}: no meta/episodes/chunk-*/file-*.parquet; not a LeRobot dataset v3.0")
    cols = [c for c in pq.read_schema(files[0]).names if not c.startswith("stats/")]
    return pd.concat([pq.read_table(f, columns=cols).to_pandas() for f in files]).sort_values("episode_index")


def _tasks(src: Path) -> dict[int, str]:
    path = src / fmt.TASKS
    if not path.is_file():
        return {}
    frame = pd.read_parquet(path)
    return {int(i): str(t) for t, i in zip(frame.index, frame["task_index"])}


def _session_id(src: Path, ep: dict) -> str:
    data = src / fmt.DATA_PATH.format(chunk_index=int(ep["data/chunk_index"]), file_index=int(ep["data/file_index"]))
    h = hashlib.sha256(f"lerobot:{ep['episode_index']}:{ep['dataset_from_index']}:{ep['dataset_to_index']}".encode())
    with open(data, "rb") as fh:
        while block := fh.read(1 << 20):
            h.update(block)
    return h.hexdigest()[:16]


# -- one episode ----------------------------------------------------------------------------------------------
def _episode_rows(src: Path, info: dict, ep: dict) -> pd.DataFrame:
    path = src / info["data_path"].format(chunk_index=int(ep["data/chunk_index"]), file_index=int(ep["data/file_index"]))
    table = pq.read_table(path, filters=[("episode_index", "==", int(ep["episode_index"]))])
    rows = table.to_pandas().sort_values("frame_index")
    if not len(rows):
        raise ExportError(f"{path}: no rows of episode {ep['episode_index']}")
    return rows


def _pictures(src: Path, info: dict, camera: str, ep: dict, rows: pd.DataFrame, fitter: ImageFitter,
              size: int) -> list[bytes]:
    if info["features"][camera]["dtype"] == "image":
        out = []
        for cell in rows[camera]:
            data = cell["bytes"] if isinstance(cell, dict) else None
            if not data:
                raise ExportError(f"{src}: episode {ep['episode_index']}: {camera} holds a path, not the picture's bytes")
            kind = "jpeg" if data[:2] == b"\xff\xd8" else "png"
            if kind == "jpeg" and jpeg_size(data) == (size, size):
                out.append(bytes(data))  # already the store's picture: kept byte for byte
            else:
                out.append(jpeg_bytes(fitter(Image(kind, bytes(data))), JPEG_QUALITY))
        return out
    return _video_pictures(src, info, camera, ep, rows, fitter)


def _video_pictures(src: Path, info: dict, camera: str, ep: dict, rows: pd.DataFrame, fitter: ImageFitter) -> list[bytes]:
    import cv2

    path = src / info["video_path"].format(video_key=camera, chunk_index=int(ep[f"videos/{camera}/chunk_index"]),
                                           file_index=int(ep[f"videos/{camera}/file_index"]))
    start = float(ep[f"videos/{camera}/from_timestamp"])
    wanted = [start + float(t) for t in rows["timestamp"]]
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ExportError(f"{path}: OpenCV cannot open this video")
    found: dict[int, bytes] = {}
    half = 0.5 / float(info["fps"])
    i = 0
    try:
        while len(found) < len(wanted):
            ok, frame = cap.read()
            if not ok:
                break
            t = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            while i < len(wanted) and wanted[i] < t - half:
                i += 1  # a frame the video does not hold
            if i < len(wanted) and abs(wanted[i] - t) <= half:
                found[i] = jpeg_bytes(fitter.fit(frame), JPEG_QUALITY)
                i += 1
    finally:
        cap.release()
    if len(found) != len(wanted):
        raise ExportError(f"{path}: {len(found)} of the episode's {len(wanted)} frames found in the video")
    return [found[k] for k in range(len(wanted))]


def _session(sid, ep, rows, pictures, features, layout, vtdex, tasks, size, split, src):
    n = len(rows)
    t_ns = rows["time_ns"].to_numpy(np.int64) if "time_ns" in rows else np.round(rows["timestamp"].to_numpy() * 1e9).astype(np.int64)

    def column(key):
        return np.stack(rows[key].map(np.asarray).to_numpy()).astype(np.float32) if key in rows else None

    tactile = column("observation.tactile") if len(layout) else None
    raw = column("observation.tactile_raw") if len(layout) else None
    if raw is None and tactile is not None:
        raw = tactile
    aligned = Aligned(t_ns, raw, None if tactile is None else (tactile > 0.5).astype(np.uint8), column("observation.state"))
    task = tasks.get(int(rows["task_index"].iloc[0])) if "task_index" in rows else None
    task_id = task_info(task).id if task in task_names() else None
    label = "expert_action" if vtdex.get("action_from") == "expert_action" else "action"
    action, reward, done = column("action"), rows.get("next.reward"), rows.get("next.done")
    extra = {key: column(key) for key in ("observation.environment_state", "observation.h_ipl")}

    def frames():
        for i in range(n):
            frame = make_frame(aligned, i, i, sid, task_id, pictures[i])
            if action is not None:
                frame.row[label] = action[i].tolist()
            if reward is not None:
                frame.row["reward"] = float(reward.iloc[i])
            if done is not None:
                frame.row["is_last"] = bool(done.iloc[i])
            for key, column in (("observation.environment_state", "state"), ("observation.h_ipl", "h_ipl")):
                if extra[key] is not None:
                    frame.row[column] = extra[key][i].tolist()
            yield frame

    streams = _streams(sid, rows, t_ns, len(layout)) if len(layout) else None
    kind = ep.get("vtdex/kind") or "robot"
    record = SessionRecord.written(
        session_id=sid, kind=kind, source_path=str(src), source_format="lerobot", profile="lerobot", layout=layout.id,
        task=task, task_id=task_id, split=ep.get("vtdex/split") or split, subject=ep.get("vtdex/subject"),
        object=ep.get("vtdex/object"), world=ep.get("vtdex/world"), start_ns=int(t_ns[0]), end_ns=int(t_ns[-1]),
        duration_s=(int(t_ns[-1]) - int(t_ns[0])) / 1e9, image_height=size, image_width=size,
        n_tactile=0 if streams is None else streams.num_rows, n_joints=n if aligned.proprio is not None else 0,
        options=json.dumps({"import": "lerobot", "episode_index": int(ep["episode_index"])}, sort_keys=True))
    return record, frames(), streams


def _streams(sid: str, rows: pd.DataFrame, t_ns: np.ndarray, width: int):
    """The full-rate tactile stream back from the per-frame windows (each sample once, by its time)."""
    if "observation.tactile_window" not in rows:
        return None
    times, values = {}, {}
    for t, win, dt in zip(t_ns, rows["observation.tactile_window"], rows["observation.tactile_window_dt"]):
        win = np.stack(win).astype(np.float32)
        for v, d in zip(win, np.asarray(dt, dtype=np.float64)):
            if np.isnan(d):
                continue
            when = int(t - round(d * 1e9))
            key = round(when / 1000)  # float32 ages: the same sample is at most a few ns apart between windows
            times.setdefault(key, when)
            values.setdefault(key, v)
    keys = sorted(times)
    stamps = np.array([times[k] for k in keys], dtype=np.int64)
    return streams_table(sid, stamps, stamps, np.stack([values[k] for k in keys]) if keys else np.zeros((0, width)))


# -- the command ------------------------------------------------------------------------------------------------
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import-lerobot", help="a LeRobot dataset v3.0 into a store",
                       description="Import a LeRobot dataset v3.0 (image or video features, state, action, and "
                       "tactile when it has observation.tactile) into a store, one session per episode: of layout "
                       "none for V models, or with the dataset's tactile layout. docs/interop.md says what carries over.")
    p.add_argument("dataset", type=Path, help="the dataset's folder (with meta/info.json)")
    p.add_argument("--out", required=True, help="store folder or URL (created, or appended to)")
    p.add_argument("--image-size", type=int, default=None, help="store image side (default: the dataset's, its "
                   "shorter side for non-square pictures, center-cropped)")
    p.add_argument("--val-fraction", type=float, default=0.0, help="fraction of episodes in val (default 0; a vtdex "
                   "export keeps its sessions' splits)")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the split (default 0)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    return report("vtdata import-lerobot", lambda: import_lerobot(args.dataset, args.out, args.image_size,
                                                                  args.val_fraction, args.split_seed))
