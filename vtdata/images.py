"""Image codecs, the one home of vtdata's pixel formats: what a frame's header declares (read before anything
is decoded, and bounded), the decoding of every supported camera encoding (JPEG, PNG, raw
``sensor_msgs/Image``: 8-bit colour and mono, Bayer, 4:2:2, and the depth encodings kept as ``.npy``), the
fit to a store's square size, the store's JPEG and PNG encoding, and the store readers' JPEG decoding.

Ingest decodes camera payloads (:class:`vtdata.readers.records.Image`, duck-typed here) with OpenCV, to
BGR; a store's readers (random access, the loader, validate, figures) decode its JPEGs with simplejpeg, to
RGB: the same libjpeg-turbo output, faster here (its build uses the SIMD paths), and it decodes into a
caller's buffer, which saves the copy into a batch. OpenCV is imported on first use, so a reader that only
decodes JPEGs never loads it. No torch, pyarrow, ingest or store imports; no processes here (the
per-frame pipeline and its worker processes are :mod:`vtdata.ingest.images`).
"""

from __future__ import annotations

import math
import struct
from typing import TYPE_CHECKING

import numpy as np
import simplejpeg

if TYPE_CHECKING:
    from vtdata.readers.records import Image

MAX_IMAGE_SIDE = 8192
"""Default bound on the side, in pixels, that a camera frame's header may declare."""
MAX_IMAGE_PIXELS = 40_000_000
"""Default bound on the pixels a frame's header may declare: ``--max-image-mp`` (``IngestOptions.max_image_mp``)."""
MAX_DECODE_PIXELS = 8192 * 8192
"""Largest JPEG :func:`decode_rgb` decodes without a buffer: a store's frames are at most 4096 px a side
(``--image-size``), and a damaged or hostile header must not make a reader allocate what it declares."""
DEPTH_DTYPES = {"mono16": np.uint16, "16uc1": np.uint16, "32fc1": np.float32}
"""Raw depth encodings an extra camera stores as ``.npy`` (never squashed into 8 bits): their dtypes."""

_REDUCED = {2: "IMREAD_REDUCED_COLOR_2", 4: "IMREAD_REDUCED_COLOR_4", 8: "IMREAD_REDUCED_COLOR_8"}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame markers (not DHT, JPG, DAC)
_RAW = {  # sensor_msgs/Image encoding -> (bytes per pixel, OpenCV conversion to BGR or None)
    "rgb8": (3, "COLOR_RGB2BGR"), "bgr8": (3, None), "rgba8": (4, "COLOR_RGBA2BGR"), "bgra8": (4, "COLOR_BGRA2BGR"),
    "mono8": (1, None), "8uc1": (1, None), "8uc3": (3, None),
    # Bayer mosaics, demosaiced (the pattern names the first row's first two and the second row's pixels)
    "bayer_rggb8": (1, "COLOR_BayerRGGB2BGR"), "bayer_bggr8": (1, "COLOR_BayerBGGR2BGR"),
    "bayer_gbrg8": (1, "COLOR_BayerGBRG2BGR"), "bayer_grbg8": (1, "COLOR_BayerGRBG2BGR"),
    # packed 4:2:2 (ROS's yuv422 is UYVY byte order)
    "yuv422": (2, "COLOR_YUV2BGR_UYVY"), "uyvy": (2, "COLOR_YUV2BGR_UYVY"), "yuyv": (2, "COLOR_YUV2BGR_YUYV"),
    "yuv422_yuy2": (2, "COLOR_YUV2BGR_YUYV"),
}
_LOSSLESS_ONLY = ("mono16", "16uc1", "16sc1", "32fc1", "64fc1", "bgr16", "rgb16", "bgra16", "rgba16")
"""16-bit and float images (depth): never squashed into an 8-bit JPEG, and not stored yet (refused, named)."""


def __getattr__(name: str):
    """``vtdata.images.cv2``: OpenCV, imported on first use (see the module)."""
    if name == "cv2":
        import cv2

        return cv2
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# -- sizes, from the header alone -------------------------------------------------------------------------------
def image_bounds(megapixels: float) -> tuple[int, int]:
    """``(max_side, max_pixels)`` of a ``--max-image-mp`` value: the side bound is :data:`MAX_IMAGE_SIDE`,
    or the square root of the pixel bound where that is larger (a square frame the pixel bound accepts is
    never refused for its side)."""
    pixels = int(megapixels * 1_000_000)
    return max(MAX_IMAGE_SIDE, math.isqrt(pixels)), pixels


def jpeg_size(data) -> tuple[int, int]:
    """(height, width) from the JPEG header alone."""
    h, w, _, _ = simplejpeg.decode_jpeg_header(data)
    return h, w


