"""The egocentric camera's images: the offscreen renderer, RGB and segmentation renders, pinhole intrinsics.

The renderer is created on first use (``model.vis.quality.offsamples`` is already 0 then) and after triton
has been imported (:func:`_triton_before_egl`); closing it lets a later render create a new one.
"""

from __future__ import annotations

import functools
import math

import mujoco
import numpy as np

from vtdata.labels import LABEL_BACKGROUND


class EgoCamera:
    """Renders one model's camera ``camera`` at ``size`` × ``size``; ``geom_label`` maps geom ids to labels."""

    def __init__(self, model: mujoco.MjModel, camera: int, size: int, geom_label: np.ndarray) -> None:
        self.model, self.camera, self.size, self.geom_label = model, camera, size, geom_label
        self._renderer: mujoco.Renderer | None = None

    def _get_renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            _triton_before_egl()
            self._renderer = mujoco.Renderer(self.model, self.size, self.size)
        return self._renderer

    def rgb(self, data: mujoco.MjData) -> np.ndarray:
        """The RGB image (H×W×3 uint8) of ``data``'s state."""
        r = self._get_renderer()
        r.update_scene(data, camera=self.camera)
        return r.render()

    def segmentation(self, data: mujoco.MjData) -> np.ndarray:
        """Per-pixel labels (H×W uint8) of ``data``'s state: ``geom_label`` of the geom seen, else background."""
        r = self._get_renderer()
        r.enable_segmentation_rendering()
        try:
            r.update_scene(data, camera=self.camera)
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        ids, types = seg[..., 0], seg[..., 1]
        geom = (types == mujoco.mjtObj.mjOBJ_GEOM) & (ids >= 0)
        return np.where(geom, self.geom_label[np.where(geom, ids, 0)], LABEL_BACKGROUND).astype(np.uint8)

    def matrix(self) -> np.ndarray:
        """Pinhole intrinsics K (3×3) at the rendered image size."""
        size = self.size
        f = 0.5 * size / math.tan(math.radians(float(self.model.cam_fovy[self.camera])) / 2)
        return np.array([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]])

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


@functools.cache
def _triton_before_egl() -> None:
    """Import triton (if installed) before the first EGL context of this process.

    Mesa's llvmpipe and triton both bring LLVM: a process that has rendered with EGL segfaults on a later
    ``import triton``, which torch performs at its first optimizer (``torch._dynamo``). Loaded in this
    order both work (0.1-0.2 s once per rendering process). Seen with torch 2.14.1 + Mesa on Debian 12.
    """
    import contextlib
    import importlib.util

    if importlib.util.find_spec("triton") is not None:
        with contextlib.suppress(Exception):  # a broken triton must not stop rendering
            import triton  # noqa: F401
