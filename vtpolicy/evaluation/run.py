"""The evaluation entry point: policies × tasks × object splits × seeds (× lighting) rolled out, then reported.

:func:`evaluate` plans the episodes (``rollout.plan``), runs them on this machine (``rollout.run``) or as
Ray tasks (``cluster.run_ray``), and hands the episodes to the report writers (``report``);
``vtpolicy eval`` (``command``) only parses arguments and calls it.
"""

from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path

LIGHT_BASE = {"azimuth": 0.0, "elevation": 60.0, "intensity": 1.0}
LIGHT_SWEEP = {"azimuth": [0.0, 90.0, 180.0, 270.0], "elevation": [20.0, 45.0, 70.0, 90.0],
               "intensity": [0.4, 0.7, 1.0, 1.3, 1.6]}
"""The lighting grid of --lighting sweep: each factor swept with the others at LIGHT_BASE."""


def evaluate(policies: list, tasks: list[str] | None, splits: list[str], seeds: list[int], episodes: int,
             out: Path, envs: int = 2, lighting: bool = False, randomize: bool = False,
             episode_steps: int | None = None, video: bool = False, progress: bool = True,
             ray: bool = False, ray_address: str | None = None) -> dict:
    import pandas as pd
    from tqdm import tqdm

    from vtdata.jsonio import write_json
    from vtpolicy.evaluation import report, rollout
    from vtpolicy.evaluation.policies import config_key

    def train_seed(pol):  # the training seed a policy run records (None: a scripted or foreign policy)
        return ((getattr(pol, "config", None) or {}).get("training") or {}).get("seed")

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
                    rows.append({**ep.row(), "config": config_of[id(pol)], "train_seed": train_seed(pol),
                                 "sweep": sweep})
        finally:
            bar.close()
    df = pd.DataFrame(rows)
    runs, agg = report.write_tables(df, out, episode_steps)
    names = ", ".join(p.name for p in policies)
    header = (f"# Evaluation: {names}\n\nseeds {','.join(map(str, seeds))} · {episodes} episodes per task, split "
              f"and seed · randomisation {'on' if randomize else 'off'} · {time.perf_counter() - t0:.0f} s wall")
    report.write_results(runs, agg, out, header, names)
    if lighting:
        report.write_lighting(df, out, f"{names}: success under lighting changes")
    summary = {"policies": [str(getattr(p, "path", None) or p.name) for p in policies], "seeds": seeds,
               "episodes": episodes, "splits": splits, "wall_s": round(time.perf_counter() - t0, 1),
               "results": agg.to_dict(orient="records")}
    write_json(out / "summary.json", summary)
    return summary
