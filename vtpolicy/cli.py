"""``vtpolicy``: simulation, experts and evaluation. Each subcommand lives beside the code it drives."""

from __future__ import annotations

import argparse
import os
import sys


def _register_demos(sub) -> None:
    from vtdata.recording import FORMATS
    from vtpolicy.envs import TASKS

    d = sub.add_parser("demos", help="record scripted demonstrations as glove-like recordings",
                       description="Run the scripted hand on a task (or on every task) and write each episode as a "
                                   "glove-like recording (30 Hz JPEG, 200 Hz tactile volts, joints, segmentation "
                                   "masks, actions), cycling through the split's objects. With --randomize and "
                                   "--perturb the episodes vary in look and in contact, for a pretraining corpus in "
                                   "the simulator's domain (docs/results.md: the sim corpus).")
    d.add_argument("--task", required=True, choices=[*TASKS, "all"], help="a task, or all: every task")
    d.add_argument("--episodes", type=int, default=1, help="episodes per task (default 1)")
    d.add_argument("--out", required=True, help="output folder")
    d.add_argument("--format", default="mcap", choices=FORMATS)
    d.add_argument("--seed", type=int, default=0, help="episode k of a task uses seed + k (default 0)")
    d.add_argument("--split", default="train", choices=["train", "heldout"], help="the objects cycled through")
    d.add_argument("--size", type=int, default=224, help="camera image side (px)")
    d.add_argument("--steps", type=int, default=None, help="episode length (default: the task's)")
    d.add_argument("--randomize", action="store_true", help="domain randomisation: object colours and textures, "
                   "lights, camera jitter, joint noise, the contact threshold (drawn per episode)")
    d.add_argument("--perturb", type=float, default=0.0, help="perturb the scripted hand's keyframes, timing and "
                   "actions by this scale (normalised action units, e.g. 0.1; default 0: the plain hand)")
    d.add_argument("--workers", type=int, default=1, help="episodes recorded in parallel processes (default 1)")
    d.add_argument("--no-progress", action="store_true", help="no progress bar")
    d.set_defaults(func=_demos)


def _demos(args) -> int:
    from vtpolicy.demos import record
    from vtpolicy.envs import TASKS

    if args.episodes < 1 or args.workers < 1 or not 0.0 <= args.perturb <= 1.0:
        raise SystemExit("vtpolicy demos: --episodes and --workers must be >= 1 and --perturb within [0, 1]")
    tasks = list(TASKS) if args.task == "all" else [args.task]
    ok = total = 0
    for task in tasks:
        for s in record(task, args.episodes, args.out, args.format, args.seed, args.split, args.size, args.steps,
                        args.randomize, args.perturb, args.workers, progress=not args.no_progress):
            print(f"{s.path}: {s.steps} steps, {s.frames} frames, {s.tactile_samples} tactile, "
                  f"success={s.success} progress={s.progress:.3f}")
            ok, total = ok + s.success, total + 1
    print(f"{total} episodes, {ok} succeeded")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from vtpolicy import humanlike, replay
    from vtpolicy.distill import command as distill_command
    from vtpolicy.evaluation import budget as budget_command
    from vtpolicy.evaluation import command as eval_command
    from vtpolicy.evaluation import compare as compare_command
    from vtpolicy.evaluation import lighting as lighting_command
    from vtpolicy.experts import command as expert_command
    from vtpolicy.experts import curves, ship

    p = argparse.ArgumentParser(prog="vtpolicy", description="vtdex simulation: Shadow Hand tasks with camera and "
                                "touch, per-task PPO experts, distillation into one student, evaluation.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _register_demos(sub)
    expert_command.register(sub)
    curves.register(sub)
    ship.register(sub)
    distill_command.register(sub)
    eval_command.register(sub)
    compare_command.register(sub)
    budget_command.register(sub)
    lighting_command.register(sub)
    humanlike.register(sub)
    replay.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    from vtdata.edge import run_edge

    return run_edge("vtpolicy", args.command, lambda: args.func(args))


if __name__ == "__main__":
    sys.exit(main())
