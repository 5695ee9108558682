"""Ingest options and the tactile binarisation they imply."""

from __future__ import annotations

import copy
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vtdata.ingest.flags import option
from vtdata.layout import Calibration, Layout
from vtdata.store.lock import StoreLock
from vtdata.store.remote import RemoteLock
from vtdata.store.writer import Writer


def parse_thresholds(text: str) -> tuple[float, ...] | None:
    """``--threshold``: one number or comma-separated numbers (None for an empty text)."""
    if not text:
        return None
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{text!r}: expected a number or 20 comma-separated numbers") from None


def _task_names() -> list[str]:
    from vtdata.tasks import task_names

    return task_names()


def shard_mb(shard_bytes: int) -> int:
    return shard_bytes >> 20


def shard_bytes_of(mb: float) -> int:
    return int(mb * (1 << 20))


@dataclass
class IngestOptions:
    """What shapes an ingest; each field is also a flag of ``vtdata ingest`` (:mod:`vtdata.ingest.flags`)."""

    profile: str | None = option(None, "recording profile name (glove-ros2, glove-ros1) or a JSON file; default: detect "
                                 "by message type")
    image_size: int = option(224, "stored image size in pixels (square)", within=(16, 4096))
    crop: str = option("center", "center-crop to square before resizing, or squash", choices=("center", "none"))
    jpeg_quality: int = option(90, "JPEG quality of stored frames", within=(1, 100))
    keep_original: bool = option(False, "also store the original JPEG of each frame")
    max_image_mp: float = option(40.0, "refuse a camera frame whose JPEG/PNG header declares more megapixels than "
                                 "this, or a side over 8192 px (or over this bound's square root, if larger): read "
                                 "before decoding; the frame is counted as dropped and named in a warning",
                                 within=(0.01, 1024))
    threshold: tuple[float, ...] | None = option(  # one value or one per sensor; newtons with a calibration
        None, "binarisation threshold: one value or 20 comma-separated (normalised volts; newtons with --calibration). "
        "Default 0.2 normalised, 0.5 N with a calibration", type=str, convert=parse_thresholds)
    calibration: str | None = option(  # JSON file: {"a", "b", "c"} (each a number or one per sensor)
        None, "JSON file with the glove law's a, b, c (global or per sensor)", type=Path, convert=str)
    tactile_align: str = option("window-max", "tactile per frame: max since the previous frame, or the latest sample",
                                choices=("window-max", "hold"))
    clock_offset_ms: float | None = option(None, "glove clock minus camera clock, if known (default: estimated)",
                                           type=float)  # given instead of estimated
    tolerance_ms: float = option(50.0, "a frame needs a tactile sample this close")
    task: str | None = option(None, "task of every session (default: from the recording)", choices=_task_names)
    split_seed: int = option(0, "seed of the per-session train/val split")
    val_fraction: float = option(0.2, "fraction of sessions in the val split")
    split: str | None = option(None, "put every session of this run in this split instead (a held-out set of "
                               "recordings ingested on its own, e.g. --split val; default: the seeded hash split)",
                               choices=("train", "val"))
    shard_bytes: int = option(256 << 20, "target shard size in MB (shards close at session boundaries)",
                              flag="--shard-mb", type=float, shown=shard_mb, convert=shard_bytes_of)
    frame_rate: float | None = option(None, "a profile without a camera: frames at this rate (Hz) over the touch "
                                      "stream, each with the window-max since the frame before (default: the "
                                      "profile's frame_rate, else one frame per touch message)", type=float,
                                      within=(0.01, 10000))

    def fingerprint(self) -> dict:
        """The options that shape a session's content (stored with the session)."""
        d = asdict(self)
        d.pop("shard_bytes")
        if d["split"] is None:  # the hash split: the fingerprint of stores written before --split existed
            d.pop("split")
        if d["frame_rate"] is None:  # likewise, before stores without a camera
            d.pop("frame_rate")
        return d


class OptionError(ValueError):
    """An option that applies to every recording is wrong (a malformed ``--threshold``, an unreadable
    ``--calibration`` file, an unknown ``--profile``): reported once, before any recording is read."""


def store_layout(opts: IngestOptions) -> Layout:
    """The tactile layout of the store an ingest with ``opts`` makes: its profile's (``glove20`` without
    one; ``none`` for a profile of cameras without touch)."""
    from vtdata.layout import find_layout, load_layout
    from vtdata.profiles import load_profile

    if not opts.profile:
        return load_layout("glove20")
    given = Path(opts.profile)
    return find_layout(load_profile(opts.profile).layout, given.parent if given.suffix == ".json" else None)


def open_writer(store: str | Path, opts: IngestOptions, lock: StoreLock | RemoteLock) -> Writer:
    """The :class:`~vtdata.store.writer.Writer` of an ingest run into ``store`` (a folder or a URL) whose
    lock the run holds already (``lock``): shard size, image size and layout from ``opts``."""
    from vtdata.profiles import load_profile
    from vtdata.store.writer import StoreMismatch

    layout = store_layout(opts)
    camera = not opts.profile or load_profile(opts.profile).has_camera
    writer = Writer(store, shard_bytes=opts.shard_bytes, image_size=(opts.image_size, opts.image_size) if camera else None,
                    lock=lock, layout=layout.id, layout_doc=layout.doc)
    held = writer.manifest["sessions"]
    if held and camera != bool(writer.manifest.get("image_size")):
        writer.release()
        raise StoreMismatch(f"{store}: the store holds {'no camera frames' if camera else 'camera frames'}; recordings "
                            f"{'with' if camera else 'without'} a camera go into another --out")
    return writer


