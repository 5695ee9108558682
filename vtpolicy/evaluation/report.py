"""Evaluation tables and charts from per-episode results, and the writers of the files in ``--out``.

Per policy run, task and object split: success rate as the mean over evaluation seeds with its standard
error across seeds and its 95 % Wilson interval over the episodes (:mod:`.intervals`; the chart's error
bars); success completion time (mean duration of the successful episodes, the episode length
when none succeeds, as in the paper); mean return; how fast things moved (the median over episodes of
each episode's peak part speed, and the fastest hand joint of any episode, at control steps: the speeds
a real hand would have to reach). Several runs of one configuration (the paper's training
seeds) are aggregated as the mean over runs with the standard deviation across runs.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from vtpolicy.evaluation.intervals import wilson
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
        k = int(g["success"].sum())
        lo, hi = wilson(k, len(g))
        rows.append({"config": config, "policy": policy, "task": task, "split": split, "seeds": len(by_seed),
                     "episodes": len(g), "success": float(by_seed.mean()), "success_se": se,
                     "successes": k, "success_lo": lo, "success_hi": hi,
                     "completion_steps": steps, "completion_s": steps / CONTROL_HZ,
                     "mean_return": float(g["return"].mean()), **_speeds(g)})
    return pd.DataFrame(rows)


def _speeds(g: pd.DataFrame, part: str = "peak_part_speed", hand: str = "peak_hand_speed") -> dict[str, float]:
    """The median of the part's peak speeds and the fastest hand joint in ``g`` (episodes, or runs' rows);
    nothing when ``g`` has no speeds (episodes of an older evaluation)."""
    if part not in g:
        return {}
    return {"part_speed_peak_median": float(g[part].median()), "hand_speed_peak_max": float(g[hand].max())}


def across_runs(runs: pd.DataFrame) -> pd.DataFrame:
    """Aggregate the runs of each configuration: the mean over runs, its standard error from the runs'
    seed-level SEs (sqrt(sum SE_r^2) / n), and the standard deviation across runs."""
    rows = []
    for (config, task, split), g in runs.groupby(["config", "task", "split"], sort=False):
        n = len(g)
        se = g["success_se"]
        lo, hi = wilson(int(g["successes"].sum()), int(g["episodes"].sum()))  # the runs' episodes pooled
        rows.append({"config": config, "task": task, "split": split, "runs": n, "seeds": int(g["seeds"].max()),
                     "episodes": int(g["episodes"].sum()), "success": float(g["success"].mean()),
                     "success_lo": lo, "success_hi": hi,
                     "success_se": float(np.sqrt((se ** 2).sum()) / n) if se.notna().all() else float("nan"),
                     "success_std_runs": float(g["success"].std(ddof=1)) if n > 1 else float("nan"),
                     "completion_s": float(g["completion_s"].mean()), "mean_return": float(g["mean_return"].mean()),
                     **_speeds(g, "part_speed_peak_median", "hand_speed_peak_max")})
    return pd.DataFrame(rows)


def _ci(lo: float, hi: float) -> str:
    return "–" if math.isnan(lo) else f"{lo:.2f}–{hi:.2f}"


def _pm(mean: float, spread: float) -> str:
    return f"{mean:.2f}" if math.isnan(spread) else f"{mean:.2f} ± {spread:.2f}"


def markdown(runs: pd.DataFrame, agg: pd.DataFrame, header: str) -> str:
    lines = [header, "", "| configuration | task | objects | runs | seeds | episodes | success (± SE over seeds) | "
             "95 % interval (Wilson, episodes) | spread across runs (std) | completion time (s) | return |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in agg.itertuples():
        spread = "–" if math.isnan(r.success_std_runs) else f"{r.success_std_runs:.2f}"
        lines.append(f"| {r.config} | {r.task} | {r.split} | {r.runs} | {r.seeds} | {r.episodes} | "
                     f"{_pm(r.success, r.success_se)} | {_ci(r.success_lo, r.success_hi)} | {spread} | "
                     f"{r.completion_s:.2f} | {r.mean_return:.2f} |")
    if runs["policy"].nunique() > 1:
        lines += ["", "Per run:", "", "| policy | task | objects | success (± SE) | 95 % interval | completion time (s) | "
                  "return |", "|---|---|---|---|---|---|---|"]
        for r in runs.itertuples():
            lines.append(f"| {r.policy} | {r.task} | {r.split} | {_pm(r.success, r.success_se)} | "
                         f"{_ci(r.success_lo, r.success_hi)} | {r.completion_s:.2f} | {r.mean_return:.2f} |")
    return "\n".join(lines) + "\n"


def short_names(configs: list[str]) -> dict[str, str]:
    """Each configuration's path without the prefix all of them share (``students/vt``, ``experts/lever``)."""
    configs = list(dict.fromkeys(configs))
    parts = [Path(c).parts for c in configs]
    common = 0
    while len(configs) > 1 and all(len(p) > common + 1 for p in parts) and len({p[common] for p in parts}) == 1:
        common += 1
    if len(configs) == 1:
        common = max(len(parts[0]) - 1, 0)
    return {c: "/".join(p[common:]) for c, p in zip(configs, parts)}


