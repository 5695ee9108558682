"""Inputs that several reliability classes share, made with the real writers: small recordings (uniform
frames, session info as given, busy 640x480 frames), three synthetic good recordings with the frames a clean
ingest stores, the class-8 store (tampered by classes 8, 10 and 12) and a tiny ``vtmae train`` run (classes 9,
10 and 14). Each shared one is built once a run in the work folder.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from benchmarks._hostile import FRAME_NS, T0, frames_recording, jpeg_noise
from benchmarks.reliability_checks import stored
from benchmarks.reliability_harness import cached, ingest, vtmae, work
from vtdata.recording import open_recording
from vtdata.synth import SynthConfig, synth_session

NO_INFO = object()


def jpeg_level(level: int, h: int = 24, w: int = 32) -> bytes:
    return cv2.imencode(".jpg", np.full((h, w, 3), level, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()


def png_zeros(h: int = 48, w: int = 64) -> bytes:
    return cv2.imencode(".png", np.zeros((h, w), np.uint8))[1].tobytes()


def tactile_around(rec, start_ns: int, end_ns: int, value: float = 0.04) -> None:
    for t in range(start_ns - 100_000_000, end_ns + 100_000_000, 5_000_000):
        rec.tactile(t, np.full(20, value, np.float32))


def raw_string(rec, role: str, text: str, stamp_ns: int) -> None:
    """A std_msgs/String on ``role`` holding ``text`` as it is (session info that is not JSON)."""
    rec._emit(role, "std_msgs/msg/String", rec._types["std_msgs/msg/String"](data=text), stamp_ns)


def meta_recording(path: Path, seed: int, info=NO_INFO, text: str | None = None, n: int = 40) -> Path:
    """``n`` uniform frames, 7.5 tactile messages a frame; session info ``info`` (JSON) or ``text`` (raw)."""
    jpg = jpeg_level(10 + seed, 48, 64)
    with open_recording(path, "mcap") as rec:
        if text is not None:
            raw_string(rec, "session_info", text, T0)
        elif info is not NO_INFO:
            rec.session_info(info, stamp_ns=T0)
        for k in range(n):
            rec.image(T0 + k * FRAME_NS, jpg)
        for j in range(n * 15 // 2):
            rec.tactile(T0 + j * 5_000_000, np.full(20, 0.1 + seed / 1000, np.float32))
    return Path(rec.path)


def busy_recording(path: Path, seed: int, frames: int, size=(480, 640)) -> Path:
    """``frames`` frames of ``size`` (blurred noise: a few ms of image work each), tactile around them."""
    jpgs = [jpeg_noise(seed * 10 + k, *size, blur=2) for k in range(4)]
    with open_recording(path, "mcap") as rec:
        for k in range(frames):
            rec.image(T0 + k * FRAME_NS, jpgs[k % 4])
        for j in range(frames * 15 // 2):
            rec.tactile(T0 + j * 5_000_000, np.full(20, 0.1 + seed / 1000, np.float32))
    return Path(rec.path)


@cached
def goods() -> dict[Path, int]:
    """Three synthetic sessions (vtdata.synth, MCAP, 2 s at 96x72) and the frames a clean ingest stores."""
    folder = work("goods")
    paths = [Path(synth_session(folder / f"good{k}", "mcap", seed=100 + k, task="bottle_cap",
                                cfg=SynthConfig(seconds=2.0, width=96, height=72)).path) for k in range(3)]
    store = work("goods-store")
    res = ingest(paths, store)
    if res.rc != 0:
        raise RuntimeError(f"the baseline ingest of the good recordings failed: {res.err.strip()[-400:]}")
    rows = stored(store)
    return {p: rows[p.name]["n_frames"] for p in paths}


def good(k: int) -> dict[Path, int]:
    p = list(goods())[k]
    return {p: goods()[p]}


@cached
def base_store() -> Path:
    """Three recordings of 10 noise frames ingested with ``--val-fraction 0.4`` (the class-8 store)."""
    src = work("vsrc")
    paths = [frames_recording(src / f"rec{k}", [jpeg_noise(seed=10 * k + i) for i in range(10)]) for k in range(3)]
    store = work("vstore")
    r = ingest(paths, store, "--val-fraction", "0.4")
    if r.rc != 0:
        raise RuntimeError(f"the store for class 8 failed: {r.err.strip()[:200]}")
    return store


TRAIN = ["--max-steps", "2", "--batch-size", "8", "--num-workers", "0", "--no-val", "--no-progress", "--device", "cpu"]
MODEL = ["--image-size", "32", "--patch-size", "8", "--embed-dim", "32", "--depth", "1", "--num-heads", "2",
         "--decoder-dim", "32", "--decoder-depth", "1", "--decoder-heads", "2"]


@cached
def mae_run() -> tuple[Path, Path]:
    """A real tiny run (``vtmae train``, 2 steps) on a store of the good recordings; (run, store)."""
    store = work("goods-store")
    goods()
    out = work("mae-run")
    if (out / "latest.json").exists():  # a kept --work folder
        return out, store
    r = vtmae("train", "--data", store, "--out", out, *TRAIN, *MODEL, timeout=300)
    if r.rc != 0:
        raise RuntimeError(f"vtmae train failed: {r.err.strip()[-300:]}")
    return out, store
