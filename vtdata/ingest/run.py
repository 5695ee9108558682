"""Ingest many recordings into one store: discovery, per-session processing, one writer, a report."""

from __future__ import annotations

import errno
import json
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from itertools import chain, groupby
from pathlib import Path

import pyarrow as pa
from tqdm import tqdm

from vtdata.ingest.align import camera_times
from vtdata.ingest.cameras import extra_roles, plan_extra
from vtdata.ingest.frames import FrameCounts, Returning, frames_of
from vtdata.ingest.images import FLUSH, ImagePool, ImageSpec, LocalImages
from vtdata.ingest.options import Binarizer, IngestOptions, check_options, open_writer, store_layout
from vtdata.ingest.pass2 import planned_camera
from vtdata.ingest.session import Plan, plan_session, session_id_for, task_of
from vtdata.memory import release_freed_memory
from vtdata.profiles import ProfileMismatch, detect, load_profile, spelling_warnings
from vtdata.readers import SourceError, open_source
from vtdata.readers.discover import Found, survey
from vtdata.store.lock import StoreLock
from vtdata.store.manifest import MANIFEST, load_manifest
from vtdata.store.record import SessionRecord, world_of
from vtdata.store.remote import RemoteLock, is_url
from vtdata.store.rows import RowError
from vtdata.store.split import split_for
from vtdata.store.staged import StagedTable
from vtdata.store.writer import Writer


@dataclass
class SessionOutcome:
    """One recording's line of the ingest report. ``repaired`` and ``truncated`` are the session's
    ``sessions.repaired`` and ``sessions.truncated`` (one definition each: the readers' recovery, see
    :func:`finish_session`); the report's totals count exactly these. ``dropped_frames``: frames the
    recording holds that were read and not stored (undecodable, or no tactile within tolerance), not
    frames a recorder never wrote. ``clock_offset_ms``: ``sessions.clock_offset_ns`` (estimated or given)."""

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
    clock_offset_ms: float | None = None
    dropped_samples: int = 0
    """Masks and extra-camera pictures of stored frames that could not be stored (``sessions.masks_dropped``
    + ``sessions.pictures_dropped``)."""
    roles_lost: list[str] = field(default_factory=list)
    """Roles stored without any of their messages (``sessions.roles_lost``): work lost, exit status 1."""


@dataclass
class _StoreFailed(SessionOutcome):
    """A recording not stored because writing the store failed (a full disk, a quota, a file size
    limit, an I/O error): every recording after it would fail alike, so the run stops after it."""


@dataclass
class IngestReport:
    outcomes: list[SessionOutcome] = field(default_factory=list)
    seconds: float = 0.0
    warnings: list[str] = field(default_factory=list)  # about the run, not one recording (a folder without any)

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)

    @property
    def failed(self) -> int:
        return self.count("failed")

    @property
    def incomplete(self) -> int:
        """Sessions stored without a whole role (a stream the recording lists but none of it could be read)."""
        return sum(bool(o.roles_lost) for o in self.outcomes if o.status == "ingested")

    @property
    def lost_work(self) -> bool:
        """Whether the exit status must say that work was lost: a recording not stored, or stored without a role."""
        return bool(self.failed or self.incomplete)


# -- one session -----------------------------------------------------------------------------------------
@dataclass
class Prepared:
    """A source opened, matched to roles and planned (pass 1 done); ready for pass 2."""

    source: object
    roles: dict[str, str]
    plan: Plan
    record: SessionRecord  # its counts of pass 2 are filled in by finish_session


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
        layout = store_layout(opts)
        if len(layout) == 0:  # a store without touch: no tactile role, whatever the recording holds
            roles.pop("tactile", None)
        binarize = Binarizer(layout, opts)
        plan = plan_session(source, roles, layout, opts, binarize, sid)  # checks the session info (ValueError)
        if profile is not None:  # a profile topic '/a/b' where the recording has 'a/b' (or the other way round)
            plan.warnings += spelling_warnings(source.topics, profile, roles)
    except (SourceError, ProfileMismatch, ValueError, OSError) as exc:
        return SessionOutcome(str(path), "failed", message=str(exc))
    except Exception as exc:  # noqa: BLE001 (a hostile file can break a decoder in any way; the run goes on)
        return SessionOutcome(str(path), "failed", message=f"{path}: unexpected {type(exc).__name__} while reading: {exc}")
    try:
        return _planned(path, opts, stage, source, roles, sha, sid, layout, binarize, plan)
    except Exception as exc:  # noqa: BLE001 (whatever a recording holds fails that recording, not the run;
        # streams it staged are discarded when the writer closes)
        return SessionOutcome(str(path), "failed", sid, message=f"{path}: unexpected {type(exc).__name__} while "
                              f"planning: {exc}")


