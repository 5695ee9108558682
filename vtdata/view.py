"""``vtdata view STORE [--session ID] [--save FILE.rrd] [--attention DIR]``: one stored session in rerun.

What is logged (entity paths; ``camera_time``: the camera clock, the frames' and streams' ``timestamp_ns``;
``frame``: the frame index, on the per-frame entities):

* ``camera/image``: each frame's stored JPEG as an ``EncodedImage`` (the bytes as stored, never decoded);
* ``camera/mask``: the hand/object mask (``mask.png`` members, ``schemas/segmentation.json``) as a
  ``SegmentationImage``, its labels in the ``camera`` annotation context;
* ``camera/attention``: with ``--attention``, the IPL attention map of ``vtmae attention`` (its
  ``attention.npz``) upsampled to the frame and coloured (jet), half transparent over the image;
* ``tactile/raw/<sensor>``: the full-rate tactile stream (200 Hz on the glove), one scalar series per
  sensor of the store's layout;
* ``tactile/contact``: per frame the binary contact in the layout's grid (4 x 5 on the glove: rows distal,
  middle, proximal, knuckle; columns lf..th) as a ``SegmentationImage`` (classes in the ``tactile`` context);
* ``joints/jNN``: the full-rate joint positions, one scalar series per joint.

Without ``--save`` the rerun viewer is spawned; with it the recording is written to the file and no
viewer is started (open it later with ``rerun FILE.rrd``). rerun is the optional extra ``viz``, imported
only here.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

APP_ID = "vtdex"
TIMELINE = "camera_time"
EXTRA = "pip install 'vtdex[viz]'"
CONTACT_CLASSES = [(0, "no contact", (60, 60, 60)), (1, "contact", (230, 40, 40)), (2, "no pad", (0, 0, 0, 0))]
MASK_COLOURS = {"background": (0, 0, 0, 0), "hand": (255, 170, 0), "object": (0, 170, 255)}


class ViewError(ValueError):
    """One line: the store, session or file that could not be shown, and why."""


def register(sub: argparse._SubParsersAction) -> None:
    from vtdata.store.remote import store_arg

    p = sub.add_parser(
        "view",
        help="show one stored session in the rerun viewer, or save it as a .rrd recording",
        description="Log one session of a store to rerun: the camera frames (the stored JPEGs), the "
        "segmentation masks, the full-rate tactile stream (one series per sensor), the pads' contact in "
        "the glove grid per frame and the joints, on the camera clock; optionally the IPL attention maps "
        "of `vtmae attention`. Spawns the viewer, or with --save writes FILE.rrd (open it with `rerun "
        f"FILE.rrd`). Needs the rerun SDK: {EXTRA}.",
    )
    p.add_argument("store", type=store_arg, metavar="STORE", help="store directory or URL (made by vtdata ingest)")
    p.add_argument("--session", metavar="ID", help="session id (default: the store's first session)")
    p.add_argument("--save", type=Path, metavar="FILE.rrd", help="write the recording here instead of spawning the viewer")
    p.add_argument("--attention", type=Path, metavar="DIR",
                   help="output folder of `vtmae attention` (its attention.npz): the IPL map over each frame it holds")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vtdata.dataset import StoreError
    from vtdata.store.manifest import ManifestError

    try:
        sid = view_session(args.store, args.session, args.save, args.attention)
    except (ViewError, StoreError, ManifestError) as exc:
        print(f"vtdata view: {exc}", file=sys.stderr)
        return 1
    if args.save is not None:
        print(f"session {sid} written to {args.save} (open it with `rerun {args.save}`)")
    return 0


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise ViewError(f"needs the rerun SDK, which is not installed: {EXTRA}") from None
    return rr


def view_session(store, session: str | None = None, save: str | Path | None = None,
                 attention: str | Path | None = None) -> str:
    """Log ``session`` (default: the first) of the store at ``store`` to rerun: to the file ``save``
    (.rrd), else to a spawned viewer; with ``attention`` (a ``vtmae attention`` folder or its .npz) the
    IPL maps over the frames. Returns the session id. :class:`ViewError` in one line otherwise."""
    rr = _rerun()
    import vtdata
    from vtdata.store.copy import session_parts

    if save is not None and not Path(save).parent.is_dir():
        raise ViewError(f"{save}: its folder does not exist")
    ds = vtdata.open(store)
    try:
        root, doc = ds.stores[0].root, ds.stores[0].manifest
        ids = ds.sessions.session_id.tolist()
        if not ids:
            raise ViewError(f"{root}: the store holds no sessions")
        sid = ids[0] if session is None else session
        if sid not in ids:
            shown = ", ".join(ids[:5]) + (f", ... ({len(ids)} in all)" if len(ids) > 5 else "")
            raise ViewError(f"{root}: no session {sid!r} (its sessions: {shown})")
        _, frames, streams = session_parts(root, sid, doc)
        maps = _attention_maps(Path(attention), sid) if attention is not None else None
        layout = ds.layout
    finally:
        ds.close()
    from uuid import uuid4

    rec = rr.RecordingStream(APP_ID, recording_id=uuid4())
    if save is not None:
        try:
            rec.save(save)
        except RuntimeError as exc:
            raise ViewError(f"{save}: cannot be written (rerun: {_first_line(exc)})") from None
    else:
        _spawn(rr, rec)
    try:
        rec.log("camera", rr.AnnotationContext([(v, n, MASK_COLOURS.get(n, (200, 200, 200)))
                                                for n, v in _labels().items()]), static=True)
        rec.log("tactile", rr.AnnotationContext(CONTACT_CLASSES), static=True)
        _log_streams(rr, rec, streams, layout)
        _log_frames(rr, rec, frames, layout, maps)
        rec.flush()
    except RuntimeError as exc:  # the sink failed: a file that cannot be written, a viewer gone
        raise ViewError(f"rerun: {_first_line(exc)}") from None
    finally:
        rec.disconnect()
    return sid


def _spawn(rr, rec) -> None:
    """Start a viewer for ``rec``: the ``rerun`` on PATH, else the one beside this interpreter (a venv's
    console script run without activating the venv)."""
    import shutil

    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ViewError("no display here (DISPLAY and WAYLAND_DISPLAY unset) for the rerun viewer; write the "
                        "recording with --save FILE.rrd and open it where a viewer runs: rerun FILE.rrd")
    beside = Path(sys.executable).parent / "rerun"
    path = str(beside) if shutil.which("rerun") is None and beside.is_file() else None
    try:
        rr.spawn(recording=rec, executable_path=path)
    except RuntimeError as exc:
        raise ViewError(f"cannot start the rerun viewer ({_first_line(exc)}); write the "
                        "recording with --save FILE.rrd and open it where a viewer runs: rerun FILE.rrd") from None


def _first_line(exc: Exception) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def _labels() -> dict[str, int]:
    from vtdata.labels import segmentation_labels

    return segmentation_labels()


def _log_streams(rr, rec, streams, layout) -> None:
    """The full-rate streams (``tactile``, ``joints``) as one scalar series per sensor or joint."""
    import pyarrow.compute as pc

    for stream in ("tactile", "joints"):
        t = streams.filter(pc.equal(streams["stream"], stream)).sort_by("timestamp_ns")
        if t.num_rows == 0:
            continue
        values = t["values"].combine_chunks()
        width = len(values[0])
        data = np.asarray(values.flatten(), np.float64).reshape(-1, width)
        times = [rr.TimeColumn(TIMELINE, timestamp=t["timestamp_ns"].to_numpy().astype("datetime64[ns]"))]
        if stream == "tactile":
            names = layout.names if len(layout) == width else [f"s{k:02d}" for k in range(width)]
            paths = [f"tactile/raw/{rr.escape_entity_path_part(n)}" for n in names]
        else:
            paths = [f"joints/j{k:02d}" for k in range(width)]
        for k, path in enumerate(paths):
            rec.send_columns(path, indexes=times, columns=rr.Scalars.columns(scalars=data[:, k]))


def _log_frames(rr, rec, frames, layout, maps: dict | None) -> None:
    """Per frame: the JPEG as stored, the mask, the pads' contact grid and the attention overlay."""
    import cv2

    from vtdata.images import jpeg_size

    gridded = len(layout) > 0 and all(s.grid is not None for s in layout.sensors)
    for index, frame in enumerate(frames):  # session_parts yields the frames in frame_index order
        rec.set_time(TIMELINE, timestamp=np.datetime64(int(frame.row["timestamp_ns"]), "ns"))
        rec.set_time("frame", sequence=index)
        jpg = frame.members.get("jpg")
        if jpg is not None:
            rec.log("camera/image", rr.EncodedImage(contents=jpg, media_type="image/jpeg", draw_order=0.0))
        png = frame.members.get("mask.png")
        if png is not None:
            mask = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
            if mask is not None:
                rec.log("camera/mask", rr.SegmentationImage(mask, opacity=0.5, draw_order=1.0))
        contact = frame.row.get("tactile")
        if gridded and contact is not None and len(contact) == len(layout):
            grid = layout.vector_to_grid((np.asarray(contact) > 0).astype(np.uint8), fill=2)
            rec.log("tactile/contact", rr.SegmentationImage(grid))
        if maps is not None and index in maps and jpg is not None:
            heat = _heat(maps[index], jpeg_size(jpg))
            rec.log("camera/attention", rr.Image(heat, opacity=0.5, draw_order=2.0))


