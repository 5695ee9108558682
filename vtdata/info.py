"""``vtdata info STORE [STORE...]``: a dataset's summary in the terminal.

The same numbers as the Jupyter view (``vtdata.display``): stores, sessions, frames, duration, splits
and tasks; one row per session with flags and dropped counts (and here its clock offset); per sensor the
activation frequency (with a bar) and the median / p90 duration of contact segments.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from vtdata.display import counts_text, format_duration, session_rows, summary
from vtdata.store.remote import is_url, join, store_arg
from vtdata.textable import write_table

BAR = 20


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "info",
        help="summarise one or more stores (sessions, frames, splits, tasks, sensor activity)",
        description="Print the summary of a dataset made of one or more stores: stores, sessions, frames, "
        "recorded duration, splits and tasks; a table of sessions (frames, duration, task, split, clock offset "
        "(glove minus camera, ms), truncated/repaired flags, dropped counts); and per tactile sensor its activation frequency (share of frames in "
        "contact) and the median and 90th percentile duration of its contact segments.",
    )
    p.add_argument("stores", nargs="+", type=store_arg, metavar="STORE",
                   help="store directory or URL such as s3://bucket/store (made by vtdata ingest)")
    p.add_argument("--max-sessions", type=int, default=50,
                   help="list at most this many sessions (default 50; 0 lists none)")
    p.add_argument("--no-sensors", action="store_true", help="skip the per-sensor table (reads every frame)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vtdata.dataset import StoreError
    from vtdata.dataset import open as open_dataset
    from vtdata.store.manifest import MANIFEST, ManifestError, load_manifest

    for p in args.stores:
        if not is_url(p) and not p.is_dir():
            print(f"vtdata info: {p}: not a directory; expected a vtdex store (make one with `vtdata ingest`)",
                  file=sys.stderr)
            return 1
    for p in args.stores:
        try:
            if load_manifest(p) is None:
                raise StoreError(f"{p}: no {MANIFEST} here; not a vtdex store (make one with `vtdata ingest`)")
        except json.JSONDecodeError as exc:
            print(f"vtdata info: {join(p, MANIFEST)}: not valid JSON ({exc}); not a vtdex store?", file=sys.stderr)
            return 1
        except (StoreError, ManifestError, OSError) as exc:
            print(f"vtdata info: {exc}", file=sys.stderr)
            return 1
    try:
        ds = open_dataset(args.stores)
    except (StoreError, ManifestError, OSError) as exc:
        print(f"vtdata info: {exc}", file=sys.stderr)
        return 1
    try:
        write_info(ds, sys.stdout, max_sessions=args.max_sessions, sensors=not args.no_sensors)
        sys.stdout.flush()
    except BrokenPipeError:  # `vtdata info STORE | head`: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except StoreError as exc:  # found while reading the tables (a session id that is not one, ...)
        print(f"vtdata info: {exc}", file=sys.stderr)
        return 1
    finally:
        ds.close()
    return 0


def write_info(ds, out, max_sessions: int = 50, sensors: bool = True) -> None:
    sm = summary(ds)
    pairs = [
        ("stores", "\n".join(sm["stores"])),
        ("layout", sm["layout"]),
        ("sessions", str(sm["sessions"])),
        ("frames", str(sm["frames"])),
        ("duration", format_duration(sm["duration_s"])),
        ("splits", counts_text(sm["splits"]) + _drawn(ds)),
        ("tasks", counts_text(sm["tasks"])),
        ("image size", ", ".join(sm["image_sizes"]) or "-"),
    ]
    width = max(len(k) for k, _ in pairs)
    for k, v in pairs:
        lines = v.split("\n")
        out.write(f"{k.ljust(width)}  {lines[0]}\n")
        for line in lines[1:]:
            out.write(f"{' ' * width}  {line}\n")
    rows = _with_clock_offsets(session_rows(ds), ds.sessions)
    if rows and max_sessions > 0:
        out.write("\nsessions\n")
        write_table(rows[:max_sessions], out, right="numbers")
        if len(rows) > max_sessions:
            out.write(f"... and {len(rows) - max_sessions} more sessions (--max-sessions)\n")
    if sensors and sm["sessions"]:
        out.write("\nsensors (activation = share of frames in contact; segments = contact runs)\n")
        write_table(sensor_rows(ds.stats(), unicode=_can_write(out, "█▏·")), out, right="numbers")


def _drawn(ds) -> str:
    """How the splits were drawn, where `vtdata resplit` recorded it (the manifest's ``split``)."""
    drawn = [s.manifest["split"] for s in ds.stores if "split" in s.manifest]
    return "".join(f"\n(drawn by resplit: by {d['by']}, val fraction {d['val_fraction']:g}, seed {d['split_seed']})"
                   for d in drawn[:1])


def _with_clock_offsets(rows: list[dict], sessions) -> list[dict]:
    """Each session row with its ``clock_offset_ms`` (glove clock minus camera clock, estimated or given at
    ingest: ``sessions.clock_offset_ns``) after ``tactile``; ``-`` where a store has none."""
    offsets = sessions["clock_offset_ns"].tolist() if "clock_offset_ns" in sessions else [None] * len(rows)
    out = []
    for row, value in zip(rows, offsets):  # session_rows: one row per sessions row, in order
        text = "-" if value is None or value != value else f"{value / 1e6:.1f}"
        items = list(row.items())
        at = next((i + 1 for i, (k, _) in enumerate(items) if k == "tactile"), len(items))
        out.append(dict(items[:at] + [("clock_offset_ms", text)] + items[at:]))
    return out


def sensor_rows(stats: dict, unicode: bool = True) -> list[dict]:
    rows = []
    for name, freq in stats["activation_frequency"].items():
        seg = np.asarray(stats["contact_segments_s"][name], float)
        rows.append({
            "sensor": name,
            "active_%": f"{100 * freq:.1f}",
            "activation": bar(freq) if unicode else ascii_bar(freq),
            "segments": len(seg),
            "median_s": f"{np.median(seg):.2f}" if len(seg) else "-",
            "p90_s": f"{np.percentile(seg, 90):.2f}" if len(seg) else "-",
        })
    return rows


def bar(fraction: float, width: int = BAR) -> str:
    """``fraction`` in [0, 1] as a fixed-width bar of eighth blocks."""
    eighths = int(round(max(0.0, min(1.0, float(fraction))) * width * 8))
    full, rest = divmod(eighths, 8)
    return ("█" * full + (" ▏▎▍▌▋▊▉"[rest] if rest else "")).ljust(width, "·")


def ascii_bar(fraction: float, width: int = BAR) -> str:
    return ("#" * int(round(max(0.0, min(1.0, float(fraction))) * width))).ljust(width, ".")


def _can_write(out, text: str) -> bool:
    try:
        text.encode(getattr(out, "encoding", None) or "utf-8")
    except (UnicodeEncodeError, LookupError):
        return False
    return True