def _planned(path, opts, stage, source, roles, sha, sid, layout, binarize, plan) -> Prepared | SessionOutcome:
    """:func:`prepare` after pass 1: refuse a plan with no frames, stage its streams, make its record."""
    if len(plan.frame_stamps) == 0:
        why = ("no touch messages to make frames of (a profile without a camera)" if "camera" not in roles else
               "no camera frames") if plan.counts.get("camera", 0) == 0 else (
            f"none of {plan.counts['camera']} camera frames has a tactile sample within {opts.tolerance_ms} ms "
            f"({plan.counts['tactile']} valid tactile messages)")
        return SessionOutcome(str(path), "failed", sid, message=f"{path}: nothing to store: {why}",
                              warnings=plan.warnings + list(source.stats.warnings))
    if stage is not None and plan.streams.num_rows:
        try:
            plan.streams = stage(plan.streams)
        except OSError as exc:  # the store's disk: the next recordings would fail alike
            return _StoreFailed(str(path), "failed", sid, message=f"{path}: not stored: staging its streams in the "
                                f"store failed ({_os_error(exc)})")
    if extra_roles(roles):  # the cameras beside the clock: their pictures for the kept frames, spilled to disk
        plan.extras = plan_extra(source, roles, plan.frame_stamps, camera_times, int(opts.tolerance_ms * 1e6),
                                 opts.image_size, opts.crop, opts.jpeg_quality, plan.warnings)
    release_freed_memory()  # pass 1's temporaries: freed, but resident until trimmed (70 MB of 30 minutes)
    task, task_id = task_of(opts, plan)
    stamps = plan.frame_stamps
    record = SessionRecord(
        session_id=sid, kind=plan.session_info.get("kind", "glove"), source_path=str(path), source_sha256=sha,
        source_format=source.format, profile=opts.profile or "auto", topics=json.dumps(roles, sort_keys=True),
        task=task, task_id=task_id, subject=plan.session_info.get("subject"), object=plan.session_info.get("object"),
        layout=layout.id, calibration=json.dumps(binarize.calibration) if binarize.calibration else None,
        camera_info=json.dumps(plan.camera_info) if plan.camera_info else None,
        split=split_for(sid, opts.split_seed, opts.val_fraction, fixed=opts.split), round=None,
        start_ns=int(stamps[0]), end_ns=int(stamps[-1]), duration_s=float((stamps[-1] - stamps[0]) / 1e9),
        n_tactile=plan.counts["tactile"], n_joints=plan.counts["joints"],
        frames_dropped_sync=plan.sync.frames_dropped_sync, messages_dropped=plan.messages_invalid,
        messages_reordered=plan.sync.messages_reordered, tactile_gap_max_ns=plan.sync.tactile_gap_max_ns,
        clock_offset_ns=plan.sync.clock_offset_ns, frames_stamp_fallback=plan.counts["frames_stamp_fallback"],
        frames_stamp_nudged=plan.counts["frames_stamp_nudged"], roles_lost=json.dumps(plan.roles_lost) if plan.roles_lost else None,
        image_height=opts.image_size if "camera" in roles else 0, image_width=opts.image_size if "camera" in roles else 0,
        options=json.dumps(opts.fingerprint(), sort_keys=True), world=world_of(plan.session_info),
    )
    return Prepared(source, roles, plan, record)


