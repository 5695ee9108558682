"""``vtdata profile init RECORDING... > my-profile.json``: a draft recording profile from what the
recordings hold, ready to edit (docs/profiles.md).

Each role of the built-in profiles takes the topic that detection would give it, over the topics of all
the recordings named, with the message type found there. A role that has no topic is left out, and the
draft's ``description`` says why (a JSON file has no comments). Without a tactile topic the draft is a
``camera-ros2`` one, for a store of layout ``none``; without a camera but with touch, a profile whose
frames follow the touch stream. A sensor of a message type no built-in profile reads (a BioTac's
``BiotacAll``) becomes the tactile role through the numeric fields of one decoded message
(:func:`numeric_fields`, listed in the role's ``doc``). The draft is checked against the profile schema
before it is printed. Topics keep the recording's spelling (a ROS1 relative name stays relative).

When no draft can be made (no recording, neither a camera nor touch, a topic no profile can name) nothing is
printed on stdout: one line on stderr says why, and the exit status is 1 (2 for paths that hold no
recording), so ``vtdata profile init REC > FILE`` leaves FILE empty and ``--profile FILE`` says so.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

from vtdata.profiles import check_profile, load_profile
from vtdata.readers.discover import find_sources, open_source
from vtdata.readers.source import SourceError
from vtdata.rosmsg import normalize_type


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("profile", help="write a draft recording profile from recordings",
                       description="vtdata profile init RECORDING... > my-profile.json: a draft profile (JSON) with each "
                       "role mapped to the topic found for it, roles without a topic left out and named in its "
                       "description; edit it, then ingest with --profile my-profile.json (docs/profiles.md).")
    sub2 = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    init = sub2.add_parser("init", help="a draft profile from what the recordings hold, on stdout")
    init.add_argument("paths", nargs="+", type=Path, metavar="RECORDING", help="recording files, rosbag2 folders or folders of them")
    init.add_argument("--name", default="my-profile", help="the profile's name (default: my-profile)")
    p.set_defaults(func=run)


MAX_FIELDS = 64  # numeric fields listed for a message of an unknown type


def numeric_fields(msg, prefix: str = "") -> list[tuple[str, int]]:
    """``(path, values)`` of every numeric field of a decoded message, in field order, as profile ``fields``
    paths: ``a.b`` for a number or a numeric array, ``a[*].b`` through an array of messages; the header and
    strings are left out."""
    import numpy as np

    items = vars(msg).items() if hasattr(msg, "__dict__") or hasattr(msg, "__dataclass_fields__") else (
        msg.items() if isinstance(msg, dict) else ())
    if hasattr(msg, "__dataclass_fields__"):
        items = ((f, getattr(msg, f)) for f in msg.__dataclass_fields__)
    out = []
    for key, value in items:
        path = f"{prefix}{key}"
        if key in ("header", "__msgtype__") or isinstance(value, (str, bytes)):
            continue
        if isinstance(value, bool):
            continue
        if isinstance(value, (int, float, np.integer, np.floating)):
            out.append((path, 1))
        elif isinstance(value, np.ndarray) and value.dtype.kind in "iuf":
            out.append((path, int(value.size)))
        elif isinstance(value, (list, tuple)) and value and all(hasattr(v, "__dataclass_fields__") or isinstance(v, dict)
                                                                 for v in value):
            inner = numeric_fields(value[0], "")
            out += [(f"{path}[*].{p}", n * len(value)) for p, n in inner]
        elif isinstance(value, (list, tuple)) and value and all(isinstance(v, (int, float)) for v in value):
            out.append((path, len(value)))
        elif hasattr(value, "__dataclass_fields__") or isinstance(value, dict):
            out += numeric_fields(value, f"{path}.")
    return out[:MAX_FIELDS]


def draft(topics: dict[str, str], counts: dict[str, int], name: str, samples: dict | None = None) -> dict:
    """A profile for recordings with ``topics`` ({topic: type}); ``counts`` say how many messages each has;
    ``samples`` one decoded message of each topic of a type no role accepts (its numeric fields make a
    tactile role when the recordings have no tactile topic of a known type)."""
    glove = load_profile("glove-ros2")
    has_touch = any(glove.roles["tactile"].accepts(t) for t in topics.values())
    unknown = _unknown_touch(topics, counts, samples or {}) if not has_touch else None
    if unknown is not None:
        topics = {**topics}
        has_touch = True
    base = glove if has_touch else load_profile("camera-ros2")
    roles, notes, taken = {}, [], set()
    for role in base.roles.values():
        if role.name == "tactile" and unknown is not None:  # a sensor of its own message type: its numeric fields
            topic, fields = unknown
            taken.add(topic)
            width = sum(n for _, n in fields)
            roles["tactile"] = {"required": True, "topic": topic, "types": [normalize_type(topics[topic])],
                                "fields": [p for p, _ in fields],
                                "doc": f"found {topic} ({topics[topic]}, {counts.get(topic, 0)} messages): a type no "
                                f"built-in profile reads; its numeric fields give {width} values per message: "
                                + ", ".join(f"{p} ({n})" for p, n in fields) + "; keep the fields that are the "
                                "sensors, in the layout's order"}
            if width != 20:
                notes.append(f"tactile: {width} values per message, not the glove's 20: write a layout file of "
                             f"{width} sensors next to this profile and name it in 'layout' (docs/profiles.md)")
            continue
        fits = [t for t, ty in topics.items() if role.accepts(ty) and t not in taken]
        if role.hinted_only:
            fits = [t for t in fits if t == role.topic or (role.hints and re.search(role.hints, t, re.I))]
        else:  # a topic named for a hinted-only role of the same type is that role's (a mask is no camera)
            rivals = [o for o in base.roles.values() if o.hinted_only and o.hints]
            fits = [t for t in fits if not any(o.accepts(topics[t]) and re.search(o.hints, t, re.I) for o in rivals)]
        if len(fits) > 1:
            named = [t for t in fits if t == role.topic or (role.hints and re.search(role.hints, t, re.I))]
            fits = named or fits
        if not fits:
            notes.append(f"{role.name}: no topic of type {' or '.join(role.types)}"
                         f"{' named like ' + repr(role.hints) if role.hinted_only else ''}: left out")
            continue
        topic = max(fits, key=lambda t: counts.get(t, 0))  # the busiest of several: check it is the right one
        taken.add(topic)
        doc = f"found {topic} ({topics[topic]}, {counts.get(topic, 0)} messages)"
        if len(fits) > 1:
            doc += f"; other candidates: {', '.join(t for t in fits if t != topic)}"
        roles[role.name] = {"required": role.required, "topic": topic, "types": [normalize_type(topics[topic])],
                            "hints": role.hints, **({"hinted_only": True} if role.hinted_only else {}), "doc": doc}
    if "camera" not in roles and "tactile" in roles:
        notes.append("no camera: the touch stream is the frame clock (one frame per message; add \"frame_rate\": "
                     "HZ to make frames at a fixed rate, each with the window-max of the touch since the one before)")
    unused = sorted(set(topics) - taken)
    description = (f"Draft made by vtdata profile init from {len(topics)} topics"
                   f"{'; no tactile topic: a store of layout none (cameras, joints only)' if not has_touch else ''}. "
                   + " ".join(f"{n}." for n in notes) + (f" Topics no role uses: {', '.join(unused)}." if unused else ""))
    out = {"name": name, "schema_version": 1, "ros_version": 2, "layout": base.layout, "description": description.strip(),
           "roles": roles, "segmentation_labels": base.segmentation_labels}
    return out


def _unknown_touch(topics: dict[str, str], counts: dict[str, int], samples: dict) -> tuple[str, list] | None:
    """The busiest topic of a type no built-in role accepts whose sample has numeric fields, and those fields."""
    roles = [r for p in ("glove-ros2", "camera-ros2") for r in load_profile(p).roles.values()]
    found = [(counts.get(t, 0), t, numeric_fields(samples[t])) for t, ty in topics.items()
             if t in samples and not any(r.accepts(ty) for r in roles)]
    found = [f for f in found if f[2]]
    if not found:
        return None
    _, topic, fields = max(found, key=lambda f: (f[0], f[1]))
    return topic, fields


def _samples(src, topics: dict[str, str]) -> dict:
    """One decoded message of each topic whose type no built-in role accepts (None where none decodes)."""
    roles = [r for p in ("glove-ros2", "camera-ros2") for r in load_profile(p).roles.values()]
    wanted = {t for t, ty in src.topics.items() if not any(r.accepts(ty) for r in roles)}
    out = {}
    for raw in src._messages(wanted):  # noqa: SLF001 (the readers' own package: one message per topic, decoded)
        if raw.topic in out:
            if len(out) == len(wanted):
                break
            continue
        try:
            out[raw.topic] = raw.decode()
        except Exception:  # noqa: BLE001 (an undecodable message: the topic is not drafted from)
            continue
    return out


def run(args: argparse.Namespace) -> int:
    topics: dict[str, str] = {}
    counts: dict[str, int] = {}
    samples: dict = {}
    # nothing reaches stdout unless a whole draft does: `profile init REC > FILE` leaves FILE empty otherwise
    try:
        paths = find_sources(args.paths)
    except SourceError as exc:
        print(f"vtdata profile init: {exc}", file=sys.stderr)
        return 2
    if not paths:
        print(f"vtdata profile init: no recordings (*.mcap, *.bag, rosbag2 folders) in {', '.join(map(str, args.paths))}",
              file=sys.stderr)
        return 2
    for path in paths:
        try:
            with open_source(path) as src:
                for topic, ty in src.topics.items():
                    if topics.setdefault(topic, ty) != ty:
                        print(f"vtdata profile init: {path}: topic {topic} is {ty} here and {topics[topic]} in an earlier "
                              "recording; the draft keeps the first", file=sys.stderr)
                    counts[topic] = counts.get(topic, 0) + src.counts.get(topic, 0)
                samples = {**_samples(src, topics), **samples}
        except (SourceError, OSError, ValueError) as exc:
            print(f"vtdata profile init: no draft: {exc}", file=sys.stderr)
            return 1
    doc = draft(topics, counts, args.name, samples)
    if "camera" not in doc["roles"] and "tactile" not in doc["roles"]:
        cams = " or ".join(load_profile("glove-ros2").roles["camera"].types)
        print(f"vtdata profile init: no draft: no camera topic ({cams}) and no touch (no tactile topic, no message "
              f"with numeric fields) in {len(paths)} recording(s); topics found: "
              f"{', '.join(f'{t} [{ty}]' for t, ty in sorted(topics.items())) or 'none'}; write a profile by hand "
              "(docs/profiles.md)", file=sys.stderr)
        return 1
    try:
        check_profile(doc, "the draft")
    except ValueError as exc:  # a topic name no profile can hold (a space in an MCAP's channel name)
        builtin = "camera-ros2" if doc["layout"] == "none" else "glove-ros2"
        print(f"vtdata profile init: no draft: {exc}; write a profile by hand, or ingest with --profile {builtin} "
              "(it takes topics by their type)", file=sys.stderr)
        return 1
    try:
        sys.stdout.write(json.dumps(doc, indent=1) + "\n")
        sys.stdout.flush()
    except BrokenPipeError:  # `vtdata profile init ... | head`: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0
