"""``vtpolicy``: simulation, experts and evaluation. Each subcommand lives beside the code it drives."""

from __future__ import annotations

import argparse
import os
import sys


def _register_demos(sub) -> None:
    from vtdata.recording import FORMATS
    from vtpolicy.envs import TASKS

    d = sub.add_parser("demos", help="record scripted demonstrations as glove-like recordings",
                       description="Run the scripted hand on a task and write each episode as a glove-like "
                                   "recording (30 Hz JPEG, 200 Hz tactile volts, joints, segmentation masks).")
    d.add_argument("--task", required=True, choices=TASKS)
    d.add_argument("--episodes", type=int, default=1)
    d.add_argument("--out", required=True, help="output folder")
    d.add_argument("--format", default="mcap", choices=FORMATS)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--split", default="train", choices=["train", "heldout"])
    d.add_argument("--size", type=int, default=224, help="camera image side (px)")
    d.add_argument("--steps", type=int, default=None, help="episode length (default: the task's)")
    d.set_defaults(func=_demos)


def _demos(args) -> int:
    from vtpolicy.demos import record

    for s in record(args.task, args.episodes, args.out, args.format, args.seed, args.split, args.size, args.steps):
        print(f"{s.path}: {s.steps} steps, {s.frames} frames, {s.tactile_samples} tactile, "
              f"success={s.success} progress={s.progress:.3f}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from vtpolicy import humanlike
    from vtpolicy.distill import command as distill_command
    from vtpolicy.evaluation import command as eval_command
    from vtpolicy.experts import command as expert_command

    p = argparse.ArgumentParser(prog="vtpolicy", description="vtdex simulation: Shadow Hand tasks with camera and "
                                "touch, per-task PPO experts, distillation into one student, evaluation.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _register_demos(sub)
    expert_command.register(sub)
    distill_command.register(sub)
    eval_command.register(sub)
    humanlike.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    from vtdata.edge import run_edge

    return run_edge("vtpolicy", args.command, lambda: args.func(args))


if __name__ == "__main__":
    sys.exit(main())