def declared_size(data) -> tuple[str, int, int] | None:
    """``(kind, height, width)`` that a compressed image's header declares, read from the bytes alone
    (nothing is decoded): a PNG's IHDR, or the JPEG start-of-frame marker that libjpeg would use (the
    first, found as libjpeg finds markers: bytes between segments are skipped, so junk there does not
    hide the frame header). None when the bytes hold neither header."""
    mv = memoryview(data)
    if mv.ndim != 1 or mv.itemsize != 1:
        mv = mv.cast("B")
    n = len(mv)
    if n >= 24 and mv[:8] == _PNG_SIGNATURE and mv[12:16] == b"IHDR":
        w, h = struct.unpack(">II", mv[16:24])
        return "PNG", h, w
    if n < 4 or mv[0] != 0xFF or mv[1] != 0xD8:
        return None
    i = 2
    while i + 4 <= n:  # the usual layout: marker segments back to back up to the frame header
        if mv[i] != 0xFF:
            return _jpeg_sof_tolerant(bytes(mv), i)
        m = mv[i + 1]
        if m == 0xFF:  # fill byte
            i += 1
        elif 0xD0 <= m <= 0xD8 or m == 0x01:  # markers without a length
            i += 2
        elif m in (0xD9, 0xDA):  # the end, or a scan, before any frame header
            return None
        elif m in _SOF:
            return _sof(mv, i + 2)
        else:
            length = (mv[i + 2] << 8) | mv[i + 3]
            if length < 2:
                return None
            i += 2 + length
    return None


def _jpeg_sof_tolerant(buf: bytes, i: int) -> tuple[str, int, int] | None:
    """The frame header as libjpeg's ``next_marker`` finds it from byte ``i``: anything up to an 0xFF
    is skipped, fill bytes too, and 0xFF00 is not a marker."""
    n = len(buf)
    while True:
        i = buf.find(b"\xff", i)
        if i < 0:
            return None
        while i < n and buf[i] == 0xFF:
            i += 1
        if i >= n:
            return None
        m = buf[i]
        i += 1
        if m == 0x00 or 0xD0 <= m <= 0xD8 or m == 0x01:
            continue
        if m in (0xD9, 0xDA):
            return None
        if m in _SOF:
            return _sof(buf, i)
        if i + 2 > n or (length := (buf[i] << 8) | buf[i + 1]) < 2:
            return None
        i += length


def _sof(buf, i: int) -> tuple[str, int, int] | None:
    """Height and width of the SOF segment whose length field starts at byte ``i``."""
    if i + 7 > len(buf):
        return None
    return "JPEG", (buf[i + 3] << 8) | buf[i + 4], (buf[i + 5] << 8) | buf[i + 6]


def refusal(payload: Image, max_side: int = MAX_IMAGE_SIDE, max_pixels: int = MAX_IMAGE_PIXELS) -> str | None:
    """Why a frame must not be decoded -- its header declares more than ``max_side`` pixels a side or
    ``max_pixels`` pixels (a hostile header makes the decoders allocate and fill what it declares:
    gigabytes, seconds per frame) -- or None. Frames whose header cannot be read at all are left to the
    decoder to refuse (None here); compressed frames that are neither JPEG nor PNG are refused too,
    since their size cannot be read before decoding."""
    if payload.format == "raw":
        enc = (payload.encoding or "").lower()
        if enc in _LOSSLESS_ONLY:
            return (f"sensor_msgs/Image encoding {payload.encoding!r} is 16-bit or float (depth?): it is not squashed into "
                    "an 8-bit JPEG, and a store keeps no such camera yet; map an 8-bit colour or mono camera")
        if enc not in _RAW:
            return (f"sensor_msgs/Image encoding {payload.encoding!r} is not supported (supported: "
                    f"{', '.join(_RAW)}; or a CompressedImage in JPEG or PNG)")
        kind, h, w = "raw image's", payload.height or 0, payload.width or 0
    else:
        found = declared_size(payload.data)
        if found is None:
            data = payload.data
            if len(data) >= 2 and (bytes(data[:2]) == b"\xff\xd8" or bytes(data[:8]) == _PNG_SIGNATURE):
                return None  # a damaged JPEG or PNG: the decoder fails on it as before
            return "neither a JPEG nor a PNG (no size can be read before decoding); refused"
        kind, h, w = found[0] + " header", found[1], found[2]
    if h > max_side or w > max_side or h * w > max_pixels:
        return (f"its {kind} declares {w}x{h} px, over the bound of {max_side} px a side and "
                f"{max_pixels / 1e6:g} megapixels (--max-image-mp); refused before decoding")
    return None