def bar_layout(agg: pd.DataFrame, gap: float = 0.6) -> tuple[list[tuple[float, str, str, str]], list[float]]:
    """Bars of the success chart: ``(x, task, config, split)``, grouped by task; a configuration gets bars
    only in the tasks it was evaluated on (a single-task expert: its own), train and held-out side by side.
    Also the x of each task's label."""
    bars, centres, x = [], [], 0.0
    for task in dict.fromkeys(agg["task"]):
        sub = agg[agg["task"] == task]
        start = x
        for config in dict.fromkeys(sub["config"]):
            for split in dict.fromkeys(sub[sub["config"] == config]["split"]):
                bars.append((x, task, config, split))
                x += 1.0
        centres.append((start + x - 1.0) / 2)
        x += gap
    return bars, centres


def success_chart(agg: pd.DataFrame, path: Path, title: str) -> None:
    """Success per task: one colour per configuration, train objects solid, held-out objects hatched;
    error bars: the 95 % Wilson interval over the episodes (of all runs of a configuration)."""
    import textwrap

    from matplotlib.patches import Patch

    plt = pyplot()
    names = short_names(list(agg["config"]))
    colours = {c: plt.get_cmap("tab10" if len(names) <= 10 else "tab20")(k) for k, c in enumerate(names)}
    bars, centres = bar_layout(agg)
    fig, ax = plt.subplots(figsize=(min(max(0.32 * len(bars) + 4.5, 7.0), 24.0), 3.6))
    for x, task, config, split in bars:
        row = agg[(agg["task"] == task) & (agg["config"] == config) & (agg["split"] == split)].iloc[0]
        lo, hi = row.get("success_lo", float("nan")), row.get("success_hi", float("nan"))  # older results: none
        err = [[0.0], [0.0]] if pd.isna(lo) else [[max(row["success"] - lo, 0.0)], [max(hi - row["success"], 0.0)]]
        ax.bar(x, row["success"], 0.9, yerr=err, capsize=2, color=colours[config],
               hatch="///" if split != "train" else None, edgecolor="white" if split != "train" else None,
               linewidth=0)
        if row["success"] == 0:  # a bar of height 0 is no bar: say it is a measured 0
            ax.text(x, 0.01, "0", ha="center", va="bottom", fontsize=6, color=colours[config])
    ax.set_xticks(centres, list(dict.fromkeys(agg["task"])), rotation=15)
    ax.set(ylabel="success rate (95 % interval)", ylim=(0, 1.05))
    ax.set_title(textwrap.shorten(title, 110, placeholder=" …"), fontsize=9)
    handles = [Patch(color=colours[c], label=n) for c, n in names.items()]
    splits = list(dict.fromkeys(agg["split"]))
    handles += [Patch(facecolor="white", hatch="///" if s != "train" else None, edgecolor="black",
                      label=f"{s} objects") for s in splits]
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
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


def write_tables(df: pd.DataFrame, out: Path, episode_steps: int | None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``episodes.csv`` (every episode), ``results_per_run.csv`` and ``results.csv`` (the nominal episodes,
    per run and across runs); returns those two tables. ``episode_steps``: None for each task's length."""
    from vtdata.tasks import task_info

    df.to_csv(out / "episodes.csv", index=False)
    nominal = df[df["sweep"] == "nominal"]
    length = {t: episode_steps or task_info(t).episode_steps for t in df["task"].unique()}
    runs = per_run(nominal, length)
    agg = across_runs(runs)
    runs.to_csv(out / "results_per_run.csv", index=False)
    agg.to_csv(out / "results.csv", index=False)
    return runs, agg


def write_results(runs: pd.DataFrame, agg: pd.DataFrame, out: Path, header: str, title: str) -> None:
    """``results.md`` (the table under ``header``) and ``success.png`` (titled ``title``)."""
    (out / "results.md").write_text(markdown(runs, agg, header), encoding="utf-8")
    success_chart(agg, out / "success.png", title)


def write_lighting(df: pd.DataFrame, out: Path, title: str) -> None:
    """``lighting.csv`` (success per swept lighting value) and ``lighting.png`` from the swept episodes."""
    sweep = df[df["sweep"] != "nominal"]
    sweep.groupby(["sweep", "task", "split", "azimuth", "elevation", "intensity"], dropna=False)["success"] \
        .mean().reset_index().to_csv(out / "lighting.csv", index=False)
    lighting_chart(sweep, out / "lighting.png", title)
