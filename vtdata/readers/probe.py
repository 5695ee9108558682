"""``vtdata probe``: what a recording holds (topics, types, counts, rates, duration, damage) and which
recording profile it matches, before anyone ingests it."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, TextIO

from vtdata.profiles import ProfileMismatch, detect, load_profile, spelling_warnings
from vtdata.readers.discover import find_sources, is_bag_dir, open_source
from vtdata.readers.source import SourceError
from vtdata.textable import write_table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "probe",
        help="show a recording's topics, types, counts, rates and matching profile",
        description="Open recordings (MCAP, ROS1 bag, rosbag2 folder; folders are searched) and print their topics, "
        "message types, counts, rates and duration, any damage found (truncation, corrupt chunks, metadata that "
        "disagrees with storage), and which recording profile matches (the role -> topic map) or why none does. "
        "Exit status 1 when a path is not a readable recording.",
    )
    p.add_argument("paths", nargs="+", type=Path, metavar="FILE", help="recording file, rosbag2 folder, or folder of recordings")
    p.add_argument("--profile", help="match against this profile (name or .json file) instead of all known profiles")
    p.add_argument("--json", action="store_true", help="print one JSON object per recording instead of a table")
    p.set_defaults(func=run)


def probe(path: Path, profile: str | None = None) -> dict[str, Any]:
    """Everything ``vtdata probe`` reports about one recording, as a dict (raises SourceError)."""
    with open_source(path) as src:
        scan = src.scan()  # a full pass without decoding: rates, and damage that only a read finds
        topics = []
        for topic in sorted(src.topics):
            s = scan.get(topic)
            topics.append(dict(topic=topic, type=src.topics[topic], count=s.count if s else src.counts.get(topic, 0),
                               declared=src.counts.get(topic, 0), rate_hz=s.rate_hz if s else None))
        result: dict[str, Any] = dict(path=str(path), format=src.format, duration_s=src.duration_ns() / 1e9,
                                      messages=sum(t["count"] for t in topics), topics=topics,
                                      compression=getattr(src, "compression", None),  # rosbag2 only
                                      stats={k: v for k, v in vars(src.stats).items() if not k.startswith("_")})
        try:
            prof = load_profile(profile) if profile else None
            result["roles"] = detect(src.topics, prof, source=str(path))
            result["profile_error"] = None
            # a --profile topic spelled with a leading '/' the recording's lacks (or the other way round)
            result["profile_warnings"] = spelling_warnings(src.topics, prof, result["roles"]) if prof else []
        except ProfileMismatch as exc:
            result["roles"], result["profile_error"], result["profile_warnings"] = None, str(exc), []
        return result


def print_report(r: dict[str, Any], out: TextIO) -> None:
    st = r["stats"]
    flags = [name for name in ("truncated", "repaired") if st[name]]
    flags += [f"{st[name]} {name.replace('_', ' ')}" for name in ("messages_lost", "chunks_skipped", "undecodable") if st[name]]
    out.write(f"{r['path']}\n  format {r['format']}, {r['messages']} messages, {r['duration_s']:.3f} s"
              f"{', ' + ', '.join(flags) if flags else ''}\n")
    if r.get("compression") not in (None, "none"):
        out.write(f"  compression: {r['compression']}\n")
    rows = []
    for t in r["topics"]:
        count = str(t["count"]) if t["count"] == t["declared"] else f"{t['count']} (declared {t['declared']})"
        rows.append({"topic": t["topic"], "type": t["type"], "count": count,
                     "rate Hz": f"{t['rate_hz']:.1f}" if t["rate_hz"] else "-"})
    write_table(rows, out, columns=("topic", "type", "count", "rate Hz"), right=("count", "rate Hz"), indent="  ")
    if r["roles"] is not None:
        out.write("  profile match:\n")
        for role, topic in r["roles"].items():
            out.write(f"    {role:<13} -> {topic}\n")
    else:
        out.write(f"  profile: no match: {r['profile_error']}\n")
    for w in [*r.get("profile_warnings", ()), *st["warnings"]]:
        out.write(f"  warning: {w}\n")


def run(args: argparse.Namespace) -> int:
    status = 0
    if args.profile:  # an unknown name or a file with a mistake (empty, a bad topic name): one line, before any reading
        try:
            load_profile(args.profile)
        except (KeyError, ValueError) as exc:
            raise SystemExit(f"vtdata probe: --profile: {exc.args[0]}") from None
    targets: list[Path] = []
    for path in args.paths:
        if path.is_dir() and not is_bag_dir(path):
            try:
                found = find_sources([path])
            except SourceError as exc:
                sys.stderr.write(f"vtdata probe: {exc}\n")
                status = 1
                continue
            if not found:
                sys.stderr.write(f"vtdata probe: {path}: no recordings found (*.mcap, *.bag, rosbag2 folders)\n")
                status = 1
            targets += found
        else:
            targets.append(path)
    for i, path in enumerate(targets):
        try:
            report = probe(path, args.profile)
        except SourceError as exc:
            sys.stderr.write(f"vtdata probe: {exc}\n")
            status = 1
            continue
        except KeyError as exc:  # unknown --profile
            raise SystemExit(f"vtdata probe: {exc.args[0]}") from None
        if args.json:
            sys.stdout.write(json.dumps(report, sort_keys=True) + "\n")
        else:
            if i:
                sys.stdout.write("\n")
            print_report(report, sys.stdout)
    return status