def finish_session(prep: Prepared, counts: FrameCounts, missing: int) -> SessionRecord:
    """Fill in the counts known only after pass 2: the frame generator's ``counts``, the ``missing``
    planned frames that pass 2 never met, and the readers' recovery in both passes."""
    rec, first, second = prep.record, prep.plan.read_stats, prep.source.stats
    rec.truncated = bool(first.truncated or second.truncated)
    rec.repaired = bool(first.repaired or second.repaired)
    # both passes meet the same lost chunks; count them once
    rec.messages_lost = int(max(first.messages_lost, second.messages_lost))
    rec.messages_dropped = prep.plan.messages_invalid + int(max(first.undecodable, second.undecodable))
    rec.frames_dropped_decode = counts.dropped_decode + missing
    rec.masks_dropped = counts.masks_dropped
    rec.pictures_dropped = sum(cam.dropped for cam in prep.plan.extras)
    return rec


def outcome_of(prep: Prepared, n_frames: int) -> SessionOutcome:
    r = prep.record
    return SessionOutcome(
        r.source_path, "ingested", r.session_id, n_frames, r.frames_dropped_decode + r.frames_dropped_sync,
        r.messages_dropped + r.messages_lost, r.duration_s, r.repaired, r.truncated,
        warnings=prep.plan.warnings + list(prep.source.stats.warnings), clock_offset_ms=r.clock_offset_ns / 1e6,
        dropped_samples=int(r.masks_dropped or 0) + int(r.pictures_dropped or 0), roles_lost=list(prep.plan.roles_lost))


# -- the run -----------------------------------------------------------------------------------------------
def ingest(paths: Sequence[str | Path] | Found, store: str | Path, opts: IngestOptions, workers: int = 1,
           progress: bool | None = None) -> IngestReport:
    """Ingest every recording under ``paths`` (or what :func:`~vtdata.readers.discover.survey` found)
    into ``store``; a failing recording is reported, never fatal.

    Before any work: an option wrong for every recording alike raises :class:`~vtdata.ingest.options.OptionError`,
    nothing to read at all (every path given missing, a dangling link, a FIFO..., or folders without
    recordings) :class:`~vtdata.readers.SourceError`, a store that another run is writing
    :class:`~vtdata.store.lock.StoreLocked` (the store's lock is held for the whole run), a store of
    another image size :class:`~vtdata.store.writer.StoreMismatch` (nothing is written), a store that
    cannot be created or locked :class:`OSError`. Among paths that can be read, one that cannot is a
    failed recording like any other (nothing is opened that is not a regular file or a folder).

    Writing the store failing during the run (a full disk, a file size limit, an I/O error) fails the
    recording being stored and ends the run: what was stored stays, the report says what was not, the
    writer's temporary files are removed. A run that publishes nothing into a store folder it created
    removes that folder again (and the parents it created), still holding the lock, so a failed first
    ingest leaves no empty store behind."""
    t0 = time.perf_counter()
    report = IngestReport()
    sources = checked_sources(paths, opts, report)
    created = None if is_url(store) else _first_missing(Path(store))
    disable = None if progress is None else not progress
    lock = (RemoteLock(store) if is_url(store) else StoreLock(store)).acquire()
    try:
        writer = open_writer(store, opts, lock)
        try:
            images = ImagePool(workers) if workers > 1 and sources else LocalImages()
            try:
                overall = tqdm(total=len(sources), desc="ingest", unit="session", disable=disable)
                _ingest_sessions(sources, writer, opts, images, disable, report, overall)
                overall.close()
            finally:
                images.close()
        finally:
            # complete sessions are published, also on Ctrl-C or an error in a later session
            try:
                writer.close()
            except OSError as exc:  # the writer has removed what it did not publish
                _not_published(report, store, f"publishing its shard failed ({_os_error(exc)})")
        if any(isinstance(o, _StoreFailed) for o in report.outcomes):
            _not_published(report, store, "its shard was not published: writing the store failed")
    finally:
        if created is not None and not (Path(store) / MANIFEST).exists():  # nothing was published
            shutil.rmtree(created, ignore_errors=True)
        lock.release()
    report.seconds = time.perf_counter() - t0
    return report


