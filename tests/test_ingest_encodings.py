"""Raw ``sensor_msgs/Image`` encodings in common use, through the real MCAP writer and a full ingest:
the stored frames against the source pixels (Bayer demosaicing and 4:2:2 against the original colours,
the rest exact up to JPEG), and 16-bit or float images refused by name, never squashed to 8 bits."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import vtdata
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest
from vtdata.recording import open_recording

H, W = 48, 64


def _scene() -> np.ndarray:
    """A smooth RGB picture (demosaicing and chroma subsampling are exact enough on it)."""
    y, x = np.mgrid[0:H, 0:W]
    rgb = np.stack([x * 4 % 256, y * 5 % 256, (x + 2 * y) * 2 % 256], -1).astype(np.uint8)
    return cv2.GaussianBlur(rgb, (9, 9), 3)


def _mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    out = np.zeros(rgb.shape[:2], np.uint8)
    for (dy, dx), c in zip([(0, 0), (0, 1), (1, 0), (1, 1)], pattern):
        out[dy::2, dx::2] = rgb[dy::2, dx::2, "RGB".index(c)]
    return out


def _packed_422(rgb: np.ndarray, order: str) -> np.ndarray:
    yuv = cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV).astype(np.int32)
    y, u, v = yuv[..., 0], (yuv[:, 0::2, 1] + yuv[:, 1::2, 1]) // 2, (yuv[:, 0::2, 2] + yuv[:, 1::2, 2]) // 2
    planes = {"Y0": y[:, 0::2], "Y1": y[:, 1::2], "U": u, "V": v}
    names = ["U", "Y0", "V", "Y1"] if order == "uyvy" else ["Y0", "U", "Y1", "V"]
    return np.stack([planes[n] for n in names], -1).reshape(H, W, 2).astype(np.uint8)


def raw_of(encoding: str, rgb: np.ndarray) -> tuple[bytes, np.ndarray, float]:
    """(message bytes, the RGB the store should hold, tolerance in mean absolute grey levels)."""
    bgr = rgb[..., ::-1]
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    alpha = np.full((H, W, 1), 200, np.uint8)
    exact = {"rgb8": rgb, "bgr8": bgr, "8UC3": bgr, "rgba8": np.concatenate([rgb, alpha], -1),
             "bgra8": np.concatenate([bgr, alpha], -1), "mono8": gray, "8UC1": gray}
    if encoding in exact:
        want = np.repeat(gray[..., None], 3, -1) if encoding in ("mono8", "8UC1") else rgb
        return np.ascontiguousarray(exact[encoding]).tobytes(), want, 2.5
    if encoding.startswith("bayer_"):
        return _mosaic(rgb, encoding[6:10].upper()).tobytes(), rgb, 4.0
    order = "uyvy" if encoding in ("yuv422", "uyvy") else "yuyv"
    packed = _packed_422(rgb, order)
    code = cv2.COLOR_YUV2RGB_UYVY if order == "uyvy" else cv2.COLOR_YUV2RGB_YUYV
    return packed.tobytes(), cv2.cvtColor(packed, code), 2.5  # OpenCV's conversion of the same bytes


ENCODINGS = ["rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8UC1", "8UC3", "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8",
             "bayer_grbg8", "yuv422", "uyvy", "yuyv"]


def _record(path, data: bytes, encoding: str, frames: int = 4):
    with open_recording(path, "mcap") as rec:
        for k in range(frames):
            rec.raw_image(k * 33_000_000, data, H, W, encoding)
        for k in range(frames * 7):
            rec.tactile(k * 5_000_000, np.full(20, 0.2, np.float32))


def test_the_422_reference_tells_the_byte_orders_apart():
    rgb = _scene()
    right = cv2.cvtColor(_packed_422(rgb, "uyvy"), cv2.COLOR_YUV2RGB_UYVY).astype(int)
    wrong = cv2.cvtColor(_packed_422(rgb, "uyvy"), cv2.COLOR_YUV2RGB_YUYV).astype(int)
    assert np.abs(right - rgb).mean() < 15 < np.abs(wrong - rgb).mean()  # (OpenCV's 4:2:2 is studio range)


def test_each_raw_encoding_is_stored_as_its_pixels(tmp_path):
    rgb = _scene()
    opts = IngestOptions(image_size=H)
    for enc in ENCODINGS:
        data, want, tol = raw_of(enc, rgb)
        _record(tmp_path / "rec" / f"{enc}.mcap", data, enc)
    report = ingest([tmp_path / "rec"], tmp_path / "store", opts, progress=False)
    assert report.failed == 0, [o.message for o in report.outcomes if o.status == "failed"]
    ds = vtdata.open(tmp_path / "store")
    x0 = (W - H) // 2  # the store's centre crop
    for enc in ENCODINGS:
        _, want, tol = raw_of(enc, rgb)
        sid = ds.sessions.index[ds.sessions.source_path.str.endswith(f"/{enc}.mcap")][0]
        got = ds.image(sid, 1).astype(int)
        diff = np.abs(got - want[:, x0:x0 + H].astype(int))[3:-3, 3:-3].mean()  # demosaicing's borders aside
        assert diff < tol, (enc, diff)


@pytest.mark.parametrize("encoding", ["16UC1", "mono16", "32FC1", "nv12"])
def test_16_bit_float_and_unknown_encodings_are_refused_by_name(tmp_path, encoding):
    depth = {"16UC1": 2, "mono16": 2, "32FC1": 4, "nv12": 1}[encoding]
    _record(tmp_path / "d.mcap", bytes(H * W * depth), encoding)
    report = ingest([tmp_path / "d.mcap"], tmp_path / "store", IngestOptions(image_size=H), progress=False)
    (o,) = report.outcomes
    assert o.status == "failed" and "nothing to store" in o.message
    lines = [w for w in o.warnings if encoding in w]
    assert lines and "/camera/color/image_raw" in lines[0]
    assert ("not squashed" in lines[0]) == (encoding != "nv12") and not (tmp_path / "store").exists()
