"""``vtdata ingest``: recordings (MCAP, ROS1 bags, rosbag2) into a sharded Parquet + WebDataset store."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from vtdata.ingest.flags import add_flags, options_from_args
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import IngestReport, ingest
from vtdata.textable import write_table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "ingest",
        help="ingest recordings into a training-ready store",
        description="Ingest glove recordings into a store: Parquet tables (sessions, frames, full-rate streams; "
        "one row group per session), WebDataset shards of training samples and a manifest with sha256. "
        "SOURCES are files or folders, searched recursively for *.mcap, *.bag and rosbag2 directories. Sessions "
        "already in the store are skipped; a failing recording is reported and the others go on (exit status 1).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("sources", nargs="+", type=Path, help="recording files or folders")
    p.add_argument("--out", required=True, type=Path, help="store folder (created or appended to)")
    p.add_argument("--workers", type=int, default=1, help="processes for the image work (decode, resize, encode: most of an ingest's time); "
                   "one process reads, aligns and writes, so the store's bytes do not depend on N")
    add_flags(p, IngestOptions)
    p.add_argument("--force", action="store_true", help="rebuild: move an existing store aside to OUT.bak-N and ingest afresh")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _move_aside(store: Path) -> Path | None:
    if not store.exists():
        return None
    n = 0
    while (backup := store.with_name(f"{store.name}.bak-{n}")).exists():
        n += 1
    shutil.move(str(store), str(backup))
    return backup


def run(args: argparse.Namespace) -> int:
    opts = options_from_args(IngestOptions, args, "vtdata ingest")
    if args.force and (backup := _move_aside(args.out)):
        print(f"--force: the previous store is kept at {backup}", file=sys.stderr)
    try:
        report = ingest(args.sources, args.out, opts, workers=args.workers, progress=False if args.no_progress else None)
    except KeyboardInterrupt:
        print("interrupted: complete sessions are in the store; run again to continue", file=sys.stderr)
        return 130
    print_report(report, sys.stdout, sys.stderr)
    return 1 if report.failed else 0


def print_report(report: IngestReport, out, err, verb: str = "ingested") -> None:
    """The per-session table, the totals line, then warnings and errors (on ``err``)."""
    rows = [dict(source=Path(o.source).name, status=(verb if o.status == "ingested" else o.status)
                 + (" (repaired)" if o.repaired else "")
                 + (" (truncated)" if o.truncated else ""), session=o.session_id or "-", frames=o.frames,
                 dropped_frames=o.dropped_frames, dropped_msgs=o.dropped_messages, seconds=round(o.duration_s, 1))
            for o in report.outcomes]
    write_table(rows, out)
    ingested = [o for o in report.outcomes if o.status == "ingested"]
    out.write(
        f"\n{len(ingested)} {verb}, {report.count('present')} already present, "
        f"{sum(o.repaired or o.truncated for o in ingested)} repaired, {report.failed} failed; "
        f"{sum(o.frames for o in ingested)} frames, {sum(o.dropped_frames for o in ingested)} dropped frames, "
        f"{sum(o.dropped_messages for o in ingested)} dropped messages, "
        f"{sum(o.duration_s for o in ingested):.1f} s recorded, {report.seconds:.1f} s taken\n")
    for o in report.outcomes:
        for w in o.warnings:
            err.write(f"warning: {w}\n")
        if o.status == "failed":
            err.write(f"error: {o.message}\n")
