"""A frame's image work -- decode, fit to the store resolution, re-encode -- here or in worker processes.

This is most of an ingest's CPU time, and each frame's is independent of every other's: ``--workers N``
spreads it over N processes while one process reads, aligns and writes, so a single long session is as
parallel as many short ones, the store is written by the same code whatever N is, and its bytes do not
depend on N.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import struct
import sys
import threading
import warnings
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import simplejpeg

from vtdata.procs import watch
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
        img = None
        factor = self._factor(payload)
        if factor > 1:
            img = cv2.imdecode(np.frombuffer(payload.data, np.uint8), _REDUCED[factor])
            if img is not None and min(img.shape[:2]) < self.size:
                img = None
        if img is None:
            img = _decode(payload)
            if img is None:
                return None
        return self.fit(img)

    def fit(self, img: np.ndarray) -> np.ndarray:
        """Decoded pixels (BGR or gray, 8 bits) at the store resolution, in BGR."""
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


@dataclass(frozen=True)
class ImageSpec:
    """What the store wants of a frame's pictures, and the largest frame it decodes (see :func:`refusal`)."""

    size: int
    crop: str
    jpeg_quality: int
    max_side: int = MAX_IMAGE_SIDE
    max_pixels: int = MAX_IMAGE_PIXELS

    @classmethod
    def of(cls, opts) -> ImageSpec:
        """The spec of an ingest's options (:class:`~vtdata.ingest.options.IngestOptions`)."""
        return cls(opts.image_size, opts.crop, opts.jpeg_quality, *image_bounds(opts.max_image_mp))


def encode_frame(spec: ImageSpec, image: Image, mask: Image | None) -> tuple[bytes | None, bytes | None]:
    """The store's JPEG of a camera payload and PNG of its segmentation mask; None where undecodable
    or refused for its declared size (and for no image at all: a marker passing through the pipeline)."""
    return _encode(spec, image, mask)[:2]


def _encode(spec: ImageSpec, image: Image, mask: Image | None) -> tuple[bytes | None, bytes | None, str | None]:
    """:func:`encode_frame` and why the frame (or its mask) was refused, if it was (None otherwise)."""
    if image is None:
        return None, None, None
    why = refusal(image, spec.max_side, spec.max_pixels)
    if why is not None:
        return None, None, why
    out = ImageFitter(spec.size, spec.crop).decoded(image)
    jpg = None if out is None else jpeg_bytes(out, spec.jpeg_quality)
    if jpg is None:
        return None, None, None
    png = None
    if mask is not None:
        why = refusal(mask, spec.max_side, spec.max_pixels)
        if why is not None:
            return jpg, None, f"its segmentation mask: {why}; the frame is stored without a mask"
        if (labels := _decode(mask)) is not None:
            labels = labels if labels.ndim == 2 else labels[..., 0]
            ok, buf = cv2.imencode(".png", fit(labels, spec.size, spec.crop, cv2.INTER_NEAREST))
            png = buf.tobytes() if ok else None
    return jpg, png, None


def _report(image: Image, why: str) -> None:
    """Say which frame was refused and why: in its source's warnings (the session's report) when a
    reader made it, else as a RuntimeWarning. The frame itself is left out like an undecodable one
    (``frames_dropped_decode``). Also what the pool says about a batch from this frame on (its worker died)."""
    origin = getattr(image, "origin", None)
    if origin is not None:
        origin.note(why)
    else:
        warnings.warn(f"camera frame: {why}", RuntimeWarning, stacklevel=3)


def jpeg_bytes(pixels: np.ndarray, quality: int) -> bytes | None:
    """The store's JPEG of fitted pixels (see :meth:`ImageFitter.fit`), or None if OpenCV refuses."""
    ok, jpg = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return jpg.tobytes() if ok else None


def _encode_batch(spec: ImageSpec, batch: list[tuple[Image, Image | None]]) -> list[tuple[bytes | None, bytes | None, str | None]]:
    return [_encode(spec, image, mask) for image, mask in batch]


def _portable(image: Image | None) -> Image | None:
    """A copy another process can receive (the readers hand out memoryviews of their chunk buffers)."""
    if image is None or isinstance(image.data, bytes):
        return image
    return Image(image.format, bytes(image.data), image.height, image.width, image.encoding)


