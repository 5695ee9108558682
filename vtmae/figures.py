"""Drawing attention maps: overlays on frames, the 20 pads in their hand layout, grids and MP4.

Plain RGB uint8 arrays in and out (OpenCV and matplotlib's Agg canvas; no pyplot, no global state), so
the same pieces serve ``vtmae attention`` (:func:`vtmae.attention.export`) and policy rollout videos.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np


def _lut(cmap: str) -> np.ndarray:
    import matplotlib as mpl

    return (mpl.colormaps[cmap](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)


def upsample(grid: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A (gh, gw) map to (H, W) by bilinear interpolation (values keep their scale, not their sum)."""
    h, w = size
    return cv2.resize(np.asarray(grid, np.float32), (w, h), interpolation=cv2.INTER_LINEAR)


def overlay(frame: np.ndarray, grid: np.ndarray, alpha: float = 0.5, cmap: str = "jet", vmax: float | None = None,
            vmin: float = 0.0) -> np.ndarray:
    """The map upsampled to the frame and blended over it: (H, W, 3) uint8, the frame's own size.

    Colour scale ``[vmin, vmax]`` (default: the map's maximum, so the map's peak is the hottest colour).
    """
    frame = np.asarray(frame, np.uint8)
    h, w = frame.shape[:2]
    up = upsample(grid, (h, w))
    top = float(up.max()) if vmax is None else float(vmax)
    scaled = np.clip((up - vmin) / max(top - vmin, 1e-12), 0.0, 1.0)
    colour = _lut(cmap)[(scaled * 255).astype(np.uint8)]
    rgb = frame if frame.ndim == 3 else np.repeat(frame[..., None], 3, axis=2)
    return ((1.0 - alpha) * rgb + alpha * colour).round().clip(0, 255).astype(np.uint8)


class HandPanel:
    """Renders the 20 pads in their hand layout (``vtdata.plot.hand_diagram``) to RGB arrays of a fixed
    pixel size: pad colour = attention (``cmap``), pads in contact outlined in red, a caption on top."""

    def __init__(self, layout, height: int, width: int | None = None, cmap: str = "viridis"):
        import matplotlib
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        from vtdata.plot import hand_diagram

        self.height, self.width = int(height), int(width or height)
        dpi = 100
        self.fig = Figure(figsize=(self.width / dpi, self.height / dpi), dpi=dpi)  # no pyplot, no global state
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_axes((0.02, 0.08, 0.96, 0.72))
        self.layout = layout
        self.patches = hand_diagram(self.ax, np.zeros(len(layout)), layout, cmap=cmap)
        for lbl in self.ax.get_xticklabels():
            lbl.set_fontsize(max(3, self.height / 45))
        self.cmap = matplotlib.colormaps[cmap]
        self.text = self.fig.text(0.5, 0.98, "", ha="center", va="top", fontsize=max(3.5, self.height / 30))

    def render(self, values: np.ndarray | None, contact: np.ndarray | None = None, vmax: float | None = None,
               caption: str = "") -> np.ndarray:
        vals = np.zeros(len(self.layout)) if values is None else np.asarray(values, float)
        top = float(vals.max()) if vmax is None else float(vmax)
        for k, p in enumerate(self.patches.values()):
            p.set_facecolor("#dddddd" if values is None else self.cmap(float(np.clip(vals[k] / max(top, 1e-12), 0, 1))))
            on = contact is not None and bool(contact[k])
            p.set_edgecolor("#e00000" if on else "#444444")
            p.set_linewidth(max(1.0, self.height / 60) if on else 0.6)
        self.text.set_text(caption)
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()


def auto_zoom(frame_height: int, target: int = 192) -> int:
    """An integer zoom that makes small store frames readable (1 for frames of ``target`` px or more)."""
    return max(1, math.ceil(target / max(frame_height, 1)))


def frame_panel(frame: np.ndarray, maps: np.ndarray, pads: HandPanel | None, pad_values=None, contact=None,
                zoom: int = 1, alpha: float = 0.5, cmap: str = "jet", vmax: float | None = None,
                pad_vmax: float | None = None, caption: str = "") -> np.ndarray:
    """One frame: the overlay of every map in ``maps`` ((k, gh, gw) or (gh, gw)) side by side, each
    ``zoom`` × the frame's size, then the hand panel. (zoom·H, k·zoom·W + panel width, 3) uint8."""
    maps = np.asarray(maps)
    maps = maps[None] if maps.ndim == 2 else maps
    tiles = [overlay(frame, m, alpha, cmap, vmax) for m in maps]
    if zoom > 1:
        tiles = [cv2.resize(t, (t.shape[1] * zoom, t.shape[0] * zoom), interpolation=cv2.INTER_NEAREST) for t in tiles]
    if pads is not None:
        tiles.append(pads.render(pad_values, contact, pad_vmax, caption))
    return np.concatenate(tiles, axis=1)


def tile(images: list[np.ndarray], cols: int) -> np.ndarray:
    """Images of one size on a grid, ``cols`` wide (blank tiles fill the last row)."""
    h, w = images[0].shape[:2]
    rows = math.ceil(len(images) / cols)
    out = np.full((rows * h, cols * w, 3), 255, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        out[r * h:(r + 1) * h, c * w:(c + 1) * w] = im
    return out


def write_video(path: str | Path, images: list[np.ndarray], fps: float) -> Path:
    """RGB frames to an MP4 (OpenCV's ``mp4v``); odd sizes are padded to even."""
    h, w = images[0].shape[:2]
    he, we = h + h % 2, w + w % 2
    path = Path(path)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (we, he))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write MP4 (mp4v) to {path}")
    try:
        for im in images:
            if (he, we) != im.shape[:2]:
                im = cv2.copyMakeBorder(im, 0, he - h, 0, we - w, cv2.BORDER_CONSTANT, value=(255, 255, 255))
            writer.write(cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path


def imwrite(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise RuntimeError(f"cannot write {path}")
