"""``vtpolicy eval``: the arguments, checked, passed to :func:`vtpolicy.evaluation.run.evaluate`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vtpolicy.evaluation.run import evaluate

HELP = """\
Evaluate policies on the simulated tasks, as in the paper: success rate per task and object split with its
standard error over evaluation seeds, success completion time (mean duration of successful episodes; the
episode length when none succeeds) and return.

--policy takes one or more policy runs (train-expert or distill outputs) or `scripted`. Runs of one
configuration (the same policy.json but for the training seed, e.g. the paper's four training seeds) are
aggregated with the spread across runs; different configurations are reported side by side.
--seeds are evaluation seeds: they set initial states, objects and randomisation of every episode.

outputs in --out: episodes.csv (one row per episode), results.csv and results.md (the table), success.png;
with --lighting sweep also lighting.csv and lighting.png (success against light azimuth, elevation and
intensity); with --video a few MP4 episodes under videos/.
"""

def register(sub) -> None:
    from vtpolicy.envs import TASKS

    p = sub.add_parser("eval", help="evaluate policies: success rate, completion time, return per task",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", nargs="+", required=True, metavar="RUN", help="policy runs, or 'scripted'")
    p.add_argument("--tasks", nargs="+", choices=TASKS, help="default: the tasks the policies were trained on")
    p.add_argument("--objects", default="all", choices=["train", "heldout", "all"],
                   help="object split(s) to evaluate on (default: all = train and heldout, reported apart)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per task, split and seed (default: 10)")
    p.add_argument("--seeds", default="0,1,2,3", help="evaluation seeds, comma-separated (default: 0,1,2,3)")
    p.add_argument("--lighting", choices=["sweep"], help="also sweep light direction and intensity")
    p.add_argument("--randomize", action="store_true", help="domain randomisation on during evaluation")
    p.add_argument("--episode-steps", type=int, help="episode length (default: the task's, 600)")
    p.add_argument("--envs", type=int, default=2, help="parallel environments (default: 2)")
    p.add_argument("--video", action="store_true", help="write the first episode of each task and split as MP4")
    p.add_argument("--ray", action="store_true",
                   help="run each (task, object) group of episodes as a Ray task, on a local cluster started for the "
                        "run unless --ray-address is given; the same episodes and results as without --ray")
    p.add_argument("--ray-address", default=None, metavar="ADDRESS",
                   help="the Ray cluster to use (implies --ray): host:port of its head, or 'auto'")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--seeds {text!r}: expected comma-separated integers") from None
    if not seeds:
        raise ValueError("--seeds: give at least one seed")
    return seeds


def run(args) -> int:
    from vtpolicy.evaluation.policies import open_policy
    from vtpolicy.policy import PolicyError

    try:
        seeds = _seeds(args.seeds)
        if args.episodes <= 0 or args.envs <= 0:
            raise ValueError("--episodes and --envs must be positive")
        policies = [open_policy(p, args.device) for p in args.policy]
    except (ValueError, FileNotFoundError, PolicyError) as e:
        print(f"vtpolicy eval: {e}", file=sys.stderr)
        return 2
    splits = ["train", "heldout"] if args.objects == "all" else [args.objects]
    try:
        summary = evaluate(policies, args.tasks, splits, seeds, args.episodes, Path(args.out), args.envs,
                           args.lighting == "sweep", args.randomize, args.episode_steps, args.video,
                           not args.no_progress, args.ray, args.ray_address)
    except ValueError as e:
        print(f"vtpolicy eval: {e}", file=sys.stderr)
        return 2
    print((Path(args.out) / "results.md").read_text(encoding="utf-8"))
    print(f"wrote {args.out}/results.md, results.csv, episodes.csv, success.png ({summary['wall_s']} s)")
    return 0