def checked_sources(paths: Sequence[str | Path] | Found, opts: IngestOptions, report: IngestReport) -> list[Path]:
    """The recordings to read, after the checks that come before any work (options, paths: see
    :func:`ingest`); folders without recordings become warnings of ``report``."""
    check_options(opts)
    found = paths if isinstance(paths, Found) else survey(paths)
    if mistakes := found.mistakes():
        raise SourceError("; ".join(mistakes))
    report.warnings += [f"{p}: no recordings (*.mcap, *.bag, rosbag2 folders) in this folder" for p in found.empty]
    return found.candidates


def _not_published(report: IngestReport, store: str | Path, why: str) -> None:
    """After a failure to write the store: the recordings reported as ingested that the manifest on disk
    does not list (their shard was still open) become failed ones."""
    try:
        listed = set((load_manifest(store) or {"sessions": []})["sessions"])
    except Exception:  # noqa: BLE001 (an unreadable manifest: nothing of this run can be counted as stored)
        listed = set()
    for o in report.outcomes:
        if o.status == "ingested" and o.session_id not in listed:
            o.status, o.frames, o.message = "failed", 0, f"{o.source}: not stored: {why}"


def _os_error(exc: OSError) -> str:
    """An OSError in words, with the store's advice for a full disk or a file size limit."""
    text = f"{exc.strerror or exc}" + (f": {exc.filename}" if exc.filename else "")
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        text += "; free space on the store's disk"
    elif exc.errno == errno.EFBIG:
        text += "; a file size limit (ulimit -f) or the file system's largest file"
    return text


def _first_missing(path: Path) -> Path | None:
    """The outermost of ``path`` and its parents that does not exist yet (None: ``path`` exists)."""
    if path.exists():
        return None
    path = path.absolute()
    while not path.parent.exists():
        path = path.parent
    return path


def _ingest_sessions(sources, writer: Writer, opts: IngestOptions, images: LocalImages, disable, report: IngestReport,
                     overall) -> None:
    """Sessions in order through one writer, their frames through one image pipeline: the pictures of
    the next session are already being encoded while this one is finished (a pipeline drained at every
    session's end left the image workers idle for a tenth of a run)."""
    spec = ImageSpec.of(opts)
    # The next session's first pass (pure Python: tactile and joint messages) runs in a thread while
    # this session's images are encoded (OpenCV releases the GIL; with --workers, other processes do).
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="vtdata-plan") as planner:
        inputs = _pass2_inputs(sources, opts, writer, planner)
        encoded = images.map(spec, inputs)
        try:
            for k, group in groupby(encoded, key=lambda item: item[0][0]):
                outcome = _write_session(sources[k], group, writer, opts, disable)
                report.outcomes.append(outcome)
                overall.update()
                if isinstance(outcome, _StoreFailed):  # writing the store failed: so would every further session
                    if rest := len(sources) - k - 1:
                        outcome.message += f"; the run stops here: {rest} more recording{'s' * (rest > 1)} not read"
                    break
        finally:
            encoded.close()
            inputs.close()


@dataclass(frozen=True)
class _SessionEnd:
    """The carry of a session's end marker in the image pipeline: what pass 2's reading counted."""

    missing: int = 0  # planned frames that pass 2 never met


