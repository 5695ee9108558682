"""``vtdata ingest``: recordings (MCAP, ROS1 bags, rosbag2) into a sharded Parquet + WebDataset store."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from vtdata.ingest.flags import add_flags, options_from_args, usage_error
from vtdata.ingest.options import IngestOptions, OptionError, check_options
from vtdata.ingest.run import IngestReport, ingest
from vtdata.readers import SourceError
from vtdata.readers.discover import survey
from vtdata.store.lock import StoreLock, StoreLocked
from vtdata.store.remote import is_url, store_arg
from vtdata.store.writer import StoreMismatch
from vtdata.textable import write_table

PROG = "vtdata ingest"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "ingest",
        help="ingest recordings into a training-ready store",
        description="Ingest glove recordings into a store: Parquet tables (sessions, frames, full-rate streams; "
        "one row group per session), WebDataset shards of training samples and a manifest with sha256. "
        "SOURCES are files or folders, searched recursively for *.mcap, *.bag and rosbag2 directories; only regular "
        "files and folders are read (a FIFO, socket or device is refused by name without being opened). Sessions "
        "already in the store are skipped; a failing recording (also a missing path, a dangling symbolic link or a "
        "FIFO among the sources) is reported in one line and the others go on (exit status 1). Nothing to read at "
        "all (every path missing, folders without recordings) or an option wrong for every recording (e.g. "
        "--threshold with 2 values) is reported once before any work (exit status 2), and a run that stores nothing "
        "leaves no new store folder. If writing the store fails (a full disk), the recording being stored fails, "
        "the run stops with its report, and what was stored stays (exit status 1). A recording stored without a "
        "whole role (a topic it lists with messages of which none can be read) is work lost too (exit status 1); "
        "frames, masks and extra-camera pictures that cannot be decoded are counted in the report and the sessions "
        "table, with a warning (exit status 0). "
        "One run writes a store at a time: a store that another run is writing, or one whose images are of another "
        "--image-size, is refused before any work (exit status 2).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("sources", nargs="+", type=Path, help="recording files or folders")
    p.add_argument("--out", required=True, type=store_arg, default=argparse.SUPPRESS,
                   help="store folder, or a URL on object storage such as s3://bucket/store (created or appended to; "
                        "credentials and endpoint from the AWS environment: docs/scale.md)")
    p.add_argument("--workers", type=int, default=1, help="processes for the image work (decode, resize, encode: most of an ingest's time); "
                   "one process reads, aligns and writes, so the store's bytes do not depend on N")
    add_flags(p, IngestOptions)
    p.add_argument("--ray", action="store_true",
                   help="read the recordings on a Ray cluster, one task per recording (a local one is started unless "
                        "--ray-address is given; --workers N gives it N CPUs); this machine writes the store, byte-identical to an ingest without "
                        "--ray. The recordings must be readable by every node at the same path (docs/scale.md)")
    p.add_argument("--ray-address", default=argparse.SUPPRESS, metavar="ADDRESS",
                   help="the Ray cluster to use (implies --ray): host:port of its head, or 'auto' for the cluster "
                        "this machine belongs to")
    p.add_argument("--force", action="store_true", help="rebuild: move an existing store aside to OUT.bak-N and ingest afresh")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


KEEP_BACKUPS = 2
"""``--force`` keeps this many earlier stores (``STORE.bak-N``, the newest); older backups are removed."""


def _move_aside(store: Path) -> tuple[Path | None, list[Path]]:
    """Move the store to ``STORE.bak-N`` (N one more than any backup's); returns the backup and the older
    backups removed so that at most KEEP_BACKUPS remain. Holds the store's lock for the move
    (:class:`~vtdata.store.lock.StoreLocked`: a store that another run is writing is not moved)."""
    if not store.exists():
        return None, []
    found = {}
    for p in store.parent.glob(f"{store.name}.bak-*"):
        suffix = p.name[len(store.name) + len(".bak-"):]
        if suffix.isdigit():
            found[int(suffix)] = p
    n = max(found, default=-1) + 1
    backup = store.with_name(f"{store.name}.bak-{n}")
    lock = StoreLock(store).acquire() if store.is_dir() else None
    try:
        shutil.move(str(store), str(backup))
        if lock is not None:
            lock.relocate(backup)  # the lock file moved with the store
    finally:
        if lock is not None:
            lock.release()
    removed = [found[k] for k in sorted(found)[:max(0, len(found) + 1 - KEEP_BACKUPS)]]
    for p in removed:
        shutil.rmtree(p, ignore_errors=True)
    return backup, removed


def run(args: argparse.Namespace) -> int:
    """Mistakes that concern the whole run (an option wrong for every recording, nothing to read at all:
    every source path missing or not a file or folder, no recordings found; a store that another run is
    writing, whose images are of another size or that cannot be created) are one line each on stderr and
    exit status 2, before any work: no store is created or moved aside. A source path that cannot be read
    among others that can is a failed recording (exit status 1)."""
    opts = options_from_args(IngestOptions, args, PROG)
    try:
        check_options(opts)
    except OptionError as exc:
        usage_error(PROG, str(exc))
    found = survey(args.sources)  # never opens a path: a FIFO cannot block here
    if mistakes := found.mistakes():
        for line in mistakes[:-1]:
            print(f"{PROG}: {line}", file=sys.stderr)
        usage_error(PROG, mistakes[-1])
    if args.force and is_url(args.out):
        usage_error(PROG, f"--force: {args.out} is on object storage, where a store is not moved aside; remove its "
                          "prefix with your storage's tools, or ingest into a new URL")
    if args.force:
        try:
            backup, removed = _move_aside(args.out)
        except StoreLocked as exc:
            usage_error(PROG, str(exc))
        if backup:
            print(f"--force: the previous store is kept at {backup}", file=sys.stderr)
        for p in removed:
            print(f"--force: removed the older backup {p} (the newest {KEEP_BACKUPS} are kept)", file=sys.stderr)
    progress = False if args.no_progress else None
    try:
        address = getattr(args, "ray_address", None)
        if args.ray or address:
            try:
                from vtdata.ingest.cluster import ingest_ray
            except ImportError as exc:
                usage_error(PROG, f"--ray needs Ray ({exc}); pip install 'ray>=2.40' (or the vtdex[scale] extra)")
            report = ingest_ray(found, args.out, opts, address=address, progress=progress,
                                num_cpus=args.workers if args.workers > 1 else None)
        else:
            report = ingest(found, args.out, opts, workers=args.workers, progress=progress)
    except StoreLocked as exc:
        usage_error(PROG, str(exc))
    except StoreMismatch as exc:
        usage_error(PROG, f"{exc}; ingest with the store's --image-size, into another --out, or rebuild it with --force")
    except SourceError as exc:
        usage_error(PROG, str(exc))
    except OSError as exc:  # before any work (ingest reports a store that fails later in its report)
        usage_error(PROG, f"{args.out}: the store cannot be written ({exc.strerror or exc}"
                          f"{': ' + str(exc.filename) if exc.filename else ''})")
    except KeyboardInterrupt:
        print("interrupted: complete sessions are in the store; run again to continue", file=sys.stderr)
        return 130
    print_report(report, sys.stdout, sys.stderr)
    return 1 if report.lost_work else 0


def print_report(report: IngestReport, out, err, verb: str = "ingested") -> None:
    """The per-session table, the totals line, then warnings and errors (on ``err``).

    A session's "(repaired)" and "(truncated)" and the totals' counts of each are its ``sessions.repaired``
    and ``sessions.truncated`` flags (a truncated file is not counted as repaired). ``dropped_frames``:
    frames read from the recording and not stored; ``clock_offset_ms``: the session's glove clock minus
    camera clock (``sessions.clock_offset_ns``, estimated or given), shown when any session has one."""
    offsets = any(o.clock_offset_ms is not None for o in report.outcomes)
    rows = []
    for o in report.outcomes:
        row = dict(source=Path(o.source).name, status=(verb if o.status == "ingested" else o.status)
                   + (" (repaired)" if o.repaired else "")
                   + (" (truncated)" if o.truncated else "")
                   + (f" (without {', '.join(o.roles_lost)})" if o.roles_lost else ""), session=o.session_id or "-",
                   frames=o.frames, dropped_frames=o.dropped_frames, dropped_msgs=o.dropped_messages,
                   dropped_samples=o.dropped_samples)
        if offsets:
            row["clock_offset_ms"] = "-" if o.clock_offset_ms is None else f"{o.clock_offset_ms:.1f}"
        rows.append(dict(row, seconds=round(o.duration_s, 1)))
    write_table(rows, out)
    ingested = [o for o in report.outcomes if o.status == "ingested"]
    out.write(
        f"\n{len(ingested)} {verb}, {report.count('present')} already present, "
        f"{sum(o.repaired for o in ingested)} repaired, {report.failed} failed, {sum(o.truncated for o in ingested)} truncated; "
        f"{sum(o.frames for o in ingested)} frames stored, {sum(o.dropped_frames for o in ingested)} frames read "
        f"but not stored (dropped_frames), {sum(o.dropped_messages for o in ingested)} messages dropped or lost, "
        f"{sum(o.dropped_samples for o in ingested)} masks and extra-camera pictures not stored (dropped_samples), "
        f"{report.incomplete} stored without a role, "
        f"{sum(o.duration_s for o in ingested):.1f} s recorded, {report.seconds:.1f} s taken\n")
    for w in report.warnings:
        err.write(f"warning: {w}\n")
    for o in report.outcomes:
        for w in o.warnings:
            err.write(f"warning: {w}\n")
        if o.status == "failed":
            err.write(f"error: {o.message}\n")
