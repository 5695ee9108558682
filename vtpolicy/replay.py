"""``vtpolicy replay --policy RUN --recording REC [--out actions.mcap]``: the runtime over a recording.

Any recording ``vtdata ingest`` reads (MCAP, ROS1 bag, rosbag2) with the same profiles (detected, or
``--profile``): its messages are fed to a :class:`vtpolicy.runtime.Runtime` in the order of their
stamps, and the runtime steps at each camera frame (once every message stamped at or before the frame
has been given: the recorded timing). ``--out`` writes the joint targets as ``sensor_msgs/JointState`` on
``/policy/joint_targets`` beside the recording's own camera, tactile and joint topics (copied), so that
Foxglove shows inputs and outputs together; the summary gives the rate, the step latency (p50, p99) and
the holds with their reasons.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

TARGETS_TOPIC = "/policy/joint_targets"


@dataclass
class Replay:
    """What a replay gave: per camera frame its stamp and command."""

    stamps: list[int] = field(default_factory=list)
    commands: list = field(default_factory=list)
    session_info: dict = field(default_factory=dict)
    observations: list = field(default_factory=list)
    """With ``keep_observations``: the observation each step acted on (None where it held), for finding the
    stage where a replay and a live run part (picture, touch, joints)."""

    def summary(self) -> dict:
        lat = np.array([c.latency_s for c in self.commands if not c.held]) * 1e3
        held = [c.why for c in self.commands if c.held]
        span = (self.stamps[-1] - self.stamps[0]) / 1e9 if len(self.stamps) > 1 else 0.0
        reasons: dict[str, int] = {}
        for why in held:
            key = why.split(" is ")[0] if why else "?"
            reasons[key] = reasons.get(key, 0) + 1
        return {"frames": len(self.stamps), "rate_hz": (len(self.stamps) - 1) / span if span else None,
                "steps": int(len(lat)), "held": len(held), "held_by": reasons,
                "latency_ms_p50": float(np.percentile(lat, 50)) if len(lat) else None,
                "latency_ms_p99": float(np.percentile(lat, 99)) if len(lat) else None}


def replay(policy, recording, task: str | None = None, joint_names=None, profile: str | None = None,
           out: str | Path | None = None, keep_observations: bool = False, **runtime_options) -> Replay:
    """Replay ``recording`` through a runtime of ``policy`` (see the module); ``task`` defaults to the
    recording's session info, ``joint_names`` to ``schemas/hand_joints.json``'s."""
    from vtdata.profiles import detect, load_profile
    from vtdata.readers.discover import open_source
    from vtdata.readers.payload import values_at
    from vtpolicy.runtime import Runtime

    prof = load_profile(profile) if profile else None
    with open_source(Path(recording)) as src:
        roles = detect(src.topics, prof, str(recording))
        wanted = {r: t for r, t in roles.items() if r in ("camera", "tactile", "joints", "session_info")}
        records = list(src.read(wanted))
    info = next((json.loads(r.payload) for r in records if r.role == "session_info"), {})
    task = task or info.get("task")
    if not task:
        raise ValueError(f"{recording}: no task in its session info; give --task")
    fields = prof.roles["tactile"].fields if prof and "tactile" in prof.roles else ()
    runtime_options.setdefault("tactile_threshold_n", info.get("tactile_threshold_n"))
    rt = Runtime(policy, task, joint_names, **runtime_options)
    result = Replay(session_info=info)
    timed = sorted((r.stamp_ns if r.stamp_ns is not None else r.log_ns, k, r) for k, r in enumerate(records)
                   if r.role != "session_info")
    i = 0
    while i < len(timed):
        t = timed[i][0]
        frame = False
        t0 = time.perf_counter()
        while i < len(timed) and timed[i][0] == t:  # every message of this time before the step
            rec = timed[i][2]
            if rec.role == "camera":
                p = rec.payload
                rt.image(t, p.data, p.format, p.height, p.width, p.encoding)
                frame = True
            elif rec.role == "tactile":
                rt.tactile(t, values_at(rec.payload, fields) if fields else rec.payload.values)
            elif rec.role == "joints":
                rt.joints(t, rec.payload.names, rec.payload.position, rec.payload.velocity)
            i += 1
        if frame:
            result.stamps.append(t)
            if keep_observations:
                result.observations.append(rt.observation(t)[0])
            command = rt.step(t)
            command.latency_s = time.perf_counter() - t0  # the frame's messages (decode, fit) and the step
            result.commands.append(command)
    if out is not None:
        _write(Path(out), records, fields, result, rt.layout.id)
    return result


def _write(out: Path, records: list, fields: tuple, result: Replay, layout: str) -> None:
    """The recording's camera, tactile and joint messages (those the replay read) and the targets, in one MCAP."""
    from vtdata.readers.payload import values_at
    from vtdata.recording import RecordingWriter

    with RecordingWriter(out, "mcap") as rec:
        for r in records:
            t = r.stamp_ns if r.stamp_ns is not None else r.log_ns
            if r.role == "camera" and r.payload.format in ("jpeg", "jpg"):
                rec.image(t, r.payload.data, log_ns=r.log_ns)
            elif r.role == "tactile":
                values = values_at(r.payload, fields) if fields else r.payload.values
                rec.tactile(t, np.asarray(values, np.float32), log_ns=r.log_ns, layout=layout)
            elif r.role == "joints":
                rec.joints(t, r.payload.names, r.payload.position, r.payload.velocity, log_ns=r.log_ns)
        for t, c in zip(result.stamps, result.commands):
            if c.targets is not None:
                names = [f"target_{i:02d}" for i in range(len(c.targets))]
                rec.joints(t, names, c.targets, None, frame_id="policy", topic=TARGETS_TOPIC)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="run a policy's runtime over a recorded session",
                       description="Feed a recording (any that vtdata ingest reads) to vtpolicy.Runtime at its recorded "
                       "timing: a step per camera frame with the training-time preprocessing; print rate, latency and "
                       "holds; --out writes the joint targets beside the inputs as one MCAP (docs/deploy.md).")
    p.add_argument("--policy", required=True, help="policy directory or run (vt, v or t)")
    p.add_argument("--recording", required=True, type=Path, help="a recording file or rosbag2 folder")
    p.add_argument("--out", type=Path, help="write inputs and targets as this MCAP")
    p.add_argument("--task", help="the task (default: the recording's session info)")
    p.add_argument("--profile", help="recording profile (default: detected, as ingest does)")
    p.add_argument("--tolerance-ms", type=float, default=200.0, help="hold when an input is older (default 200)")
    p.add_argument("--smoothing", type=float, default=0.0, help="share of the previous targets kept (default 0)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    try:
        result = replay(args.policy, args.recording, args.task, profile=args.profile, out=args.out,
                        tolerance_s=args.tolerance_ms / 1e3, smoothing=args.smoothing)
    except (ValueError, OSError) as exc:
        print(f"vtpolicy replay: {exc}", file=sys.stderr)
        return 1
    s = result.summary()
    rate = f"{s['rate_hz']:.1f} Hz" if s["rate_hz"] else "-"
    lat = f"p50 {s['latency_ms_p50']:.1f} ms, p99 {s['latency_ms_p99']:.1f} ms" if s["steps"] else "no step"
    print(f"{args.recording}: {s['frames']} frames at {rate}; {s['steps']} steps ({lat}); {s['held']} held"
          + (f" ({', '.join(f'{k}: {v}' for k, v in s['held_by'].items())})" if s["held"] else "")
          + (f"; targets -> {args.out}" if args.out else ""))
    return 0
