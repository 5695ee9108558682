"""Evaluation tables and charts from per-episode results (``episodes.csv``).

Per policy run, task and object split: success rate as the mean over evaluation seeds with its standard
error across seeds; success completion time (mean duration of the successful episodes, the episode length
when none succeeds, as in the paper); mean return. Several runs of one configuration (the paper's training
seeds) are aggregated as the mean over runs with the standard deviation across runs.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from vtpolicy.figures import pyplot, save_figure

CONTROL_HZ = 60.0


def per_run(df: pd.DataFrame, episode_steps: int | dict[str, int]) -> pd.DataFrame:
    """One row per (policy, task, split): success over seeds (mean, SE), completion time, return.

    ``episode_steps``: the episode length (one for all tasks, or per task) -- the completion time of a
    run without any success."""
    if "config" not in df:
        df = df.assign(config=df["policy"])
    rows = []
    for (config, policy, task, split), g in df.groupby(["config", "policy", "task", "split"], sort=False):
        by_seed = g.groupby("seed")["success"].mean()
        se = float(by_seed.std(ddof=1) / math.sqrt(len(by_seed))) if len(by_seed) > 1 else float("nan")
        ok = g[g["success"] == 1]
        length = episode_steps[task] if isinstance(episode_steps, dict) else episode_steps
        steps = float(ok["steps"].mean()) if len(ok) else float(length)
        rows.append({"config": config, "policy": policy, "task": task, "split": split, "seeds": len(by_seed),
                     "episodes": len(g), "success": float(by_seed.mean()), "success_se": se,
                     "completion_steps": steps, "completion_s": steps / CONTROL_HZ,
                     "mean_return": float(g["return"].mean())})
    return pd.DataFrame(rows)


def across_runs(runs: pd.DataFrame) -> pd.DataFrame:
    """Aggregate the runs of each configuration: the mean over runs, its standard error from the runs'
    seed-level SEs (sqrt(sum SE_r^2) / n), and the standard deviation across runs."""
    rows = []
    for (config, task, split), g in runs.groupby(["config", "task", "split"], sort=False):
        n = len(g)
        se = g["success_se"]
        rows.append({"config": config, "task": task, "split": split, "runs": n, "seeds": int(g["seeds"].max()),
                     "episodes": int(g["episodes"].sum()), "success": float(g["success"].mean()),
                     "success_se": float(np.sqrt((se ** 2).sum()) / n) if se.notna().all() else float("nan"),
                     "success_std_runs": float(g["success"].std(ddof=1)) if n > 1 else float("nan"),
                     "completion_s": float(g["completion_s"].mean()), "mean_return": float(g["mean_return"].mean())})
    return pd.DataFrame(rows)


def _pm(mean: float, spread: float) -> str:
    return f"{mean:.2f}" if math.isnan(spread) else f"{mean:.2f} ± {spread:.2f}"


def markdown(runs: pd.DataFrame, agg: pd.DataFrame, header: str) -> str:
    lines = [header, "", "| configuration | task | objects | runs | seeds | episodes | success (± SE over seeds) | "
             "spread across runs (std) | completion time (s) | return |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in agg.itertuples():
        spread = "–" if math.isnan(r.success_std_runs) else f"{r.success_std_runs:.2f}"
        lines.append(f"| {r.config} | {r.task} | {r.split} | {r.runs} | {r.seeds} | {r.episodes} | "
                     f"{_pm(r.success, r.success_se)} | {spread} | {r.completion_s:.2f} | {r.mean_return:.2f} |")
    if runs["policy"].nunique() > 1:
        lines += ["", "Per run:", "", "| policy | task | objects | success (± SE) | completion time (s) | return |",
                  "|---|---|---|---|---|---|"]
        for r in runs.itertuples():
            lines.append(f"| {r.policy} | {r.task} | {r.split} | {_pm(r.success, r.success_se)} | "
                         f"{r.completion_s:.2f} | {r.mean_return:.2f} |")
    return "\n".join(lines) + "\n"


def success_chart(agg: pd.DataFrame, path: Path, title: str) -> None:
    plt = pyplot()

    tasks = list(dict.fromkeys(agg["task"]))
    bars = list(dict.fromkeys(zip(agg["config"], agg["split"])))
    width = 0.8 / max(len(bars), 1)
    fig, ax = plt.subplots(figsize=(1.6 * len(tasks) + 2, 3.4))
    several = agg["config"].nunique() > 1
    for k, (config, split) in enumerate(bars):
        sub = agg[(agg["config"] == config) & (agg["split"] == split)].set_index("task").reindex(tasks)
        err = sub["success_std_runs"].where(sub["success_std_runs"].notna(), sub["success_se"]).fillna(0)
        ax.bar(np.arange(len(tasks)) + (k - (len(bars) - 1) / 2) * width, sub["success"].fillna(0), width,
               yerr=err, capsize=3, label=f"{config}: {split} objects" if several else f"{split} objects")
    ax.set_xticks(np.arange(len(tasks)), tasks, rotation=15)
    ax.set(ylabel="success rate", ylim=(0, 1.05), title=title)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


def lighting_chart(df: pd.DataFrame, path: Path, title: str) -> None:
    """Success against each swept lighting factor (one panel per factor), one line per task."""
    plt = pyplot()

    factors = [f for f in ("azimuth", "elevation", "intensity") if f in df and df["sweep"].eq(f).any()]
    fig, axes = plt.subplots(1, len(factors), figsize=(4 * len(factors), 3.2), squeeze=False)
    for ax, f in zip(axes[0], factors):
        sub = df[df["sweep"] == f]
        for task, g in sub.groupby("task", sort=False):
            s = g.groupby(f)["success"].mean()
            ax.plot(s.index, s.values, marker="o", label=task)
        ax.set(xlabel=f + {"azimuth": " (deg)", "elevation": " (deg)", "intensity": " (×)"}[f],
               ylabel="success rate", ylim=(-0.03, 1.03))
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)