def _pass2_inputs(sources, opts: IngestOptions, writer: Writer, planner: ThreadPoolExecutor) -> Iterator[tuple]:
    """``((k, prep, (rank, record)), image, mask)`` for every planned frame of every session, in order;
    each session closed by ``((k, prep, _SessionEnd), None, None)``, also for one that has no frames."""
    upcoming = planner.submit(prepare, sources[0], opts, writer.has_session, writer.stage_streams) if sources else None
    # the splits in the store and of this run's sessions so far: split_for gives a small store a val session
    splits = [s["split"] for s in writer.manifest["shards"] for _ in s.get("sessions") or [None]]
    for k in range(len(sources)):
        if not upcoming.done():
            yield FLUSH  # while the next session's first pass runs, this one's last frames are finished
        prep = upcoming.result()
        if isinstance(prep, Prepared):
            prep.record.split = split_for(prep.record.session_id, opts.split_seed, opts.val_fraction, splits,
                                          last=k == len(sources) - 1, fixed=opts.split)
            splits.append(prep.record.split)
        if k + 1 < len(sources) and not isinstance(prep, _StoreFailed):
            upcoming = planner.submit(prepare, sources[k + 1], opts, writer.has_session, writer.stage_streams)
        end = _SessionEnd()
        if isinstance(prep, Prepared) and "camera" not in prep.roles:  # frames without pictures: nothing to read
            for r in range(len(prep.plan.frame_stamps)):
                yield (k, prep, (r, None)), None, None
        elif isinstance(prep, Prepared):
            camera = Returning(planned_camera(prep.source, prep.roles, prep.plan))
            for planned, image, mask in camera:
                yield (k, prep, planned), image, mask
            end = _SessionEnd(camera.value)
        yield (k, prep, end), None, None
        if isinstance(prep, _StoreFailed):  # the run stops after it
            return


def _write_session(path: Path, group: Iterator[tuple], writer: Writer, opts: IngestOptions, disable) -> SessionOutcome:
    """Write one session from its share of the image pipeline's output (ending with its end marker)."""
    first = next(group)
    prep = first[0][1]
    if isinstance(prep, SessionOutcome):
        return prep
    record = prep.record
    if writer.has_session(record.session_id):  # the same recording twice in one run
        for _ in group:
            pass
        if isinstance(prep.plan.streams, StagedTable):
            writer.discard_staged(prep.plan.streams)
        return SessionOutcome(str(path), "present", record.session_id)

    def encoded():
        """``(rank, jpg, png, original)`` of the session's planned frames; returns its end marker."""
        for (_, _, carry), jpg, png in chain([first], group):
            if isinstance(carry, _SessionEnd):
                return carry
            r, rec = carry
            original = bytes(rec.payload.data) if jpg is not None and opts.keep_original and \
                rec.payload.format in ("jpeg", "jpg") else None
            yield r, jpg, png, original
        raise AssertionError("the image pipeline lost a session's end marker")

    pictures = Returning(encoded())
    frames = Returning(frames_of(pictures, prep.plan, record.session_id, record.task_id, camera="camera" in prep.roles))
    bar = tqdm(frames, total=len(prep.plan.frame_stamps), desc=path.name[:30], unit="frame", leave=False, disable=disable)

    produced: list[BaseException] = []  # what the frames raised (reading the recording), not the writer

    def finished_frames():
        try:
            yield from bar
        except BaseException as exc:
            produced.append(exc)
            raise
        finish_session(prep, frames.value, pictures.value.missing)
        if frames.value.written == 0:  # every frame was undecodable: an empty session would be no data, reported as success
            raise _NothingDecoded

    try:
        try:
            n = writer.add_session(record, finished_frames(), prep.plan.streams)
        finally:
            for cam in prep.plan.extras:  # their pictures are in the shard now (or the session failed)
                cam.close()
    except OSError as exc:  # writing the store (add_session wrote nothing of it and removed its temporaries)
        if produced and exc is produced[0]:
            raise
        return _StoreFailed(str(path), "failed", record.session_id, message=f"{path}: not stored: writing the store "
                            f"failed ({_os_error(exc)})", warnings=prep.plan.warnings + list(prep.source.stats.warnings))
    except RowError as exc:  # add_session wrote nothing of it; the sessions before and after are stored
        return SessionOutcome(str(path), "failed", record.session_id, message=f"{path}: {exc}",
                              warnings=prep.plan.warnings + list(prep.source.stats.warnings))
    except _NothingDecoded:  # add_session wrote nothing (and discarded the staged streams)
        return SessionOutcome(str(path), "failed", record.session_id, dropped_frames=len(prep.plan.frame_stamps),
                              message=f"{path}: nothing to store: none of the {len(prep.plan.frame_stamps)} planned frames "
                                      f"on {prep.roles['camera']} decodes as an image",
                              warnings=prep.plan.warnings + list(prep.source.stats.warnings))
    return outcome_of(prep, n)


class _NothingDecoded(Exception):
    """A session none of whose camera frames decodes."""
