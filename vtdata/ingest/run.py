"""Ingest many recordings into one store: discovery, per-session processing, one writer, a report."""

from __future__ import annotations

import json
import multiprocessing
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.parquet as pq
from tqdm import tqdm

from vtdata.ingest.options import Binarizer, IngestOptions
from vtdata.ingest.session import (
    Plan,
    plan_session,
    produce_frames,
    session_id_for,
    split_for,
    task_of,
)
from vtdata.layout import load_layout
from vtdata.profiles import ProfileMismatch, detect, load_profile
from vtdata.readers import SourceError, find_sources, open_source
from vtdata.store.writer import FrameRows, SampleTar, Writer, write_sample
from vtdata.tables import table_schema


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


def prepare(path: Path, opts: IngestOptions, known: Callable[[str], bool]) -> Prepared | SessionOutcome:
    """Open, identify, skip if present, plan. Failures become outcomes, never exceptions."""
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
    if len(plan.frame_stamps) == 0:
        why = "no camera frames" if plan.counts.get("camera", 0) == 0 else (
            f"none of {plan.counts['camera']} camera frames has a tactile sample within {opts.tolerance_ms} ms "
            f"({plan.counts['tactile']} valid tactile messages)")
        return SessionOutcome(str(path), "failed", sid, message=f"{path}: nothing to store: {why}",
                              warnings=plan.warnings + list(source.stats.warnings))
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


WORKER_PRELOAD = ["vtdata.ingest.run", "vtdata.readers.mcap_reader", "vtdata.readers.rosbags_reader",
                  "rosbags.typesys", "rosbags.serde", "zstandard"]


# -- workers: pass 2 in another process, written to a fragment the writer copies in ------------------------
def _fragment(path: str, opts: IngestOptions, known: frozenset, out_dir: str) -> tuple[SessionOutcome | None, str | None]:
    """Pass 1 and 2 of one session in a worker process, into a fragment the writer appends byte for byte:
    the samples as they will stand in the shard, and their frames rows (offsets relative to the fragment)."""
    prep = prepare(Path(path), opts, known.__contains__)
    if isinstance(prep, SessionOutcome):
        return prep, None
    frag = Path(tempfile.mkdtemp(prefix="frag-", dir=out_dir))
    sid, rows, pos = prep.session["session_id"], FrameRows(), 0
    with open(frag / "samples.tar", "wb") as fh:
        tar = SampleTar(fh)  # not closed: the shard's end-of-archive blocks come when the shard closes
        for i, frame in enumerate(produce_frames(prep.source, prep.roles, prep.plan, opts, prep.session, prep.task_id)):
            row = write_sample(tar, pos, sid, i, frame)
            pos += row.pop("_bytes")
            rows.append({**row, "split": "", "shard": ""})  # filled in by the writer
    frames = rows.table()
    session = finish_session(prep)
    (frag / "session.json").write_text(json.dumps({"session": session, "outcome": outcome_of(prep, frames.num_rows).__dict__}))
    pq.write_table(frames, frag / "frames.parquet")
    pq.write_table(prep.plan.streams, frag / "streams.parquet")
    return None, str(frag)


def _source_bytes(path: Path) -> int:
    """Size of a recording (a file, or a rosbag2 folder's files): the scheduling weight of its session."""
    path = Path(path)
    try:
        return path.stat().st_size if path.is_file() else sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    except OSError:
        return 0


def _worker_init() -> None:
    """One OpenCV thread per worker process: the processes are the parallelism."""
    import cv2

    cv2.setNumThreads(1)


