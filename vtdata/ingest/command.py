"""``vtdata ingest``: recordings (MCAP, ROS1 bags, rosbag2) into a sharded Parquet + WebDataset store."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import IngestReport, ingest
from vtdata.tasks import task_names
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
    p.add_argument("--profile", help="recording profile name (glove-ros2, glove-ros1) or a JSON file; default: detect by message type")
    p.add_argument("--workers", type=int, default=1, help="processes for the image work (decode, resize, encode: most of an ingest's time); "
                   "one process reads, aligns and writes, so the store's bytes do not depend on N")
    p.add_argument("--image-size", type=int, default=224, help="stored image size in pixels (square)")
    p.add_argument("--crop", choices=["center", "none"], default="center", help="center-crop to square before resizing, or squash")
    p.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality of stored frames")
    p.add_argument("--keep-original", action="store_true", help="also store the original JPEG of each frame")
    p.add_argument("--threshold", help="binarisation threshold: one value or 20 comma-separated (normalised volts; "
                   "newtons with --calibration). Default 0.2 normalised, 0.5 N with a calibration")
    p.add_argument("--calibration", type=Path, help="JSON file with the glove law's a, b, c (global or per sensor)")
    p.add_argument("--tactile-align", choices=["window-max", "hold"], default="window-max",
                   help="tactile per frame: max since the previous frame, or the latest sample")
    p.add_argument("--clock-offset-ms", type=float, help="glove clock minus camera clock, if known (default: estimated)")
    p.add_argument("--tolerance-ms", type=float, default=50.0, help="a frame needs a tactile sample this close")
    p.add_argument("--task", choices=task_names(), help="task of every session (default: from the recording)")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the per-session train/val split")
    p.add_argument("--val-fraction", type=float, default=0.2, help="fraction of sessions in the val split")
    p.add_argument("--shard-mb", type=float, default=256, help="target shard size in MB (shards close at session boundaries)")
    p.add_argument("--force", action="store_true", help="rebuild: move an existing store aside to OUT.bak-N and ingest afresh")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _thresholds(text: str | None) -> tuple[float, ...] | None:
    if not text:
        return None
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise SystemExit(f"vtdata ingest: --threshold {text!r}: expected a number or 20 comma-separated numbers") from None


def options_from_args(args: argparse.Namespace) -> IngestOptions:
    if not 16 <= args.image_size <= 4096:
        raise SystemExit("vtdata ingest: --image-size must be within 16..4096")
    if not 1 <= args.jpeg_quality <= 100:
        raise SystemExit("vtdata ingest: --jpeg-quality must be within 1..100")
    return IngestOptions(
        image_size=args.image_size, crop=args.crop, jpeg_quality=args.jpeg_quality, keep_original=args.keep_original,
        threshold=_thresholds(args.threshold), calibration=str(args.calibration) if args.calibration else None,
        tactile_align=args.tactile_align, task=args.task, split_seed=args.split_seed, val_fraction=args.val_fraction,
        profile=args.profile, clock_offset_ms=args.clock_offset_ms, tolerance_ms=args.tolerance_ms,
        shard_bytes=int(args.shard_mb * (1 << 20)),
    )


def _move_aside(store: Path) -> Path | None:
    if not store.exists():
        return None
    n = 0
    while (backup := store.with_name(f"{store.name}.bak-{n}")).exists():
        n += 1
    shutil.move(str(store), str(backup))
    return backup


def run(args: argparse.Namespace) -> int:
    opts = options_from_args(args)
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
