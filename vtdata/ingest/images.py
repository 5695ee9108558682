"""A frame's image work -- decode, fit to the store resolution, re-encode (the codecs:
:mod:`vtdata.images`) -- here or in worker processes.

This is most of an ingest's CPU time, and each frame's is independent of every other's: ``--workers N``
spreads it over N processes while one process reads, aligns and writes, so a single long session is as
parallel as many short ones, the store is written by the same code whatever N is, and its bytes do not
depend on N.
"""

from __future__ import annotations

import multiprocessing
import os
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

from vtdata.images import (
    MAX_IMAGE_PIXELS,
    MAX_IMAGE_SIDE,
    ImageFitter,
    decode_unbounded,
    fit,
    image_bounds,
    jpeg_bytes,
    png_bytes,
    refusal,
)
from vtdata.procs import watch
from vtdata.readers.records import Image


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


MASK_DROPPED = b""
"""The ``png`` of a frame whose segmentation mask was recorded but is not stored (undecodable, or refused
for its size): counted as ``sessions.masks_dropped`` (:func:`vtdata.ingest.frames.frames_of`)."""


def encode_frame(spec: ImageSpec, image: Image, mask: Image | None) -> tuple[bytes | None, bytes | None]:
    """The store's JPEG of a camera payload and PNG of its segmentation mask; None where undecodable
    or refused for its declared size (and for no image at all: a marker passing through the pipeline)."""
    jpg, png, _ = _encode(spec, image, mask)
    return jpg, png or None  # MASK_DROPPED is the pipeline's marker, not a picture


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
            return jpg, MASK_DROPPED, f"its segmentation mask: {why}; the frame is stored without a mask"
        if (labels := decode_unbounded(mask)) is None:
            return jpg, MASK_DROPPED, "its segmentation mask cannot be decoded; the frame is stored without a mask"
        labels = labels if labels.ndim == 2 else labels[..., 0]
        png = png_bytes(fit(labels, spec.size, spec.crop, cv2.INTER_NEAREST))
        png = MASK_DROPPED if png is None else png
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


