"""vtmae headroom: a supervised contact reader from pixels, pads or both, scored on held-out sessions."""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np

from tests.records import session_record
from vtdata.store import Frame, Writer
from vtdata.store.record import SessionRecord
from vtdata.store.shard import npy_bytes
from vtmae.cli import main


def _session(sid: str, split: str) -> SessionRecord:
    return session_record(sid, split=split, image_height=16, image_width=16, world="glove")


def _frames(n: int, seed: int):
    """Every pad of a frame in the same state, images pure noise: the pads tell, the pixels cannot."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        tac = np.full(20, rng.random() < 0.5, np.uint8)
        img = rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)
        yield Frame({"timestamp_ns": i * 33_000_000, "tactile": tac.tolist(), "tactile_raw": tac.astype(np.float32).tolist(),
                     "task_id": 0}, {"jpg": cv2.imencode(".jpg", img)[1].tobytes(), "tactile.npy": npy_bytes(tac), "json": b"{}"})


def test_pads_read_what_the_pixels_cannot(tmp_path, capsys):
    with Writer(tmp_path / "store") as w:
        for k, split in enumerate(["train", "train", "val"]):
            w.add_session(_session(hashlib.sha256(str(k).encode()).hexdigest()[:16], split), _frames(120, k))
    assert main(["headroom", "--data", str(tmp_path / "store"), "--out", str(tmp_path / "hr"), "--image-size", "16",
                 "--epochs", "4", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "pixels+pads" in out and "worlds: glove" in out
    r = json.loads((tmp_path / "hr" / "headroom.json").read_text())
    v = r["variants"]
    assert r["val_frames"] == 120 and v["pixels"]["pads_scored"] == 20
    assert v["pads"]["mean_auroc"] > 0.95 and v["pixels+pads"]["mean_auroc"] > 0.9  # the other pads give it away
    assert 0.3 < v["pixels"]["mean_auroc"] < 0.7  # noise images: chance


def test_a_store_without_val_sessions_is_one_line(tmp_path, capsys):
    with Writer(tmp_path / "store") as w:
        w.add_session(_session("0" * 16, "train"), _frames(8, 0))
    assert main(["headroom", "--data", str(tmp_path / "store"), "--out", str(tmp_path / "hr"), "--no-progress"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no frames in split 'val'" in err[0]
