"""``vtdata synth``: write synthetic glove sessions (optionally damaged) through the real writers."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from tqdm import tqdm

from vtdata.recording import FORMATS
from vtdata.synth import damage
from vtdata.synth.session import DAMAGES, SynthConfig, synth_session
from vtdata.tasks import task_names
from vtdata.textable import write_table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth",
        help="write synthetic glove sessions (MCAP, ROS1 bag, rosbag2)",
        description="Write synthetic glove sessions that look like real ones: drawn egocentric frames of a hand "
        "with 20 visible pads handling an object (JPEG, ~30 Hz), tactile glove volts (200 Hz, the calibration "
        "law plus noise; a pad reads contact exactly when its drawn pad overlaps the object), joint states "
        "(100 Hz) and hand/object segmentation masks. Includes a real recorder's imperfections: a clock "
        "offset between camera and glove, jittered intervals, dropped frames, out-of-order messages.",
    )
    p.add_argument("--out", required=True, type=Path, help="output folder (created)")
    p.add_argument("--sessions", type=int, default=1, help="number of sessions (default 1)")
    p.add_argument("--seconds", type=float, default=10.0, help="length of each session in seconds (default 10)")
    p.add_argument("--format", choices=FORMATS, default="mcap", help="recording format (default mcap)")
    p.add_argument("--seed", type=int, default=0, help="base seed; session k uses seed*1000+k (default 0)")
    p.add_argument("--task", choices=task_names(), help="task of every session (default: drawn per session)")
    p.add_argument("--size", default="640x480", help="frame size WIDTHxHEIGHT (default 640x480)")
    p.add_argument("--no-segmentation", action="store_true", help="do not write the segmentation mask topic")
    p.add_argument("--damage", choices=DAMAGES, help="write a damaged variant (for tests of the readers)")
    p.add_argument("--truncate-at", type=int, help="with --damage truncate: byte offset (default 55%% of the file)")
    p.set_defaults(func=run)


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"vtdata synth: --size {text!r}: expected WIDTHxHEIGHT, e.g. 640x480") from None
    if not (32 <= w <= 4096 and 32 <= h <= 4096):
        raise SystemExit(f"vtdata synth: --size {text!r}: width and height must be within 32..4096")
    return w, h


def run(args: argparse.Namespace) -> int:
    if args.sessions < 1 or args.seconds <= 0:
        raise SystemExit("vtdata synth: --sessions must be >= 1 and --seconds > 0")
    if args.damage in ("truncate", "corrupt-chunk") and args.format not in ("mcap", "ros1"):
        raise SystemExit(f"vtdata synth: --damage {args.damage} applies to single-file formats (mcap, ros1)")
    if args.damage == "corrupt-chunk" and args.format != "mcap":
        raise SystemExit("vtdata synth: --damage corrupt-chunk needs --format mcap (bag chunks are not indexed the same way)")
    width, height = _parse_size(args.size)
    byte_level = args.damage in ("truncate", "corrupt-chunk")
    cfg = SynthConfig(seconds=args.seconds, width=width, height=height, segmentation=not args.no_segmentation,
                      damage=None if byte_level else args.damage)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for k in tqdm(range(args.sessions), desc="synth", unit="session", disable=None):
        t0 = time.perf_counter()
        name = f"session_{k:03d}" + (f"_{args.damage}" if args.damage else "")
        truth = synth_session(args.out / name, args.format, args.seed * 1000 + k, args.task, cfg, keep_truth=False)
        path = Path(truth.path)
        note = ""
        if args.damage == "truncate":
            note = f"truncated at byte {damage.truncate(path, args.truncate_at)}"
        elif args.damage == "corrupt-chunk":
            offset, lost = damage.corrupt_chunk(path)
            note = f"chunk at byte {offset} corrupted ({lost} messages)"
        elif args.damage:
            note = args.damage
        size = sum(f.stat().st_size for f in path.rglob("*")) if path.is_dir() else path.stat().st_size
        rows.append(dict(path=path.name, task=truth.task, object=truth.object, frames=truth.frames_written,
                         tactile=truth.tactile_written, joints=truth.joints_written, not_recorded=truth.frames_dropped,
                         reordered=truth.tactile_reordered, mb=round(size / 1e6, 2),
                         seconds=round(time.perf_counter() - t0, 2), note=note))
        (args.out / f"{name}.truth.json").write_text(json.dumps(truth.summary(), indent=1, sort_keys=True))
    write_table(rows, sys.stdout)
    missed = sum(r["not_recorded"] for r in rows)
    print(f"\n{sum(r['frames'] for r in rows)} frames recorded; {missed} frames not recorded (simulated camera drops: "
          "they are not in the files, so ingest does not count them among its dropped_frames)")
    return 0