def _attention_maps(path: Path, sid: str) -> dict[int, np.ndarray]:
    """``frame_index -> (gh, gw)`` IPL map of session ``sid``, scaled to [0, 1] over the session, from
    ``vtmae attention``'s ``attention.npz`` (``path``: the file or its folder). The last layer where the file
    holds every layer, heads averaged where it holds each head."""
    npz = path / "attention.npz" if path.is_dir() else path
    if not npz.is_file():
        raise ViewError(f"{npz}: no such file (--attention takes the output folder of `vtmae attention`)")
    try:
        with np.load(npz, allow_pickle=False) as z:
            maps, dims = np.asarray(z["maps"], np.float32), [str(d) for d in z["dims"]]
            sessions, index = z["session_id"].astype(str), z["frame_index"].astype(np.int64)
    except (KeyError, ValueError, OSError) as exc:
        raise ViewError(f"{npz}: not an attention file of `vtmae attention` ({exc})") from None
    if "layer" in dims:
        maps = np.take(maps, -1, axis=dims.index("layer"))
        dims.remove("layer")
    if "head" in dims:
        maps = maps.mean(axis=dims.index("head"))
    if maps.ndim != 3 or len(maps) != len(sessions) or len(index) != len(sessions):
        raise ViewError(f"{npz}: maps of shape {maps.shape} for {len(sessions)} frames; expected (frames, y, x)")
    pick = np.flatnonzero(sessions == sid)
    if len(pick) == 0:
        held = ", ".join(sorted(set(sessions.tolist()))[:5]) or "none"
        raise ViewError(f"{npz}: no attention maps of session {sid} (its sessions: {held})")
    top = max(float(maps[pick].max()), 1e-12)
    return {int(index[i]): maps[i] / top for i in pick}


def _heat(grid: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A [0, 1] map on the patch grid as an (H, W, 3) RGB jet picture of the frame's size."""
    import cv2

    up = cv2.resize(np.asarray(grid, np.float32), (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
    bgr = cv2.applyColorMap((np.clip(up, 0.0, 1.0) * 255).astype(np.uint8), cv2.COLORMAP_JET)
    return np.ascontiguousarray(bgr[..., ::-1])
