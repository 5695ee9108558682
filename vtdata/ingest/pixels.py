"""One frame's pixels: the sizes a header declares (checked before anything is decoded), the decoding
of every supported camera encoding (JPEG, PNG, raw ``sensor_msgs/Image``: 8-bit colour and mono, Bayer,
4:2:2) to BGR, and the fit to the store's square size. No processes here (:mod:`vtdata.ingest.images`).
"""

from __future__ import annotations

import math
import struct

import cv2
import numpy as np

from vtdata.readers.records import Image

MAX_IMAGE_SIDE = 8192
"""Default bound on the side, in pixels, that a camera frame's header may declare."""
MAX_IMAGE_PIXELS = 40_000_000
"""Default bound on the pixels a frame's header may declare: ``--max-image-mp`` (``IngestOptions.max_image_mp``)."""
_REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame markers (not DHT, JPG, DAC)
_RAW = {  # sensor_msgs/Image encoding -> (bytes per pixel, OpenCV conversion to BGR or None)
    "rgb8": (3, cv2.COLOR_RGB2BGR), "bgr8": (3, None), "rgba8": (4, cv2.COLOR_RGBA2BGR), "bgra8": (4, cv2.COLOR_BGRA2BGR),
    "mono8": (1, None), "8uc1": (1, None), "8uc3": (3, None),
    # Bayer mosaics, demosaiced (the pattern names the first row's first two and the second row's pixels)
    "bayer_rggb8": (1, cv2.COLOR_BayerRGGB2BGR), "bayer_bggr8": (1, cv2.COLOR_BayerBGGR2BGR),
    "bayer_gbrg8": (1, cv2.COLOR_BayerGBRG2BGR), "bayer_grbg8": (1, cv2.COLOR_BayerGRBG2BGR),
    # packed 4:2:2 (ROS's yuv422 is UYVY byte order)
    "yuv422": (2, cv2.COLOR_YUV2BGR_UYVY), "uyvy": (2, cv2.COLOR_YUV2BGR_UYVY), "yuyv": (2, cv2.COLOR_YUV2BGR_YUYV),
    "yuv422_yuy2": (2, cv2.COLOR_YUV2BGR_YUYV),
}
_LOSSLESS_ONLY = ("mono16", "16uc1", "16sc1", "32fc1", "64fc1", "bgr16", "rgb16", "bgra16", "rgba16")
"""16-bit and float images (depth): never squashed into an 8-bit JPEG, and not stored yet (refused, named)."""


def image_bounds(megapixels: float) -> tuple[int, int]:
    """``(max_side, max_pixels)`` of a ``--max-image-mp`` value: the side bound is :data:`MAX_IMAGE_SIDE`,
    or the square root of the pixel bound where that is larger (a square frame the pixel bound accepts is
    never refused for its side)."""
    pixels = int(megapixels * 1_000_000)
    return max(MAX_IMAGE_SIDE, math.isqrt(pixels)), pixels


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


def decode_image(payload: Image, max_side: int = MAX_IMAGE_SIDE, max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray | None:
    """BGR (or gray) pixels of a camera payload, or None when it cannot be decoded or its header declares
    more than the bounds (:func:`refusal`)."""
    if refusal(payload, max_side, max_pixels) is not None:
        return None
    return _decode(payload)


def _decode(payload: Image) -> np.ndarray | None:
    """:func:`decode_image` once the size is known to be within bounds."""
    if payload.format == "raw":
        h, w, enc = payload.height or 0, payload.width or 0, (payload.encoding or "").lower()
        channels, conv = _RAW.get(enc, (None, None))
        if channels is None or h * w == 0 or len(payload.data) < h * w * channels:
            return None
        img = np.frombuffer(payload.data, np.uint8)[: h * w * channels].reshape(h, w, channels)
        if channels == 1:
            img = img[..., 0]
        return cv2.cvtColor(img, conv) if conv is not None else img
    buf = np.frombuffer(payload.data, np.uint8)
    if buf.size == 0:
        return None
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    return img if img.ndim == 2 or img.shape[2] == 3 else cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)


def fit(img: np.ndarray, size: int, crop: str, interpolation: int) -> np.ndarray:
    if crop == "center":
        h, w = img.shape[:2]
        s = min(h, w)
        y0, x0 = (h - s) // 2, (w - s) // 2
        img = img[y0 : y0 + s, x0 : x0 + s]
    return cv2.resize(img, (size, size), interpolation=interpolation)
