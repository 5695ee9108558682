"""``vtmae attention``: the IPL token's attention maps (:mod:`vtmae.attention_maps`) as pictures and files.

* :func:`export` writes them: an overlay per frame with the 20 pads beside it in their hand layout, a grid
  per session, an MP4 per session (drawn by :mod:`vtmae.figures`), and the raw maps in one
  ``attention.npz`` (:func:`save_npz`).
* :func:`attention_command` is the command (:mod:`vtmae.cli` parses its arguments): the maps of a
  checkpoint on a store, exported, with ``summary.json``.

The computing names (:class:`AttentionMaps`, :func:`ipl_attention_maps`, :func:`store_attention`, ...)
stay importable from here.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from vtdata.jsonio import write_json
from vtmae.attention_maps import (
    HEADS,
    LAYERS,
    AttentionMaps,
    attention_rollout,
    ipl_attention_maps,
    store_attention,
    summarise,
)
from vtmae.data import frames_table
from vtmae.figures import HandPanel, auto_zoom, frame_panel, imwrite, overlay, tile, write_video

__all__ = ["HEADS", "LAYERS", "AttentionMaps", "attention_command", "attention_rollout", "export",
           "ipl_attention_maps", "save_npz", "store_attention", "summarise"]


def save_npz(path: str | Path, maps: AttentionMaps, **attrs) -> Path:
    """The raw maps in one ``.npz`` (loads with ``allow_pickle=False``): ``maps`` (frames, [layer], [head],
    gh, gw) on the patch grid, ``image_share``, ``tactile_share``, ``tactile_attention`` (touch models),
    ``session_id``, ``frame_index``, ``timestamps_ns``, ``contact``, ``dims``, ``layers`` and ``attrs`` (JSON)."""
    arrays = {"maps": maps.image, "image_share": maps.image_share, "tactile_share": maps.tactile_share,
              "dims": np.array(maps.dims), "layers": np.array(maps.layers, np.int64),
              "attrs": np.array(json.dumps({**maps.meta, **attrs}, default=str))}
    if maps.tactile is not None:
        arrays["tactile_attention"] = maps.tactile
    for name in ("session_id", "frame_index", "timestamps_ns", "contact"):
        v = getattr(maps, name)
        if v is not None:
            arrays[name] = v
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)
    return path


def export(maps: AttentionMaps, out: str | Path, layout=None, video: bool = False, frame_pngs: bool = True,
           grid_frames: int = 12, grid_cols: int = 4, zoom: int | None = None, alpha: float = 0.5,
           cmap: str = "jet", scale: str = "session", attrs: dict | None = None) -> dict:
    """Write ``OUT/attention.npz`` and per session ``OUT/<session>/``: ``overlay_<frame>.png`` (the overlay
    alone at the frame's size; k maps side by side for layer='all' / heads='each'), ``frame_<frame>.png``
    (overlay zoomed + the pads in their hand layout), ``grid.png`` (``grid_frames`` evenly spaced panels)
    and, with ``video``, ``attention.mp4`` (every panel). ``scale``: "session" (one colour scale per
    session, so intensities compare across its frames) or "frame". Returns the paths written."""
    from vtdata.layout import load_layout
    from vtdata.names import path_name
    from vtdata.plot import pick_frames

    if maps.frames is None or maps.session_id is None:
        raise ValueError("export needs frames and session ids (use store_attention, with_frames=True)")
    if scale not in ("session", "frame"):
        raise ValueError(f"scale {scale!r}: expected 'session' or 'frame'")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    layout = layout or load_layout()
    written: dict = {"npz": str(save_npz(out / "attention.npz", maps, **(attrs or {}))), "sessions": {}}
    h = maps.frames.shape[1]
    zoom = zoom or auto_zoom(h)
    pads = HandPanel(layout, h * zoom)
    disp = maps.display_maps()
    pad_vals = maps.display_tactile()
    for sid in maps.sessions():
        idx = np.flatnonzero(maps.session_id == sid)
        sdir = out / path_name(sid)  # session ids are data: never a path of their own
        sdir.mkdir(exist_ok=True)
        vmax = float(disp[idx].max()) if scale == "session" else None
        pvmax = float(pad_vals[idx].max()) if (pad_vals is not None and scale == "session") else None
        t0 = int(maps.timestamps_ns[idx[0]]) if maps.timestamps_ns is not None else 0
        panels = []
        for i in idx:
            fi = int(maps.frame_index[i]) if maps.frame_index is not None else int(i)
            t = (int(maps.timestamps_ns[i]) - t0) / 1e9 if maps.timestamps_ns is not None else 0.0
            n_on = int(maps.contact[i].sum()) if maps.contact is not None else 0
            share = (f"tactile share {maps.tactile_share[i].mean():.3f}" if maps.tactile is not None
                     else "image-only model")
            caption = f"frame {fi}  {t:.2f} s\n{share}  ({n_on} pad{'' if n_on == 1 else 's'} on)"
            strip = np.concatenate([overlay(maps.frames[i], m, alpha, cmap, vmax) for m in disp[i]], axis=1)
            if frame_pngs:
                imwrite(sdir / f"overlay_{fi:06d}.png", strip)
            panel = frame_panel(maps.frames[i], disp[i], pads, None if pad_vals is None else pad_vals[i],
                                None if maps.contact is None else maps.contact[i], zoom, alpha, cmap, vmax, pvmax,
                                caption)
            if frame_pngs:
                imwrite(sdir / f"frame_{fi:06d}.png", panel)
            panels.append(panel)
        picked = pick_frames(len(panels), grid_frames)
        rows = math.ceil(len(picked) / grid_cols)
        grid = tile([panels[j] for j in picked], math.ceil(len(picked) / rows))  # balanced: 6 -> 2 x 3
        imwrite(sdir / "grid.png", grid)
        entry = {"frames": len(idx), "grid": str(sdir / "grid.png")}
        if video:
            ts = maps.timestamps_ns[idx] if maps.timestamps_ns is not None else None
            fps = 1e9 / float(np.median(np.diff(ts))) if ts is not None and len(ts) > 1 else 10.0
            entry["video"] = str(write_video(sdir / "attention.mp4", panels, fps))
        written["sessions"][sid] = entry
    return written


def attention_command(checkpoint, data, out, sessions=None, split=None, layer="last", heads="mean",
                      rollout=False, video=False, stride=1, grid_frames=12, zoom=None, batch_size=64,
                      device="cpu", frame_pngs=True) -> dict:
    """``vtmae attention``: :func:`store_attention` + :func:`export` + ``summary.json``."""
    import vtdata
    from vtmae.checkpoint import load_model, resolve

    model, cfg = load_model(checkpoint, device)
    if not model.use_image:
        raise ValueError(f"{resolve(checkpoint)} is a tactile-only model (modalities {cfg.modalities}): it sees no "
                         "image, so there is no image for the IPL token to attend to; use a VT or V model")
    ds = vtdata.open(data)
    try:
        if not sessions and split and not len(frames_table(ds, split)):
            split = None  # like `vtmae reconstruct`: fall back to every frame
        maps = store_attention(model, ds, sessions=sessions, split=split, stride=stride, layer=layer, heads=heads,
                               rollout=rollout, batch_size=batch_size)
        layout = ds.layout
    finally:
        ds.close()
    attrs = {"checkpoint": str(resolve(checkpoint))}
    written = export(maps, out, layout, video=video, grid_frames=grid_frames, zoom=zoom, frame_pngs=frame_pngs,
                     attrs=attrs)
    summary = {**maps.meta, **attrs, "frames": len(maps), "summary": summarise(maps), "written": written}
    write_json(Path(out, "summary.json"), summary)
    return summary