FLUSH = ("vtdata.ingest.images.FLUSH",)
"""An input item meaning "the next item may be long in coming": hand out every result in flight now
(the last frames of a session must not wait for the next session's first pass)."""


class LocalImages:
    """The image work in this process."""

    def map(self, spec: ImageSpec, items: Iterable[tuple[Any, Image, Image | None]]) -> Iterator[tuple[Any, bytes | None, bytes | None]]:
        """``(carry, image, mask)`` -> ``(carry, jpg, png)``, in order; :data:`FLUSH` items are not outputs."""
        for item in items:
            if item is FLUSH:
                continue
            carry, image, mask = item
            jpg, png, why = _encode(spec, image, mask)
            if why is not None:
                _report(image, why)
            yield carry, jpg, png

    def close(self) -> None:
        pass


WORKER_PRELOAD = ["vtdata.ingest.images"]
"""What the fork server imports once for every worker (OpenCV, numpy; not pyarrow or the readers)."""


def _worker_init(main_pid: int) -> None:
    cv2.setNumThreads(1)  # the processes are the parallelism
    watch(main_pid)


def _ping() -> None:
    """A task that starts a worker and returns."""


DIED = "killed, e.g. by the out-of-memory killer, or crashed"
"""How a dead image worker is described (nothing tells the pool why a process ended)."""


