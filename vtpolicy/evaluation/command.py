"""``vtpolicy eval``: every policy kind through one rollout path, tables and charts in --out."""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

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

LIGHT_BASE = {"azimuth": 0.0, "elevation": 60.0, "intensity": 1.0}
LIGHT_SWEEP = {"azimuth": [0.0, 90.0, 180.0, 270.0], "elevation": [20.0, 45.0, 70.0, 90.0],
               "intensity": [0.4, 0.7, 1.0, 1.3, 1.6]}
"""The lighting grid of --lighting sweep: each factor swept with the others at LIGHT_BASE."""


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


def evaluate(policies: list, tasks: list[str] | None, splits: list[str], seeds: list[int], episodes: int,
             out: Path, envs: int = 2, lighting: bool = False, randomize: bool = False,
             episode_steps: int | None = None, video: bool = False, progress: bool = True,
             ray: bool = False, ray_address: str | None = None) -> dict:
    import pandas as pd
    from tqdm import tqdm

    from vtdata.jsonio import write_json
    from vtdata.tasks import task_info
    from vtpolicy.evaluation import report, rollout
    from vtpolicy.evaluation.policies import config_key

    labels: dict[str, str] = {}  # configuration key -> the name of its first run
    config_of = {}
    for pol in policies:
        key = config_key(pol)
        config_of[id(pol)] = labels.setdefault(key, pol.name)

    out.mkdir(parents=True, exist_ok=True)
    opts = rollout.RolloutOptions(envs=envs, episode_steps=episode_steps, randomize=randomize,
                                  video_dir=out / "videos" if video else None, video_per_group=1 if video else 0)
    conditions = [("nominal", None)]
    if lighting:
        for f, values in LIGHT_SWEEP.items():
            conditions += [(f, {**LIGHT_BASE, f: v}) for v in values]
    plans = []
    for pol in policies:
        mine = [t for t in (tasks or pol.tasks) if t in pol.tasks]
        if not mine:
            raise ValueError(f"policy {pol.name} was trained on {', '.join(pol.tasks)}, not on {', '.join(tasks or [])}")
        for sweep, light in conditions:
            plans.append((pol, sweep, rollout.plan(mine, splits, seeds, episodes, light)))
    total = sum(len(j) for _, _, j in plans)
    bar = tqdm(total=total, unit="episode", desc="eval", disable=not progress, mininterval=5 if not
               sys.stderr.isatty() else 0.1)
    rows = []
    t0 = time.perf_counter()
    if (ray or ray_address) and video:
        raise ValueError("--video is written by a one-machine evaluation; leave out --ray for videos")
    if ray or ray_address:
        from vtpolicy.evaluation.cluster import cluster

        ray_context = cluster(ray_address)
    else:
        ray_context = contextlib.nullcontext()
    with ray_context:
        try:
            for pol, sweep, jobs in plans:
                opts.video_per_group = 1 if (video and sweep == "nominal") else 0
                if ray or ray_address:
                    from vtpolicy.evaluation.cluster import run_ray

                    done = run_ray(pol, jobs, opts, bar.update, address=ray_address)
                else:
                    done = rollout.run(pol, jobs, opts, bar.update)
                for ep in done:
                    rows.append({**ep.row(), "config": config_of[id(pol)], "sweep": sweep})
        finally:
            bar.close()
    df = pd.DataFrame(rows)
    df.to_csv(out / "episodes.csv", index=False)
    nominal = df[df["sweep"] == "nominal"]
    length = {t: episode_steps or task_info(t).episode_steps for t in df["task"].unique()}
    runs = report.per_run(nominal, length)
    agg = report.across_runs(runs)
    runs.to_csv(out / "results_per_run.csv", index=False)
    agg.to_csv(out / "results.csv", index=False)
    names = ", ".join(p.name for p in policies)
    header = (f"# Evaluation: {names}\n\nseeds {','.join(map(str, seeds))} · {episodes} episodes per task, split "
              f"and seed · randomisation {'on' if randomize else 'off'} · {time.perf_counter() - t0:.0f} s wall")
    (out / "results.md").write_text(report.markdown(runs, agg, header), encoding="utf-8")
    report.success_chart(agg, out / "success.png", names)
    if lighting:
        sweep = df[df["sweep"] != "nominal"]
        sweep.groupby(["sweep", "task", "split", "azimuth", "elevation", "intensity"], dropna=False)["success"] \
            .mean().reset_index().to_csv(out / "lighting.csv", index=False)
        report.lighting_chart(sweep, out / "lighting.png", f"{names}: success under lighting changes")
    summary = {"policies": [str(getattr(p, "path", None) or p.name) for p in policies], "seeds": seeds,
               "episodes": episodes, "splits": splits, "wall_s": round(time.perf_counter() - t0, 1),
               "results": agg.to_dict(orient="records")}
    write_json(out / "summary.json", summary)
    return summary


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
