"""Ingest options and the tactile binarisation they imply."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vtdata.layout import Calibration, Layout


@dataclass
class IngestOptions:
    image_size: int = 224
    crop: str = "center"  # center | none
    jpeg_quality: int = 90
    keep_original: bool = False
    threshold: tuple[float, ...] | None = None  # one value or one per sensor; newtons with a calibration
    calibration: str | None = None  # JSON file: {"a", "b", "c"} (each a number or one per sensor)
    tactile_align: str = "window-max"  # window-max | hold
    task: str | None = None
    split_seed: int = 0
    val_fraction: float = 0.2
    profile: str | None = None
    clock_offset_ms: float | None = None  # given instead of estimated
    tolerance_ms: float = 50.0
    shard_bytes: int = 256 << 20

    def fingerprint(self) -> dict:
        """The options that shape a session's content (stored with the session)."""
        d = asdict(self)
        d.pop("shard_bytes")
        return d


def load_calibration(path: str | Path, n: int) -> dict:
    """A calibration file: the glove law's coefficients, global or per sensor. Fails naming the field."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"calibration file {path}: cannot read JSON ({exc})") from None
    out = {}
    for key in ("a", "b", "c"):
        if key not in doc:
            raise ValueError(f"calibration file {path}: missing field {key!r} (the law U = a*F**b + c)")
        value = np.broadcast_to(np.asarray(doc[key], dtype=np.float64), (n,)) if np.ndim(doc[key]) in (0, 1) else None
        if value is None or not np.all(np.isfinite(value)) or (key == "a" and np.any(value <= 0)):
            raise ValueError(f"calibration file {path}: field {key!r} must be a finite number or {n} of them")
        out[key] = value.tolist()
    return out


class Binarizer:
    """Raw glove values to binary contact events.

    Without a calibration: raw volts normalised by the layout's full scale, above the threshold
    (default 0.2, VTDexManip). With one: volts converted to newtons by the inverse law, above the
    threshold in newtons (default 0.5 N, the bottom of the law's fit range).
    """

    def __init__(self, layout: Layout, opts: IngestOptions):
        n = len(layout)
        self.calibration = load_calibration(opts.calibration, n) if opts.calibration else None
        default = 0.5 if self.calibration else layout.glove_threshold
        thr = np.asarray(opts.threshold if opts.threshold else [default], dtype=np.float32)
        if thr.size not in (1, n):
            raise ValueError(f"--threshold: expected one value or {n} (one per sensor), got {thr.size}")
        self.threshold = np.broadcast_to(thr, (n,)).astype(np.float32)
        self.full_scale = layout.full_scale_v

    def __call__(self, raw: np.ndarray) -> np.ndarray:
        if self.calibration:
            c = self.calibration
            cal = Calibration(np.asarray(c["a"]), np.asarray(c["b"]), np.asarray(c["c"]), (0.5, 7.5))
            value = cal.newtons(raw)
        else:
            value = raw / self.full_scale
        return (value > self.threshold).astype(np.uint8)
