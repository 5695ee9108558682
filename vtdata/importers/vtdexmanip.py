"""``vtdata import-vtdexmanip DIR --out STORE``: the released VTDexManip / M2VTP layout into a store.

The release layout::

    videos/<id>/<id>_idx=<i>.png   one PNG per frame, i = 0..n-1
    tactile/<id>.pkl               a pickle of n glove grids (4 rows x 5 columns of floats), one per frame
    info/*.json                    {"id": <id>, "class_id": <int>, optional "fps": <number>}

Grid values are already normalised in the prior work, so they are stored as ``tactile_raw`` as they are
and binarised against the threshold directly (default: the layout's glove threshold, 0.2). Grids map to
the 20-vector through the layout (``load_layout().grid_to_vector``), never through a hand-written order.

The pickles are untrusted input: they are read by :mod:`vtdata.importers.pickles`, which runs and
imports nothing; sizes are bounded here before anything is parsed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import re
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vtdata.images import ImageFitter, decode_image, jpeg_bytes, refusal
from vtdata.importers.pickles import MAX_GRIDS, grids_from, restricted_loads
from vtdata.ingest.command import print_report
from vtdata.ingest.flags import add_flags, option, options_from_args
from vtdata.ingest.frames import Aligned, Returning, frames_of, streams_table
from vtdata.ingest.options import shard_bytes_of, shard_mb
from vtdata.ingest.run import IngestReport, SessionOutcome
from vtdata.layout import Layout, load_layout
from vtdata.readers.records import Image
from vtdata.store.record import SessionRecord
from vtdata.store.split import split_for
from vtdata.store.writer import Writer
from vtdata.tasks import task_info, task_names

SOURCE_FORMAT = "vtdexmanip"
MAX_PICKLE_BYTES = 256 << 20  # a tactile pickle larger than this is refused unread
PICKLE_BYTES_PER_GRID = 1 << 10  # a plain 4x5 grid pickles to 200-600 bytes (protocol 5 to 0)
PICKLE_BYTES_BASE = 64 << 10
GRIDS_PER_PNG, GRIDS_EXTRA = 2, 100  # a session's pickle may hold up to 2 grids per PNG frame, plus 100
MAX_INFO_BYTES = 1 << 20
MAX_PNG_BYTES = 64 << 20
DEFAULT_FPS = 30.0  # frame i at i * 33_333_333 ns unless the info gives "fps"
_PNG_NAME = re.compile(r"^(?P<id>.+)_idx=(?P<i>\d{1,9})\.png$")
_SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-.]{0,199}$")  # ids name files: no separators, no '..'


def load_grids(path: Path, layout: Layout, data: bytes | None = None, max_grids: int | None = None) -> np.ndarray:
    """The grids of one tactile pickle, validated against the layout's grid shape (at most ``max_grids``)."""
    data = read_bounded(path, MAX_PICKLE_BYTES, "pickle") if data is None else data
    obj = restricted_loads(data, str(path))
    if max_grids is not None and isinstance(obj, list | tuple) and len(obj) > max_grids:  # before any array is made
        raise ValueError(f"{path}: {len(obj)} grids, more than the {max_grids} accepted for this session's "
                         f"PNG frames ({GRIDS_PER_PNG} per frame + {GRIDS_EXTRA})")
    return grids_from(obj, str(path), layout.grid_shape)


def pickle_bounds(n_png: int) -> tuple[int, int]:
    """``(grids, bytes)``: what the tactile pickle of a session with ``n_png`` PNG frames may hold, checked
    before it is unpickled (bytes: the unpickled lists take up to ~30 times the file's size) and after
    (grids: before any array is made of them). Generous for any plain list of grids (about 4 times what
    one needs), tight enough that a pickle cannot cost much more memory than the session's frames."""
    grids = min(MAX_GRIDS, GRIDS_PER_PNG * n_png + GRIDS_EXTRA)
    return grids, min(MAX_PICKLE_BYTES, PICKLE_BYTES_BASE + PICKLE_BYTES_PER_GRID * grids)


def read_bounded(path: Path, limit: int, what: str, why: str = "") -> bytes:
    """A regular file's bytes, refused (unread past ``limit``) when larger; ``why`` explains the limit."""
    if not path.is_file():
        raise ValueError(f"{path}: not a regular file")
    if path.stat().st_size > limit:
        raise ValueError(f"{path}: {path.stat().st_size} bytes, larger than the {_size(limit)} limit for a {what}{why}")
    with open(path, "rb") as fh:
        data = fh.read(limit + 1)
    if len(data) > limit:  # grew while we looked
        raise ValueError(f"{path}: larger than the {_size(limit)} limit for a {what}{why}")
    return data


def _size(n: int) -> str:
    return f"{n >> 20} MB" if n >= 1 << 20 else f"{n >> 10} KB"