# -- the run -----------------------------------------------------------------------------------------------
def ingest(paths: Sequence[str | Path], store: str | Path, opts: IngestOptions, workers: int = 1,
           progress: bool | None = None) -> IngestReport:
    """Ingest every recording under ``paths`` into ``store``; failures are reported, never fatal."""
    t0 = time.perf_counter()
    report = IngestReport()
    sources = find_sources(paths)
    disable = None if progress is None else not progress
    with Writer(store, shard_bytes=opts.shard_bytes, image_size=(opts.image_size, opts.image_size)) as writer:
        overall = tqdm(total=len(sources), desc="ingest", unit="session", disable=disable)
        if workers <= 1:
            _ingest_sequential(sources, writer, opts, disable, report, overall)
        else:
            _ingest_parallel(sources, writer, opts, workers, report, overall)
        overall.close()
    report.seconds = time.perf_counter() - t0
    return report


def _ingest_sequential(sources, writer: Writer, opts: IngestOptions, disable, report: IngestReport, overall) -> None:
    """One process. The next session's first pass (pure Python: tactile and joint messages) runs in a
    thread while this session's images are decoded and encoded (OpenCV releases the GIL)."""
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="vtdata-plan") as planner:
        upcoming = planner.submit(prepare, sources[0], opts, writer.has_session) if sources else None
        for i, path in enumerate(sources):
            prep = upcoming.result()
            if i + 1 < len(sources):
                upcoming = planner.submit(prepare, sources[i + 1], opts, writer.has_session)
            report.outcomes.append(_write_prepared(path, prep, writer, opts, disable))
            overall.update()


def _write_prepared(path: Path, prep: Prepared | SessionOutcome, writer: Writer, opts: IngestOptions, disable) -> SessionOutcome:
    if isinstance(prep, SessionOutcome):
        return prep
    session = prep.session
    if writer.has_session(session["session_id"]):  # the same recording twice in one run
        return SessionOutcome(str(path), "present", session["session_id"])
    frames = produce_frames(prep.source, prep.roles, prep.plan, opts, session, prep.task_id)
    bar = tqdm(frames, total=len(prep.plan.frame_stamps), desc=path.name[:30], unit="frame", leave=False, disable=disable)

    def finished_frames():
        yield from bar
        finish_session(prep)

    n = writer.add_session(session, finished_frames(), prep.plan.streams)
    return outcome_of(prep, n)


def _ingest_parallel(sources, writer: Writer, opts: IngestOptions, workers: int, report: IngestReport, overall) -> None:
    scratch = Path(tempfile.mkdtemp(prefix=".ingest-", dir=writer.root))
    known = frozenset(writer.manifest["sessions"])
    try:
        # forkserver: a forked copy of a parent that already runs threads (OpenCV, torch, EGL) can deadlock
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(WORKER_PRELOAD)  # imported once by the fork server, not by every worker
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init) as pool:
            # largest first, so the workers finish together; written in source order all the same
            futures: dict[int, object] = {}
            for i in sorted(range(len(sources)), key=lambda i: -_source_bytes(sources[i])):
                futures[i] = pool.submit(_fragment, str(sources[i]), opts, known, str(scratch))
            for fut in (futures[i] for i in range(len(sources))):  # the store's bytes do not depend on scheduling
                outcome, frag = fut.result()
                if frag is None:
                    if outcome.status == "ingested" or not writer.has_session(outcome.session_id or ""):
                        report.outcomes.append(outcome)
                    else:
                        report.outcomes.append(SessionOutcome(outcome.source, "present", outcome.session_id))
                else:
                    frag = Path(frag)
                    doc = json.loads((frag / "session.json").read_text())
                    session, outcome = doc["session"], SessionOutcome(**doc["outcome"])
                    if writer.has_session(session["session_id"]):  # the same recording twice in one run
                        outcome = SessionOutcome(outcome.source, "present", session["session_id"])
                    else:
                        streams = pq.read_table(frag / "streams.parquet").cast(table_schema("streams"))
                        writer.add_session_fragment(session, frag / "samples.tar", pq.read_table(frag / "frames.parquet"), streams)
                    report.outcomes.append(outcome)
                    shutil.rmtree(frag, ignore_errors=True)
                overall.update()
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
