"""The image stage of ingest: the same pictures from worker processes as from this one, in order, bounded."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

from vtdata.ingest.images import FLUSH, ImagePool, ImageSpec, LocalImages
from vtdata.readers.records import Image

SPEC = ImageSpec(size=64, crop="center", jpeg_quality=90)


def _items(n: int = 90) -> list[tuple]:
    """Frames of every kind the readers hand out, and the end-of-session markers the pipeline carries."""
    rng = np.random.default_rng(0)
    big = rng.integers(0, 255, (480, 640, 3), np.uint8)
    small = rng.integers(0, 255, (96, 128, 3), np.uint8)
    kinds = [
        lambda: (Image("jpeg", memoryview(cv2.imencode(".jpg", big)[1].tobytes())), None),  # reduced decode
        lambda: (Image("jpeg", cv2.imencode(".jpg", small)[1].tobytes()), None),
        lambda: (Image("png", cv2.imencode(".png", small)[1].tobytes()),
                 Image("png", cv2.imencode(".png", (small[..., 0] > 128).astype(np.uint8))[1].tobytes())),
        lambda: (Image("raw", small[..., ::-1].tobytes(), 96, 128, "rgb8"), None),
        lambda: (Image("jpeg", b"\xff\xd8 not a jpeg"), None),  # undecodable: (None, None)
        lambda: (None, None),  # a session's end marker
    ]
    return [(k, *kinds[k % len(kinds)]()) for k in range(n)]


@pytest.fixture(scope="module")
def expected():
    return list(LocalImages().map(SPEC, _items()))


def test_local_images_decode_what_they_can(expected):
    jpgs = [jpg for _, jpg, _ in expected]
    assert sum(j is None for j in jpgs) == 2 * 15  # the broken JPEGs and the markers
    assert all(cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR).shape == (64, 64, 3) for j in jpgs if j)
    assert sum(png is not None for _, _, png in expected) == 15


def test_pool_gives_the_same_bytes_in_order_booting_or_up(expected):
    pool = ImagePool(2)
    try:
        booting = list(pool.map(SPEC, _items()))  # the first batches may be done here while the pool starts
        assert pool.wait_ready(60)
        up = list(pool.map(SPEC, _items()))
    finally:
        pool.close()
    assert [c for c, _, _ in up] == list(range(90))
    assert booting == expected
    assert up == expected


def test_pool_reads_ahead_a_bounded_number_of_frames():
    """A long session must not be pulled into memory ahead of the writer."""
    pulled = [0]
    jpg = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))[1].tobytes()

    def endless():
        while True:
            pulled[0] += 1
            yield pulled[0], Image("jpeg", jpg), None

    pool = ImagePool(2)
    try:
        assert pool.wait_ready(60)
        out = pool.map(SPEC, endless())
        for consumed in range(1, 400):
            next(out)
            ahead = pulled[0] - consumed
            assert ahead <= ImagePool.BATCH * (pool.workers * ImagePool.BATCHES_PER_WORKER + 1)
        out.close()
    finally:
        pool.close()


@pytest.mark.parametrize("images", ["local", "pool"])
def test_a_flush_hands_out_everything_before_the_next_input(images):
    """The ingest flushes before waiting for the next session's first pass: the frames already read
    (fewer than a batch here) must come out without any further input."""
    jpg = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))[1].tobytes()
    received_five = threading.Event()

    def items():
        yield from ((k, Image("jpeg", jpg), None) for k in range(5))
        yield FLUSH
        assert received_five.wait(20), "results read before the flush were held back"
        yield 5, Image("jpeg", jpg), None

    pool = LocalImages() if images == "local" else ImagePool(2)
    try:
        if images == "pool":
            assert pool.wait_ready(60)
        out = []
        for carry, got, _ in pool.map(SPEC, items()):
            assert got is not None
            out.append(carry)
            if len(out) == 5:
                received_five.set()
    finally:
        pool.close()
    assert out == list(range(6))