# -- discovery ---------------------------------------------------------------------------------------------
@dataclass
class Candidate:
    """One session of the release tree; ``error`` when it cannot be imported at all."""

    name: str
    info_path: Path | None = None
    info: dict = field(default_factory=dict)
    pickle_path: Path | None = None
    video_dir: Path | None = None
    error: str | None = None


def _read_info(path: Path) -> tuple[str, dict]:
    try:
        doc = json.loads(read_bounded(path, MAX_INFO_BYTES, "info file"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object with 'id' and 'class_id', found {type(doc).__name__}")
    sid = doc.get("id")
    if isinstance(sid, bool) or not isinstance(sid, str | int):
        raise ValueError(f"{path}: 'id' must be a string or an integer, found {sid!r}"[:200])
    sid = str(sid)
    if not _SAFE_ID.match(sid) or ".." in sid:
        raise ValueError(f"{path}: id {sid!r} is not a safe file name (letters, digits, '_', '-', '.')"[:200])
    cls = doc.get("class_id")
    if isinstance(cls, bool) or not isinstance(cls, int):
        raise ValueError(f"{path}: 'class_id' must be an integer, found {cls!r}"[:200])
    fps = doc.get("fps")
    if fps is not None and (isinstance(fps, bool) or not isinstance(fps, int | float) or not 0 < fps <= 10_000
                            or not math.isfinite(fps)):
        raise ValueError(f"{path}: 'fps' must be a number within (0, 10000], found {fps!r}"[:200])
    return sid, doc


def discover(root: Path) -> list[Candidate]:
    """Every session named by an info file, a pickle or a PNG folder, in id order."""
    root = Path(root)
    parts = {name: root / name for name in ("videos", "tactile", "info")}
    if not root.is_dir() or not any(p.is_dir() for p in parts.values()):
        raise ValueError(f"{root}: not a VTDexManip tree (expected folders videos/, tactile/ and info/)")
    by_id: dict[str, Candidate] = {}
    broken: list[Candidate] = []
    if parts["info"].is_dir():
        for path in sorted(parts["info"].glob("*.json")):
            try:
                sid, doc = _read_info(path)
            except (ValueError, OSError) as exc:
                broken.append(Candidate(path.name, info_path=path, error=str(exc)))
                continue
            if sid in by_id:
                broken.append(Candidate(path.name, info_path=path,
                                        error=f"{path}: id {sid!r} is also given by {by_id[sid].info_path}"))
                continue
            by_id[sid] = Candidate(sid, info_path=path, info=doc)
    pickles = {p.stem: p for p in sorted(parts["tactile"].glob("*.pkl"))} if parts["tactile"].is_dir() else {}
    videos = {p.name: p for p in sorted(parts["videos"].iterdir()) if p.is_dir()} if parts["videos"].is_dir() else {}
    for sid in sorted(set(by_id) | set(pickles) | set(videos)):
        cand = by_id.setdefault(sid, Candidate(sid))
        cand.pickle_path = pickles.get(sid)
        cand.video_dir = videos.get(sid)
        if cand.info_path is None:
            found = cand.pickle_path or cand.video_dir
            cand.error = f"{found}: no info/*.json gives the id {sid!r}"
        elif cand.pickle_path is None:
            cand.error = f"{parts['tactile'] / (sid + '.pkl')}: missing (the tactile pickle of {cand.info_path.name})"
        elif cand.video_dir is None:
            cand.error = f"{parts['videos'] / sid}: missing PNG folder (the frames of {cand.info_path.name})"
    return [by_id[k] for k in sorted(by_id)] + broken


def list_pngs(folder: Path, sid: str) -> tuple[list[tuple[int, Path]], list[str]]:
    """``(index, path)`` sorted numerically by ``_idx=<i>``, and warnings about names that do not fit."""
    found: dict[int, Path] = {}
    strangers = 0
    warnings: list[str] = []
    for p in folder.iterdir():
        m = _PNG_NAME.match(p.name)
        if not m or m["id"] != sid or not p.is_file():
            strangers += p.suffix.lower() == ".png"
            continue
        i = int(m["i"])
        if i in found:
            raise ValueError(f"{folder}: two PNGs for frame {i}: {found[i].name} and {p.name}")
        found[i] = p
    if strangers:
        warnings.append(f"{folder}: {strangers} PNG file(s) not named {sid}_idx=<i>.png are ignored")
    pngs = sorted(found.items())
    if pngs and [i for i, _ in pngs] != list(range(len(pngs))):
        missing = len(range(pngs[-1][0] + 1)) - len(pngs)
        warnings.append(f"{folder}: frame indices are not 0..{len(pngs) - 1} ({missing} missing up to {pngs[-1][0]}); "
                        "each PNG is paired with the grid of its own index")
    return pngs, warnings


# -- options, one session ----------------------------------------------------------------------------------
def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError("must be a finite number")
    return value


@dataclass
class ImportOptions:
    """What shapes an import; each field is also a flag of ``vtdata import-vtdexmanip``."""

    image_size: int = option(224, "stored image size in pixels (square, center crop)", within=(16, 4096))
    jpeg_quality: int = option(90, "JPEG quality of stored frames", within=(1, 100))
    threshold: float | None = option(None, "binarisation threshold on the normalised grid values (default: the "
                                     "layout's glove threshold, 0.2)", type=float, convert=_finite)
    task: str | None = option(None, "task of every session (default: none)", choices=task_names)
    split_seed: int = option(0, "seed of the per-session train/val split")
    val_fraction: float = option(0.2, "fraction of sessions in the val split")
    shard_bytes: int = option(256 << 20, "target shard size in MB", flag="--shard-mb", type=float, shown=shard_mb,
                              convert=shard_bytes_of)

    def fingerprint(self, layout: Layout) -> dict:
        return {"importer": SOURCE_FORMAT, "image_size": self.image_size, "crop": "center",
                "jpeg_quality": self.jpeg_quality, "threshold": self.threshold_for(layout), "task": self.task,
                "split_seed": self.split_seed, "val_fraction": self.val_fraction}

    def threshold_for(self, layout: Layout) -> float:
        return float(layout.glove_threshold if self.threshold is None else self.threshold)


class _NoFrames(ValueError):
    pass


def content_digest(pickle_bytes: bytes, pngs: list[tuple[int, Path]]) -> str:
    """sha256 over the pickle's bytes and, in frame order, each PNG's index and sha256."""
    h = hashlib.sha256(pickle_bytes)
    for i, p in pngs:
        h.update(f"{i}:".encode())
        h.update(hashlib.sha256(read_bounded(p, MAX_PNG_BYTES, "PNG frame")).digest())
    return h.hexdigest()


def _encode(path: Path, opts: ImportOptions) -> tuple[bytes | None, str | None]:
    """The stored JPEG of a PNG frame; None and why not (None: it does not decode)."""
    try:
        data = read_bounded(path, MAX_PNG_BYTES, "PNG frame")
    except (ValueError, OSError) as exc:
        return None, str(exc).removeprefix(f"{path}: ")
    image = Image("png", data)
    why = refusal(image)  # its header's size, before anything is decoded
    if why is not None:
        return None, why
    img = decode_image(image)
    if img is None:
        return None, None
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        return None, None
    return jpeg_bytes(ImageFitter(opts.image_size, "center").fit(img), opts.jpeg_quality), None


def import_session(cand: Candidate, writer: Writer, opts: ImportOptions, layout: Layout,
                   disable: bool | None = None) -> SessionOutcome:
    """One candidate into the writer; every failure becomes a ``failed`` outcome naming the file."""
    if cand.error:
        return SessionOutcome(cand.name, "failed", message=cand.error)
    warnings: list[str] = []
    try:
        pngs, warnings = list_pngs(cand.video_dir, cand.name)
        if not pngs:
            raise ValueError(f"{cand.video_dir}: no PNG frames named {cand.name}_idx=<i>.png")
        max_grids, max_bytes = pickle_bounds(len(pngs))
        pickle_bytes = read_bounded(cand.pickle_path, max_bytes, "tactile pickle",
                                    f" of {len(pngs)} PNG frames (at most {max_grids} grids); refused unread")
        digest = content_digest(pickle_bytes, pngs)
        sid = digest[:16]
        if writer.has_session(sid):
            return SessionOutcome(cand.name, "present", sid)
        grids = load_grids(cand.pickle_path, layout, pickle_bytes, max_grids)
        del pickle_bytes
    except (ValueError, OSError) as exc:
        return SessionOutcome(cand.name, "failed", message=str(exc), warnings=warnings)
    raw = layout.grid_to_vector(grids).astype(np.float32)  # (n, 20) in layout order
    n_grids = len(raw)
    if len(pngs) != n_grids:
        warnings.append(f"{cand.video_dir}: {len(pngs)} PNG frames but {n_grids} tactile grids in "
                        f"{cand.pickle_path.name}; storing {min(len(pngs), n_grids)} frames")
    frames = [(i, p) for i, p in pngs if i < n_grids]
    if not frames:
        return SessionOutcome(cand.name, "failed", sid, message=f"{cand.pickle_path}: nothing to store "
                              f"({len(pngs)} PNG frames, {n_grids} tactile grids)", warnings=warnings)
    binary = (raw > opts.threshold_for(layout)).astype(np.uint8)
    period = int(round(1e9 / float(cand.info.get("fps") or DEFAULT_FPS)))
    task_id = task_info(opts.task).id if opts.task else None
    record = SessionRecord(
        session_id=sid, kind="glove", source_path=str(cand.pickle_path), source_sha256=digest,
        source_format=SOURCE_FORMAT, profile=SOURCE_FORMAT,
        topics=json.dumps({"camera": str(cand.video_dir), "tactile": str(cand.pickle_path),
                           "info": str(cand.info_path)}, sort_keys=True),
        task=opts.task, task_id=task_id, subject=None, object=f"class-{cand.info['class_id']}",
        layout=layout.id, calibration=None, camera_info=None,
        split=split_for(sid, opts.split_seed, opts.val_fraction), round=None,
        start_ns=0, end_ns=0, duration_s=0.0,  # of the frames stored: set once they are written
        n_tactile=n_grids, n_joints=0, frames_dropped_sync=max(0, len(pngs) - len(frames)),
        messages_dropped=0, messages_reordered=0, tactile_gap_max_ns=period if n_grids > 1 else 0, clock_offset_ns=0,
        image_height=opts.image_size, image_width=opts.image_size,
        options=json.dumps(opts.fingerprint(layout), sort_keys=True),
    )
    t = np.arange(n_grids, dtype=np.int64) * period  # grid i belongs to PNG i

    def encoded() -> Iterator[tuple]:
        warned = False
        for i, path in tqdm(frames, desc=cand.name[:30], unit="frame", leave=False, disable=disable):
            jpg, why = _encode(path, opts)
            if why is not None:  # each refused frame by name
                warnings.append(f"{path}: {why}; the frame is dropped")
            elif jpg is None and not warned:
                warnings.append(f"{path}: cannot be decoded as an image; such frames are dropped")
                warned = True
            yield i, jpg, None, None

    written = Returning(frames_of(encoded(), Aligned(t, raw, binary, None), sid, task_id))

    def produce() -> Iterator:
        yield from written
        counts = written.value
        if not counts.written:
            raise _NoFrames(f"{cand.video_dir}: none of {len(frames)} PNG frames could be decoded")
        record.frames_dropped_decode = counts.dropped_decode
        record.start_ns, record.end_ns = counts.first_ns, counts.last_ns
        record.duration_s = (counts.last_ns - counts.first_ns) / 1e9

    try:
        n = writer.add_session(record, produce(), streams_table(sid, t, t, raw))
    except (ValueError, OSError) as exc:  # the writer has cut the session off its shard
        return SessionOutcome(cand.name, "failed", sid, message=str(exc), warnings=warnings)
    return SessionOutcome(cand.name, "ingested", sid, n, record.frames_dropped_decode + record.frames_dropped_sync,
                          0, record.duration_s, warnings=warnings)


def import_vtdexmanip(root: str | Path, store: str | Path, opts: ImportOptions | None = None,
                      progress: bool | None = None) -> IngestReport:
    """Import every session of a VTDexManip tree into ``store``; failures are reported, never fatal."""
    opts = opts or ImportOptions()
    t0 = time.perf_counter()
    layout = load_layout("glove20")
    candidates = discover(Path(root))
    report = IngestReport()
    disable = None if progress is None else not progress
    with Writer(store, shard_bytes=opts.shard_bytes, layout=layout.id, created_by="vtdata import-vtdexmanip",
                image_size=(opts.image_size, opts.image_size)) as writer:
        for cand in tqdm(candidates, desc="import-vtdexmanip", unit="session", disable=disable):
            report.outcomes.append(import_session(cand, writer, opts, layout, disable))
    report.seconds = time.perf_counter() - t0
    return report


# -- command line ------------------------------------------------------------------------------------------
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "import-vtdexmanip",
        help="import a released VTDexManip / M2VTP dataset folder into a store",
        description="Import the prior work's released layout (videos/<id>/<id>_idx=<i>.png, tactile/<id>.pkl with "
        "one 4x5 glove grid per frame, info/*.json with id and class_id) into a store. Pickles are untrusted: "
        "only plain lists of numbers are accepted, nothing is imported or called. Frames are paired by index, "
        "timed at 30 Hz unless the info gives fps, center-cropped and resized. Sessions already in the store are "
        "skipped; a malformed session is reported and the others go on (exit status 1).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("dir", type=Path, help="the dataset folder (holding videos/, tactile/, info/)")
    p.add_argument("--out", required=True, type=Path, help="store folder (created or appended to)")
    add_flags(p, ImportOptions)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    opts = options_from_args(ImportOptions, args, "vtdata import-vtdexmanip")
    try:
        report = import_vtdexmanip(args.dir, args.out, opts, progress=False if args.no_progress else None)
    except ValueError as exc:
        raise SystemExit(f"vtdata import-vtdexmanip: {exc}") from None
    except KeyboardInterrupt:
        print("interrupted: complete sessions are in the store; run again to continue", file=sys.stderr)
        return 130
    print_report(report, sys.stdout, sys.stderr, verb="imported")
    return 1 if report.failed else 0
