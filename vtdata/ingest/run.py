"""Ingest many recordings into one store: discovery, per-session processing, one writer, a report."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from itertools import chain, groupby
from pathlib import Path

import pyarrow as pa
from tqdm import tqdm

from vtdata.ingest.images import FLUSH, ImagePool, ImageSpec, LocalImages
from vtdata.ingest.options import Binarizer, IngestOptions
from vtdata.ingest.session import (
    Plan,
    frames_of,
    plan_session,
    planned_camera,
    session_id_for,
    split_for,
    task_of,
)
from vtdata.layout import load_layout
from vtdata.memory import release_freed_memory
from vtdata.profiles import ProfileMismatch, detect, load_profile
from vtdata.readers import SourceError, find_sources, open_source
from vtdata.store.staged import StagedTable
from vtdata.store.writer import Writer


@dataclass
class SessionOutcome:
    source: str
    status: str  # ingested | present | failed
    session_id: str | None = None
    frames: int = 0
    dropped_frames: int = 0
    dropped_messages: int = 0
    duration_s: float = 0.0
    repaired: bool = False
    truncated: bool = False
    message: str = ""
    warnings: list[str] = field(default_factory=list)


@dataclass
class IngestReport:
    outcomes: list[SessionOutcome] = field(default_factory=list)
    seconds: float = 0.0

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)

    @property
    def failed(self) -> int:
        return self.count("failed")


# -- one session -----------------------------------------------------------------------------------------
@dataclass
class Prepared:
    """A source opened, matched to roles and planned (pass 1 done); ready for pass 2."""

    source: object
    roles: dict[str, str]
    plan: Plan
    session: dict
    task_id: int | None


def prepare(path: Path, opts: IngestOptions, known: Callable[[str], bool],
            stage: Callable[[pa.Table], StagedTable] | None = None) -> Prepared | SessionOutcome:
    """Open, identify, skip if present, plan. Failures become outcomes, never exceptions.

    ``stage`` (the writer's :meth:`~vtdata.Writer.stage_streams`) moves the full-rate streams to disk
    until the session is published, so pass 2 runs without them in memory."""
    try:
        source = open_source(path)
        profile = load_profile(opts.profile) if opts.profile else None
        roles = detect(source.topics, profile, source=str(path))
        sha = source.sha256()
        sid = session_id_for(sha)
        if known(sid):
            return SessionOutcome(str(path), "present", sid)
        layout = load_layout()
        binarize = Binarizer(layout, opts)
        plan = plan_session(source, roles, layout, opts, binarize, sid)
    except (SourceError, ProfileMismatch, ValueError, OSError) as exc:
        return SessionOutcome(str(path), "failed", message=str(exc))
    except Exception as exc:  # noqa: BLE001 (a hostile file can break a decoder in any way; the run goes on)
        return SessionOutcome(str(path), "failed", message=f"{path}: unexpected {type(exc).__name__} while reading: {exc}")
    if len(plan.frame_stamps) == 0:
        why = "no camera frames" if plan.counts.get("camera", 0) == 0 else (
            f"none of {plan.counts['camera']} camera frames has a tactile sample within {opts.tolerance_ms} ms "
            f"({plan.counts['tactile']} valid tactile messages)")
        return SessionOutcome(str(path), "failed", sid, message=f"{path}: nothing to store: {why}",
                              warnings=plan.warnings + list(source.stats.warnings))
    if stage is not None and plan.streams.num_rows:
        try:
            plan.streams = stage(plan.streams)
        except OSError as exc:
            return SessionOutcome(str(path), "failed", sid, message=f"{path}: staging its streams failed: {exc}")
    release_freed_memory()  # pass 1's temporaries: freed, but resident until trimmed (70 MB of 30 minutes)
    task, task_id = task_of(opts, plan)
    stamps = plan.frame_stamps
    session = {
        "session_id": sid, "kind": plan.session_info.get("kind", "glove"), "source_path": str(path),
        "source_sha256": sha, "source_format": source.format, "profile": opts.profile or "auto",
        "topics": json.dumps(roles, sort_keys=True), "task": task, "task_id": task_id,
        "subject": plan.session_info.get("subject"), "object": plan.session_info.get("object"),
        "layout": layout.id, "calibration": json.dumps(binarize.calibration) if binarize.calibration else None,
        "camera_info": json.dumps(plan.camera_info) if plan.camera_info else None,
        "split": split_for(sid, opts.split_seed, opts.val_fraction), "round": None,
        "start_ns": int(stamps[0]), "end_ns": int(stamps[-1]), "duration_s": float((stamps[-1] - stamps[0]) / 1e9),
        "n_tactile": plan.counts["tactile"], "n_joints": plan.counts["joints"],
        "frames_dropped_sync": plan.sync.frames_dropped_sync,
        "messages_dropped": plan.counts["tactile_wrong_length"] + plan.counts["tactile_nonfinite"] + plan.counts["joints_bad"],
        "messages_reordered": plan.sync.messages_reordered, "tactile_gap_max_ns": plan.sync.tactile_gap_max_ns,
        "clock_offset_ns": plan.sync.clock_offset_ns, "image_height": opts.image_size, "image_width": opts.image_size,
        "options": json.dumps(opts.fingerprint(), sort_keys=True),
    }
    return Prepared(source, roles, plan, session, task_id)


def finish_session(prep: Prepared) -> dict:
    """Counts known only after pass 2 (and after the readers' recovery)."""
    s, first, second = prep.session, prep.plan.read_stats, prep.source.stats
    s["truncated"] = bool(first.truncated or second.truncated)
    s["repaired"] = bool(first.repaired or second.repaired)
    # both passes meet the same lost chunks; count them once
    s["messages_lost"] = int(max(first.messages_lost, second.messages_lost))
    s["messages_dropped"] += int(max(first.undecodable, second.undecodable))
    s["frames_dropped_decode"] = int(s.get("frames_dropped_decode", 0)) + int(s.pop("frames_missing_pass2", 0))
    return s


def outcome_of(prep: Prepared, n_frames: int) -> SessionOutcome:
    s = prep.session
    return SessionOutcome(
        s["source_path"], "ingested", s["session_id"], n_frames,
        s["frames_dropped_decode"] + s["frames_dropped_sync"], s["messages_dropped"] + s["messages_lost"],
        s["duration_s"], s["repaired"], s["truncated"], warnings=prep.plan.warnings + list(prep.source.stats.warnings))


# -- the run -----------------------------------------------------------------------------------------------
def ingest(paths: Sequence[str | Path], store: str | Path, opts: IngestOptions, workers: int = 1,
           progress: bool | None = None) -> IngestReport:
    """Ingest every recording under ``paths`` into ``store``; failures are reported, never fatal."""
    t0 = time.perf_counter()
    report = IngestReport()
    sources = find_sources(paths)
    disable = None if progress is None else not progress
    images = ImagePool(workers) if workers > 1 and sources else LocalImages()
    try:
        with Writer(store, shard_bytes=opts.shard_bytes, image_size=(opts.image_size, opts.image_size)) as writer:
            overall = tqdm(total=len(sources), desc="ingest", unit="session", disable=disable)
            _ingest_sessions(sources, writer, opts, images, disable, report, overall)
            overall.close()
    finally:
        images.close()
    report.seconds = time.perf_counter() - t0
    return report


def _ingest_sessions(sources, writer: Writer, opts: IngestOptions, images: LocalImages, disable, report: IngestReport,
                     overall) -> None:
    """Sessions in order through one writer, their frames through one image pipeline: the pictures of
    the next session are already being encoded while this one is finished (a pipeline drained at every
    session's end left the image workers idle for a tenth of a run)."""
    spec = ImageSpec(opts.image_size, opts.crop, opts.jpeg_quality)
    # The next session's first pass (pure Python: tactile and joint messages) runs in a thread while
    # this session's images are encoded (OpenCV releases the GIL; with --workers, other processes do).
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="vtdata-plan") as planner:
        encoded = images.map(spec, _pass2_inputs(sources, opts, writer, planner))
        for k, group in groupby(encoded, key=lambda item: item[0][0]):
            report.outcomes.append(_write_session(sources[k], group, writer, opts, disable))
            overall.update()


def _pass2_inputs(sources, opts: IngestOptions, writer: Writer, planner: ThreadPoolExecutor) -> Iterator[tuple]:
    """``((k, prep, rank, record), image, mask)`` for every planned frame of every session, in order;
    each session closed by ``((k, prep, None, None), None, None)``, also for one that has no frames."""
    upcoming = planner.submit(prepare, sources[0], opts, writer.has_session, writer.stage_streams) if sources else None
    for k in range(len(sources)):
        if not upcoming.done():
            yield FLUSH  # while the next session's first pass runs, this one's last frames are finished
        prep = upcoming.result()
        if k + 1 < len(sources):
            upcoming = planner.submit(prepare, sources[k + 1], opts, writer.has_session, writer.stage_streams)
        if isinstance(prep, Prepared):
            for (r, rec), image, mask in planned_camera(prep.source, prep.roles, prep.plan, prep.session):
                yield (k, prep, r, rec), image, mask
        yield (k, prep, None, None), None, None


def _write_session(path: Path, group: Iterator[tuple], writer: Writer, opts: IngestOptions, disable) -> SessionOutcome:
    """Write one session from its share of the image pipeline's output (ending with its end marker)."""
    first = next(group)
    prep = first[0][1]
    if isinstance(prep, SessionOutcome):
        return prep
    session = prep.session
    if writer.has_session(session["session_id"]):  # the same recording twice in one run
        for _ in group:
            pass
        if isinstance(prep.plan.streams, StagedTable):
            writer.discard_staged(prep.plan.streams)
        return SessionOutcome(str(path), "present", session["session_id"])

    def encoded():
        for (_, _, r, rec), jpg, png in chain([first], group):
            if r is None:
                return
            yield (r, rec), jpg, png

    frames = frames_of(encoded(), prep.plan, opts, session, prep.task_id)
    bar = tqdm(frames, total=len(prep.plan.frame_stamps), desc=path.name[:30], unit="frame", leave=False, disable=disable)

    def finished_frames():
        n = 0
        for frame in bar:
            n += 1
            yield frame
        finish_session(prep)
        if n == 0:  # every frame was undecodable: an empty session would be no data, reported as success
            raise _NothingDecoded

    try:
        n = writer.add_session(session, finished_frames(), prep.plan.streams)
    except _NothingDecoded:  # add_session wrote nothing (and discarded the staged streams)
        return SessionOutcome(str(path), "failed", session["session_id"], dropped_frames=len(prep.plan.frame_stamps),
                              message=f"{path}: nothing to store: none of the {len(prep.plan.frame_stamps)} planned frames "
                                      f"on {prep.roles['camera']} decodes as an image",
                              warnings=prep.plan.warnings + list(prep.source.stats.warnings))
    return outcome_of(prep, n)


class _NothingDecoded(Exception):
    """A session none of whose camera frames decodes."""
