"""``vtdata synth``: write synthetic glove sessions (optionally damaged) through the real writers."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from tqdm import tqdm

from vtdata.jsonio import write_json
from vtdata.recording import FORMATS
from vtdata.synth import damage
from vtdata.synth.glove import WORLDS, GloveWorld
from vtdata.synth.session import DAMAGES, SynthConfig, synth_session
from vtdata.tasks import task_names
from vtdata.textable import write_table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth",
        help="write synthetic glove sessions (MCAP, ROS1 bag, rosbag2)",
        description="Write synthetic glove sessions that look like real ones: drawn egocentric frames of a hand "
        "handling an object (JPEG, ~30 Hz), tactile glove volts (200 Hz, the calibration law plus noise), joint "
        "states (100 Hz) and hand/object segmentation masks, with a real recorder's imperfections: a clock offset "
        "between camera and glove, jittered intervals, dropped frames, out-of-order messages. Two worlds: "
        "'glove' (the default) is what a tactile glove and an egocentric camera see -- pads on the palm side, "
        "hidden by the hand itself or by the object; fingers that hover over the object as often as they press "
        "on it (the same pixels); each finger on its own timing; flickering exposure and motion blur -- so "
        "touch tells what the pixels cannot. 'visible' is the world of vtdex before it (every pad drawn, a pad "
        "reads contact exactly when its drawn disc overlaps the object): the same seed writes the same bytes "
        "as then. The store records the world of each session (sessions.world).",
    )
    p.add_argument("--out", required=True, type=Path, help="output folder (created)")
    p.add_argument("--sessions", type=int, default=1, help="number of sessions (default 1)")
    p.add_argument("--seconds", type=float, default=10.0, help="length of each session in seconds (default 10)")
    p.add_argument("--format", choices=FORMATS, default="mcap", help="recording format (default mcap)")
    p.add_argument("--seed", type=int, default=0, help="base seed; session k uses seed*1000+k (default 0)")
    p.add_argument("--task", choices=task_names(), help="task of every session (default: drawn per session)")
    p.add_argument("--size", default="640x480", help="frame size WIDTHxHEIGHT (default 640x480)")
    p.add_argument("--no-segmentation", action="store_true", help="do not write the segmentation mask topic")
    g = p.add_argument_group("world", "what the camera sees of the touch (see vtdata/synth/glove.py for the "
                             "reasons behind the glove world's defaults)")
    d = GloveWorld()
    g.add_argument("--world", choices=WORLDS, default="glove", help="glove: touch partly hidden from the camera; "
                   "visible: every pad drawn, contact decided by the pixels (earlier results); default glove")
    g.add_argument("--palm-view", type=float, default=d.palm_view, help="glove world: chance per grasp that the "
                   "hand is turned palm towards the camera (otherwise only the thumb's pads may show; default %(default)s)")
    g.add_argument("--thumb-view", type=float, default=d.thumb_view, help="glove world: chance per grasp that "
                   "the thumb's pads face the camera in a back view (default %(default)s)")
    g.add_argument("--hover", type=float, default=d.hover, help="glove world: chance per grasp that a finger "
                   "over the object hovers instead of pressing (at least two fingers press; default %(default)s)")
    g.add_argument("--finger-lag", type=float, default=d.finger_lag_s, help="glove world: largest delay (s) of "
                   "a finger's closing and opening behind the hand's (default %(default)s)")
    g.add_argument("--exposure-ms", default=",".join(f"{v:g}" for v in d.exposure_ms), help="glove world: range "
                   "LO,HI of the session's exposure time (ms); the moving hand is smeared over it (default %(default)s)")
    g.add_argument("--flicker", type=float, default=d.flicker, help="glove world: relative amplitude of the "
                   "exposure's flicker from frame to frame")
    p.add_argument("--preview", type=Path, metavar="PNG", help="also draw a contact sheet of the first sessions (up to "
                   "4): eight frames each, under every frame the 20 pads, filled where they touch, ringed where the "
                   "frame shows them; and print, over every session, how much of the touch the camera sees")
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
    try:
        lo, hi = (float(v) for v in args.exposure_ms.split(","))
        glove = GloveWorld(palm_view=args.palm_view, thumb_view=args.thumb_view, hover=args.hover,
                           finger_lag_s=args.finger_lag, exposure_ms=(lo, hi), flicker=args.flicker)
        glove.check()
    except ValueError as exc:
        raise SystemExit(f"vtdata synth: {exc if 'glove world' in str(exc) else '--exposure-ms: expected LO,HI, e.g. 4,16'}") from None
    cfg = SynthConfig(seconds=args.seconds, width=width, height=height, segmentation=not args.no_segmentation,
                      damage=None if byte_level else args.damage, world=args.world, glove=glove)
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
        rows.append(dict(path=path.name, world=truth.world, task=truth.task, object=truth.object, frames=truth.frames_written,
                         tactile=truth.tactile_written, joints=truth.joints_written, not_recorded=truth.frames_dropped,
                         reordered=truth.tactile_reordered, hovers_per_contact=round(truth.pad_hovers / max(truth.pad_contacts, 1), 2),
                         mb=round(size / 1e6, 2),
                         seconds=round(time.perf_counter() - t0, 2), note=note))
        write_json(args.out / f"{name}.truth.json", truth.summary(), sort_keys=True, strict=False)
    write_table(rows, sys.stdout)
    if args.preview:
        from vtdata.synth.preview import contact_sheet, world_stats

        seeds = [args.seed * 1000 + k for k in range(args.sessions)]
        sheet = contact_sheet(seeds[:4], cfg, args.preview, args.task)
        st = world_stats(seeds, cfg, args.task)
        print(f"contact sheet -> {sheet}\n{st['world']} world, {st['sessions']} sessions at 10 frames/s: "
              f"{st['contacts_per_frame']:.2f} pads in contact per frame; {100 * st['contacts_seen']:.0f} % of contacts "
              f"show a pixel of the pad; {st['near_per_contact']:.2f} near-contacts (over the object or within 3 px, "
              f"not touching) per contact; " + ("every pad drawn" if st["palm_view"] is None
                                                   else f"{100 * st['palm_view']:.0f} % of frames in a palm view"))
    missed = sum(r["not_recorded"] for r in rows)
    print(f"\n{sum(r['frames'] for r in rows)} frames recorded; {missed} frames not recorded (simulated camera drops: "
          "they are not in the files, so ingest does not count them among its dropped_frames)")
    return 0