# -- camera payloads to pixels (ingest; OpenCV, BGR) ------------------------------------------------------------
def decode_image(payload: Image, max_side: int = MAX_IMAGE_SIDE, max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray | None:
    """BGR (or gray) pixels of a camera payload, or None when it cannot be decoded or its header declares
    more than the bounds (:func:`refusal`)."""
    if refusal(payload, max_side, max_pixels) is not None:
        return None
    return decode_unbounded(payload)


def decode_unbounded(payload: Image) -> np.ndarray | None:
    """:func:`decode_image` without the bounds: for a payload :func:`refusal` has already let through."""
    import cv2

    if payload.format == "raw":
        h, w, enc = payload.height or 0, payload.width or 0, (payload.encoding or "").lower()
        channels, conv = _RAW.get(enc, (None, None))
        if channels is None or h * w == 0 or len(payload.data) < h * w * channels:
            return None
        img = np.frombuffer(payload.data, np.uint8)[: h * w * channels].reshape(h, w, channels)
        if channels == 1:
            img = img[..., 0]
        return cv2.cvtColor(img, getattr(cv2, conv)) if conv is not None else img
    buf = np.frombuffer(payload.data, np.uint8)
    if buf.size == 0:
        return None
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    return img if img.ndim == 2 or img.shape[2] == 3 else cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)


def decode_depth(payload: Image) -> np.ndarray | None:
    """The (H, W) values of a raw depth payload (an encoding of :data:`DEPTH_DTYPES`), or None when its
    data is shorter than its size says (or it has no size)."""
    h, w, dtype = payload.height or 0, payload.width or 0, DEPTH_DTYPES[(payload.encoding or "").lower()]
    if h * w == 0 or len(payload.data) < h * w * np.dtype(dtype).itemsize:
        return None
    return np.frombuffer(payload.data, dtype)[: h * w].reshape(h, w)


def fit(img: np.ndarray, size: int, crop: str, interpolation: int) -> np.ndarray:
    """``img`` at ``size`` x ``size``: its centre square first when ``crop`` is ``"center"``, resized with
    OpenCV's ``interpolation`` (``cv2.INTER_AREA`` for pictures, ``cv2.INTER_NEAREST`` for labels, depth)."""
    import cv2

    if crop == "center":
        h, w = img.shape[:2]
        s = min(h, w)
        y0, x0 = (h - s) // 2, (w - s) // 2
        img = img[y0 : y0 + s, x0 : x0 + s]
    return cv2.resize(img, (size, size), interpolation=interpolation)


class ImageFitter:
    """Decode a camera payload straight to the store resolution.

    A JPEG is decoded at 1/2, 1/4 or 1/8 scale in the DCT domain whenever the reduced image still covers
    the target size (read from its header, so the choice depends on the frame alone, not on which
    frames a process saw before): most of the decode and resize work saved, at no visible cost.
    A frame whose header declares more than ``max_side`` / ``max_pixels`` is not decoded (None).
    """

    def __init__(self, size: int, crop: str, max_side: int = MAX_IMAGE_SIDE, max_pixels: int = MAX_IMAGE_PIXELS):
        self.size, self.crop = size, crop
        self.max_side, self.max_pixels = max_side, max_pixels

    def __call__(self, payload: Image) -> np.ndarray | None:
        if refusal(payload, self.max_side, self.max_pixels) is not None:
            return None
        return self.decoded(payload)

    def decoded(self, payload: Image) -> np.ndarray | None:
        """:meth:`__call__` for a payload already known to be within the bounds (:func:`refusal`)."""
        import cv2

        img = None
        factor = self._factor(payload)
        if factor > 1:
            img = cv2.imdecode(np.frombuffer(payload.data, np.uint8), getattr(cv2, _REDUCED[factor]))
            if img is not None and min(img.shape[:2]) < self.size:
                img = None
        if img is None:
            img = decode_unbounded(payload)
            if img is None:
                return None
        return self.fit(img)

    def fit(self, img: np.ndarray) -> np.ndarray:
        """Decoded pixels (BGR or gray, 8 bits) at the store resolution, in BGR."""
        import cv2

        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        return fit(img, self.size, self.crop, cv2.INTER_AREA)

    def _factor(self, payload: Image) -> int:
        if payload.format not in ("jpeg", "jpg"):
            return 1
        try:
            h, w, _, _ = simplejpeg.decode_jpeg_header(payload.data)
        except ValueError:
            return 1  # not a JPEG after all: the full decode says so
        return max([f for f in (2, 4, 8) if min(h, w) // f >= self.size] or [1])


# -- pixels to the store's members ------------------------------------------------------------------------------
def jpeg_bytes(pixels: np.ndarray, quality: int) -> bytes | None:
    """The store's JPEG of fitted pixels (see :meth:`ImageFitter.fit`), or None if OpenCV refuses."""
    import cv2

    ok, jpg = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return jpg.tobytes() if ok else None


def png_bytes(pixels: np.ndarray) -> bytes | None:
    """The store's PNG of fitted pixels (a segmentation mask's labels), or None if OpenCV refuses."""
    import cv2

    ok, buf = cv2.imencode(".png", pixels)
    return buf.tobytes() if ok else None


# -- a store's JPEGs (its readers; simplejpeg, RGB) -------------------------------------------------------------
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
