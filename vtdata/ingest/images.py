"""A frame's image work -- decode, fit to the store resolution, re-encode -- here or in worker processes.

This is most of an ingest's CPU time, and each frame's is independent of every other's: ``--workers N``
spreads it over N processes while one process reads, aligns and writes, so a single long session is as
parallel as many short ones, the store is written by the same code whatever N is, and its bytes do not
depend on N.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import warnings
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import simplejpeg

from vtdata.procs import watch
from vtdata.readers.records import Image

MAX_IMAGE_PIXELS = 64_000_000  # a hostile header must not make us allocate more than this
_REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


def decode_image(payload: Image) -> np.ndarray | None:
    """BGR (or gray) pixels of a camera payload, or None when it cannot be decoded."""
    if payload.format == "raw":
        h, w, enc = payload.height or 0, payload.width or 0, (payload.encoding or "").lower()
        channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}.get(enc)
        if channels is None or h * w == 0 or h * w > MAX_IMAGE_PIXELS or len(payload.data) < h * w * channels:
            return None
        img = np.frombuffer(payload.data, np.uint8)[: h * w * channels].reshape(h, w, channels)
        conv = {"rgb8": cv2.COLOR_RGB2BGR, "rgba8": cv2.COLOR_RGBA2BGR, "bgra8": cv2.COLOR_BGRA2BGR}.get(enc)
        return cv2.cvtColor(img, conv) if conv is not None else (img[..., 0] if channels == 1 else img)
    buf = np.frombuffer(payload.data, np.uint8)
    if buf.size == 0:
        return None
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None or img.size > MAX_IMAGE_PIXELS * 4:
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
    """

    def __init__(self, size: int, crop: str):
        self.size, self.crop = size, crop

    def __call__(self, payload: Image) -> np.ndarray | None:
        img = None
        factor = self._factor(payload)
        if factor > 1:
            img = cv2.imdecode(np.frombuffer(payload.data, np.uint8), _REDUCED[factor])
            if img is not None and min(img.shape[:2]) < self.size:
                img = None
        if img is None:
            img = decode_image(payload)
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
    """What the store wants of a frame's pictures."""

    size: int
    crop: str
    jpeg_quality: int


def encode_frame(spec: ImageSpec, image: Image, mask: Image | None) -> tuple[bytes | None, bytes | None]:
    """The store's JPEG of a camera payload and PNG of its segmentation mask; None where undecodable
    (and for no image at all: a marker passing through the pipeline)."""
    if image is None:
        return None, None
    out = ImageFitter(spec.size, spec.crop)(image)
    jpg = None if out is None else jpeg_bytes(out, spec.jpeg_quality)
    if jpg is None:
        return None, None
    png = None
    if mask is not None and (labels := decode_image(mask)) is not None:
        labels = labels if labels.ndim == 2 else labels[..., 0]
        ok, buf = cv2.imencode(".png", fit(labels, spec.size, spec.crop, cv2.INTER_NEAREST))
        png = buf.tobytes() if ok else None
    return jpg, png


def jpeg_bytes(pixels: np.ndarray, quality: int) -> bytes | None:
    """The store's JPEG of fitted pixels (see :meth:`ImageFitter.fit`), or None if OpenCV refuses."""
    ok, jpg = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return jpg.tobytes() if ok else None


def _encode_batch(spec: ImageSpec, batch: list[tuple[Image, Image | None]]) -> list[tuple[bytes | None, bytes | None]]:
    return [encode_frame(spec, image, mask) for image, mask in batch]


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
            yield (carry, *encode_frame(spec, image, mask))

    def close(self) -> None:
        pass


WORKER_PRELOAD = ["vtdata.ingest.images"]
"""What the fork server imports once for every worker (OpenCV, numpy; not pyarrow or the readers)."""


def _worker_init(main_pid: int) -> None:
    cv2.setNumThreads(1)  # the processes are the parallelism
    watch(main_pid)


def _ping() -> None:
    """A task that starts a worker and returns."""


class ImagePool(LocalImages):
    """The image work in ``workers`` processes, in batches, results in order; a bounded number of
    batches in flight (a long session never queues up in memory). Until the processes are up (the fork
    server imports OpenCV first), this process does the work itself."""

    BATCH = 32
    BATCHES_PER_WORKER = 3

    def __init__(self, workers: int):
        # forkserver: a forked copy of a parent that already runs threads (OpenCV, torch, EGL) can deadlock
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(WORKER_PRELOAD)
        self.workers = workers
        self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                                         initargs=(os.getpid(),))
        self._ready = threading.Event()
        self._up = False
        self._boot = threading.Thread(target=self._start, daemon=True, name="vtdata-image-pool")
        self._boot.start()

    def _start(self) -> None:
        try:  # submitting starts every worker process (and waits for the fork server to be up)
            for f in [self._pool.submit(_ping) for _ in range(self.workers)]:
                f.result()
            self._up = True
        except Exception as exc:  # noqa: BLE001 (no processes here: the work stays in this process)
            warnings.warn(f"ingest image workers did not start ({type(exc).__name__}: {exc}); encoding in the main "
                          "process", RuntimeWarning, stacklevel=1)
        finally:
            self._ready.set()

    def wait_ready(self, timeout: float | None = None) -> bool:
        """Whether the worker processes are up (after waiting up to ``timeout`` s for them)."""
        return self._ready.wait(timeout)

    def map(self, spec, items):
        window: deque[tuple[list, Future | list]] = deque()
        batch: list = []
        for item in items:
            if item is FLUSH:
                if batch:
                    window.append(self._submit(spec, batch))
                    batch = []
                while window:
                    yield from _joined(*window.popleft())
                continue
            batch.append(item)
            if len(batch) == self.BATCH:
                window.append(self._submit(spec, batch))
                batch = []
                while len(window) >= self.workers * self.BATCHES_PER_WORKER or (window and _done(window[0][1])):
                    yield from _joined(*window.popleft())
        if batch:
            window.append(self._submit(spec, batch))
        while window:
            yield from _joined(*window.popleft())

    def _submit(self, spec: ImageSpec, batch: list) -> tuple[list, Future | list]:
        carries = [c for c, _, _ in batch]
        if not self._up:  # the pool is still booting (or failed to): no reason to wait for it
            return carries, _encode_batch(spec, [(image, mask) for _, image, mask in batch])
        return carries, self._pool.submit(_encode_batch, spec, [(_portable(i), _portable(m)) for _, i, m in batch])

    def close(self) -> None:
        self._boot.join()
        self._pool.shutdown(wait=True, cancel_futures=True)


def _done(result: Future | list) -> bool:
    return not isinstance(result, Future) or result.done()


def _joined(carries: list, result: Future | list) -> Iterator[tuple]:
    encoded = result.result() if isinstance(result, Future) else result
    for carry, (jpg, png) in zip(carries, encoded, strict=True):
        yield carry, jpg, png