class ImagePool(LocalImages):
    """The image work in ``workers`` processes, in batches, results in order; a bounded number of
    batches in flight (a long session never queues up in memory). Until the processes are up (the fork
    server imports OpenCV first), this process does the work itself.

    A worker that dies (killed by the out-of-memory killer, a crash in a decoder) breaks the pool: the
    pool is started again and the batches it had are redone, in order, so the results are the same. A
    batch that kills its workers MAX_REDO times is redone one frame at a time, and a frame that kills
    a worker on its own is left out (reported on the frame, like an undecodable one)."""

    BATCH = 32
    BATCHES_PER_WORKER = 3
    MAX_REDO = 2

    def __init__(self, workers: int):
        # forkserver: a forked copy of a parent that already runs threads (OpenCV, torch, EGL) can deadlock
        self._ctx = multiprocessing.get_context("forkserver")
        self._ctx.set_forkserver_preload(WORKER_PRELOAD)
        self.workers = workers
        self.restarts = 0  # times the pool was started again after a worker died
        self._pool = self._new_pool()
        self._ready = threading.Event()
        self._up = False
        self._boot = threading.Thread(target=self._start, daemon=True, name="vtdata-image-pool")
        self._boot.start()

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=self.workers, mp_context=self._ctx, initializer=_worker_init,
                                   initargs=(os.getpid(),))

    def _start(self) -> None:
        problem = None
        try:
            for attempt in range(2):  # a worker killed as the pool starts: start it again, once
                pool = self._pool
                try:  # submitting starts every worker process (and waits for the fork server to be up)
                    for f in [pool.submit(_ping) for _ in range(self.workers)]:
                        f.result()
                    self._up = True
                    return
                except BrokenProcessPool as exc:
                    problem = exc
                    if attempt == 0:
                        sys.stderr.write(f"warning: an ingest image worker died ({DIED}) as the pool started; "
                                         "it is started again\n")
                        self._restart(pool)
        except Exception as exc:  # noqa: BLE001 (no processes here: the work stays in this process)
            problem = exc
        finally:
            if not self._up:
                sys.stderr.write(f"warning: ingest image workers could not be started ({type(problem).__name__}: "
                                 f"{problem}); the images are encoded in the main process\n")
            self._ready.set()

    def wait_ready(self, timeout: float | None = None) -> bool:
        """Whether the worker processes are up (after waiting up to ``timeout`` s for them)."""
        return self._ready.wait(timeout)

    def map(self, spec, items):
        window: deque[_Batch] = deque()
        batch: list = []
        for item in items:
            if item is FLUSH:
                if batch:
                    window.append(self._submit(spec, batch))
                    batch = []
                while window:
                    yield from self._joined(spec, window.popleft())
                continue
            batch.append(item)
            if len(batch) == self.BATCH:
                window.append(self._submit(spec, batch))
                batch = []
                while len(window) >= self.workers * self.BATCHES_PER_WORKER or (window and window[0].done()):
                    yield from self._joined(spec, window.popleft())
        if batch:
            window.append(self._submit(spec, batch))
        while window:
            yield from self._joined(spec, window.popleft())

    def _submit(self, spec: ImageSpec, batch: list) -> _Batch:
        # this process's images (what a refusal is reported on) and masks: what a redo sends again
        b = _Batch([(c, i) for c, i, _ in batch], [m for _, _, m in batch])
        if not self._up:  # the pool is still booting (or failed to): no reason to wait for it
            b.result = _encode_batch(spec, b.items())
        else:
            self._send(spec, b)
        return b

    def _send(self, spec: ImageSpec, b: _Batch) -> None:
        items = [(_portable(i), _portable(m)) for i, m in b.items()]
        for _ in range(2):  # a pool found broken (a worker died while idle) is started again once
            pool = self._pool
            try:
                b.result, b.pool = pool.submit(_encode_batch, spec, items), pool
                return
            except BrokenProcessPool:
                self._restart(pool)
                _report(b.first(), f"an image worker died ({DIED}) before the {len(b.carries)} frames from here on "
                                   "were sent; fresh workers encode them")
        b.result = _encode_batch(spec, b.items())  # workers that die as they start: this process does it

    def _restart(self, broken: ProcessPoolExecutor) -> None:
        """Start the pool again if ``broken`` is still the current one (its other batches fail alike)."""
        if broken is self._pool:
            _stop(broken)
            self._pool = self._new_pool()
            self.restarts += 1

    def _joined(self, spec: ImageSpec, b: _Batch) -> Iterator[tuple]:
        while isinstance(b.result, Future):
            try:
                b.result = b.result.result()
            except BrokenProcessPool:
                self._restart(b.pool)
                b.tries += 1
                if b.tries > self.MAX_REDO:
                    _report(b.first(), f"an image worker died {b.tries} times encoding the {len(b.carries)} frames "
                                       "from here on; encoding them one at a time")
                    b.result = [self._alone(spec, image, mask) for image, mask in b.items()]
                else:
                    _report(b.first(), f"an image worker died ({DIED}) while encoding the {len(b.carries)} frames from "
                                       "here on; fresh workers encoded them again")
                    self._send(spec, b)
        for (carry, image), (jpg, png, why) in zip(b.carries, b.result, strict=True):
            if why is not None:
                _report(image, why)
            yield carry, jpg, png

    def _alone(self, spec: ImageSpec, image: Image, mask: Image | None) -> tuple[bytes | None, bytes | None, str | None]:
        pool = self._pool
        try:
            return pool.submit(_encode_batch, spec, [(_portable(image), _portable(mask))]).result()[0]
        except BrokenProcessPool:
            self._restart(pool)
            return None, None, "its image worker died encoding it alone; the frame is left out"

    def close(self) -> None:
        self._boot.join()
        if self._up and not getattr(self._pool, "_broken", False):
            self._pool.shutdown(wait=True, cancel_futures=True)
        else:  # a broken pool's surviving workers may never see its terminate: joining them could hang
            _stop(self._pool)


def _stop(pool: ProcessPoolExecutor) -> None:
    """Shut a (broken) pool down without waiting, killing the worker processes still alive, so that neither
    this call nor the executor's exit hook waits on a survivor that missed the pool's terminate."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # the executor's own table of workers
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        if proc.is_alive():
            proc.kill()
        proc.join(timeout=5)


@dataclass
class _Batch:
    """A batch of image work: what it was made of, and its results (a list) or a worker's future."""

    carries: list  # (carry, image)
    masks: list
    result: Future | list | None = None
    pool: ProcessPoolExecutor | None = None  # that the future belongs to
    tries: int = 0  # times a worker died with it

    def items(self) -> list[tuple[Image, Image | None]]:
        return [(i, m) for (_, i), m in zip(self.carries, self.masks, strict=True)]

    def done(self) -> bool:
        return not isinstance(self.result, Future) or self.result.done()

    def first(self) -> Image | None:
        """The first frame (what a note about the batch is reported on)."""
        return next((i for _, i in self.carries if i is not None), None)


