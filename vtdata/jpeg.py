"""JPEG decoding for every reader of a store (random access, the loader, figures).

simplejpeg rather than OpenCV: the same libjpeg-turbo output, faster here (its build uses the SIMD
paths), and it decodes into a caller's buffer, which saves the copy into a batch. No torch import.
"""

from __future__ import annotations

import numpy as np
import simplejpeg

MAX_DECODE_PIXELS = 8192 * 8192
"""Largest JPEG :func:`decode_rgb` decodes without a buffer: a store's frames are at most 4096 px a side
(``--image-size``), and a damaged or hostile header must not make a reader allocate what it declares."""


def decode_rgb(data, where: str = "image", out: np.ndarray | None = None) -> np.ndarray:
    """A JPEG (any bytes-like object) as RGB uint8 (H, W, 3), decoded into ``out`` when given.

    ``where`` names the sample in the error: one line with the sample and what went wrong (also for a
    header declaring more than :data:`MAX_DECODE_PIXELS`, checked before anything is allocated)."""
    if out is None:
        try:
            h, w, _, _ = simplejpeg.decode_jpeg_header(data)
        except ValueError:
            h = w = 0  # the decode below says what is wrong
        if h * w > MAX_DECODE_PIXELS:
            raise ValueError(f"{where}: the JPEG header declares {w}x{h} px, more than {MAX_DECODE_PIXELS} pixels; "
                             "not decoded (store damaged? `vtdata validate --deep` lists the problems)")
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
