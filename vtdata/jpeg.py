"""JPEG decoding for every reader of a store (random access, the loader, figures).

simplejpeg rather than OpenCV: the same libjpeg-turbo output, faster here (its build uses the SIMD
paths), and it decodes into a caller's buffer, which saves the copy into a batch. No torch import.
"""

from __future__ import annotations

import numpy as np
import simplejpeg


def decode_rgb(data, where: str = "image", out: np.ndarray | None = None) -> np.ndarray:
    """A JPEG (any bytes-like object) as RGB uint8 (H, W, 3), decoded into ``out`` when given.

    ``where`` names the sample in the error: one line with the sample and what went wrong."""
    try:
        img = simplejpeg.decode_jpeg(data, colorspace="RGB", buffer=out)
    except ValueError as exc:
        raise ValueError(f"{where}: JPEG data cannot be decoded ({len(memoryview(data))} bytes): {exc}") from None
    if out is not None and img.shape != out.shape:
        raise ValueError(f"{where}: image is {img.shape[1]}x{img.shape[0]}, the batch holds "
                         f"{out.shape[1]}x{out.shape[0]}; pass image_size to bring frames to one size")
    return img


def decode_into(data, out: np.ndarray) -> bool:
    """Decode into ``out`` if the JPEG decodes and has ``out``'s shape; False otherwise (then call
    :func:`decode_rgb` for the error, or resize). The loader's fast path: no exception handling cost."""
    try:
        return simplejpeg.decode_jpeg(data, colorspace="RGB", buffer=out).shape == out.shape
    except ValueError:
        return False


def jpeg_size(data) -> tuple[int, int]:
    """(height, width) from the JPEG header alone."""
    h, w, _, _ = simplejpeg.decode_jpeg_header(data)
    return h, w
