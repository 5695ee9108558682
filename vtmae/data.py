"""Frames into model input, shared by ``train``, ``encode``, ``reconstruct`` and ``attention``.

* :func:`normalise`: uint8 RGB (N, 3, H, W) -> ImageNet-normalised float on a device (the one place
  images are normalised; :func:`prepare_batch` for training batches and every random-access reader go
  through it). :func:`to_rgb` undoes it for display.
* :func:`frames_table` and :func:`frame_images`: every frame of a store once, in session/frame order, by
  random access (``Dataset.image``) rather than from the training loader (which drops partial batches).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from timm.data import IMAGENET_DEFAULT_MEAN as IMAGENET_MEAN
from timm.data import IMAGENET_DEFAULT_STD as IMAGENET_STD

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "META_COLUMNS", "frame_images", "frames_table", "normalise",
           "prepare_batch", "tactile_tensor", "to_rgb"]

META_COLUMNS = ["session_id", "frame_index", "timestamp_ns", "split", "task_id"]


def normalise(images_uint8: np.ndarray | torch.Tensor, device) -> torch.Tensor:
    """uint8 RGB (N, 3, H, W) (array or tensor) -> ImageNet-normalised float32 on ``device``."""
    x = torch.from_numpy(images_uint8) if isinstance(images_uint8, np.ndarray) else images_uint8
    x = x.to(device, non_blocking=True).float().div_(255.0)
    mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)
    return (x - mean) / std


def to_rgb(x: torch.Tensor) -> np.ndarray:
    """One ImageNet-normalised image (3, H, W) -> (H, W, 3) float in [0, 1] (for drawing)."""
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    return (x.float().cpu() * std + mean).clamp(0, 1).permute(1, 2, 0).numpy()


def prepare_batch(batch: dict, device: torch.device, num_tactile: int = 20) -> tuple[torch.Tensor | None, torch.Tensor]:
    """A loader batch (uint8 CHW images, binary tactile) -> (normalised images, tactile 0/1 float) on ``device``.
    A batch without tactile (an image model on a store without touch) gives zeros, which a V model never reads;
    one without images (a T model: a store without camera) gives None, which a T model never reads."""
    if "image" not in batch:
        return None, batch["tactile"].to(device, non_blocking=True).float()
    images = normalise(batch["image"], device)
    if "tactile" not in batch:
        return images, torch.zeros(images.shape[0], num_tactile, device=device)
    return images, batch["tactile"].to(device, non_blocking=True).float()


def tactile_tensor(frames, device) -> torch.Tensor:
    """The ``tactile`` column of frames-table rows as float32 (N, T) on ``device``."""
    return torch.from_numpy(np.stack(frames["tactile"].to_numpy()).astype(np.float32)).to(device)


def frames_table(ds, split: str | None):
    """The frames (pandas) in session/frame order, with ``position``: the index ``Dataset.image`` takes."""
    df = ds.frames(columns=[*META_COLUMNS, "tactile"], filter={"split": split} if split else None, pandas=True)
    df = df.sort_values(["session_id", "frame_index"], kind="stable").reset_index(drop=True)
    # a session has one split, so filtering by split keeps whole sessions and positions stay valid
    df["position"] = df.groupby("session_id").cumcount()
    return df


def frame_images(ds, frames, image_size: int) -> np.ndarray:
    """RGB uint8 (N, 3, S, S) for rows of the frames table (resized like the training loader)."""
    out = np.empty((len(frames), 3, image_size, image_size), np.uint8)
    for i, (sid, pos) in enumerate(zip(frames["session_id"], frames["position"])):
        img = ds.image(sid, int(pos))
        if img.shape[0] != image_size or img.shape[1] != image_size:
            img = cv2.resize(img, (image_size, image_size), interpolation=cv2.INTER_AREA)
        out[i] = img.transpose(2, 0, 1)
    return out