def check_options(opts: IngestOptions, layout: Layout | None = None) -> None:
    """Raise :class:`OptionError` (naming the flag) for an option that would fail every recording alike;
    ``layout`` defaults to the store's (:func:`store_layout`)."""
    if opts.profile:
        from vtdata.profiles import load_profile

        given = Path(opts.profile)
        try:
            load_profile(opts.profile)
        except (KeyError, OSError, ValueError, TypeError) as exc:
            if isinstance(exc, KeyError) and not (given.suffix == ".json" and given.exists()):
                raise OptionError(f"--profile: {exc.args[0]}") from None  # an unknown name
            if isinstance(exc, ValueError) and str(exc).startswith(str(given)):
                raise OptionError(f"--profile: {exc}") from None  # the file's own problem, naming its key
            raise OptionError(f"--profile {opts.profile}: not a readable recording profile "
                              f"({type(exc).__name__}: {exc})") from None
    try:
        layout = layout or store_layout(opts)
    except (KeyError, ValueError) as exc:
        raise OptionError(f"--profile {opts.profile}: its layout: {exc.args[0]}") from None
    try:
        Binarizer(layout, opts)
    except ValueError as exc:
        text = str(exc)
        raise OptionError(text if text.startswith("--") else f"--calibration: {text}") from None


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
    A recording whose session info names its own contact threshold in newtons (``tactile_threshold_n``:
    simulated demonstrations, which write force through the layout's law as volts) is binarised at that
    force instead, unless ``--threshold`` is given: see :meth:`for_session`.
    """

    def __init__(self, layout: Layout, opts: IngestOptions):
        n = len(layout)
        # the glove's law (glove20), a layout's own raw thresholds, or no contact events (raw values only)
        self.mode = "glove" if layout.calibration is not None else ("raw" if layout.raw_threshold or opts.threshold else None)
        self.raw_threshold = np.asarray(layout.raw_threshold or [0.0] * n, np.float32)
        self.calibration = load_calibration(opts.calibration, n) if opts.calibration else None
        default = 0.5 if self.calibration else layout.glove_threshold
        thr = np.asarray(opts.threshold if opts.threshold else [default], dtype=np.float32)
        if thr.size not in (1, n):
            raise ValueError(f"--threshold: expected one value or {n} (one per sensor), got {thr.size}")
        self.threshold = np.broadcast_to(thr, (n,)).astype(np.float32)
        self.full_scale = layout.full_scale_v
        self.explicit = bool(opts.threshold)
        self.layout_calibration = layout.calibration
        self.volts_threshold: np.ndarray | None = None
        """Set by :meth:`for_session`: raw volts above this are contact (the session's force threshold)."""

    def for_session(self, info: dict) -> Binarizer:
        """The binariser for a session with session info ``info``: this one, or -- when ``info`` has
        ``tactile_threshold_n`` and no ``--threshold`` was given -- one with contact = force above that
        many newtons, i.e. raw volts above the calibration law at that force (the ``--calibration`` law
        if given, else the layout's). The law is monotonic, so this equals ``newtons(raw) > threshold``
        and reproduces a simulated recording's ``force > threshold`` exactly (no round trip)."""
        value = info.get("tactile_threshold_n") if isinstance(info, dict) else None
        if value is None or self.explicit or self.mode != "glove":
            return self
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
            raise ValueError(f"session info: tactile_threshold_n must be a finite number of newtons >= 0, got {value!r}")
        if self.calibration:
            c = self.calibration
            cal = Calibration(np.asarray(c["a"]), np.asarray(c["b"]), np.asarray(c["c"]), (0.5, 7.5))
        else:
            cal = self.layout_calibration
        out = copy.copy(self)
        out.threshold = np.broadcast_to(np.float32(value), self.threshold.shape).astype(np.float32)
        out.volts_threshold = np.broadcast_to(np.asarray(cal.volts(float(value)), np.float64),
                                              self.threshold.shape).astype(np.float32)
        return out

    def __call__(self, raw: np.ndarray) -> np.ndarray | None:
        if self.mode is None:
            return None
        if self.mode == "raw":  # a layout of its own: --threshold (in its raw unit) or the layout's thresholds
            return (raw > (self.threshold if self.explicit else self.raw_threshold)).astype(np.uint8)
        if self.volts_threshold is not None:
            return (raw > self.volts_threshold).astype(np.uint8)
        if self.calibration:
            c = self.calibration
            cal = Calibration(np.asarray(c["a"]), np.asarray(c["b"]), np.asarray(c["c"]), (0.5, 7.5))
            value = cal.newtons(raw)
        else:
            value = raw / self.full_scale
        return (value > self.threshold).astype(np.uint8)
