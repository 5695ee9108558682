"""``vtpolicy curves``: learning curves of several training runs, grouped by task and observation type.

Each run's ``metrics.csv`` (training success over the last 100 episodes, against environment steps) is
read on a common grid of steps (up to the shortest run of its group); per group the mean over the runs
(training seeds) and the 95 % Student-t interval of that mean are drawn, one figure per task, one colour
per observation type. Steps to 50 % and 90 % training success are the first logged step at which a run's
success reaches the level (a run that never reaches it within its steps counts as "not reached"; the
group's figure is then a lower bound, and the table says how many seeds reached it).

    vtpolicy curves runs/claims/bottle_cap_*_s* --out runs/claims/curves

Writes ``curves_<task>.png``, ``curves.md`` (the table) and ``curves.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from vtdata.jsonio import write_json

LEVELS = (0.5, 0.9)
COLOURS = {"vt": "tab:purple", "v": "tab:blue", "t": "tab:orange", "state": "0.3"}


class CurvesError(ValueError):
    pass


def read_run(run: Path) -> dict:
    """A run's task, observation type, seed and metrics; a one-line error naming what is missing."""
    from vtpolicy.experts.monitor import METRICS, read_metrics
    from vtpolicy.experts.train import CONFIG

    cfg_path, metrics = run / CONFIG, run / METRICS
    for path in (cfg_path, metrics):
        if not path.is_file():
            raise CurvesError(f"{run}: no {path.name} (not a vtpolicy train-expert run?)")
    cfg = json.loads(cfg_path.read_text(encoding="utf-8"))
    m = read_metrics(metrics)
    if not len(m.get("step", [])):
        raise CurvesError(f"{metrics}: no rows yet")
    return {"run": str(run), "task": cfg["task"], "obs": cfg["obs"], "seed": int(cfg["seed"]),
            "step": m["step"], "success": m["success_rate"]}


def steps_to(step: np.ndarray, success: np.ndarray, level: float) -> float | None:
    """The first logged step with training success >= ``level``; None when never."""
    hit = np.flatnonzero(np.nan_to_num(success, nan=-1.0) >= level)
    return float(step[hit[0]]) if len(hit) else None


def group_curve(runs: list[dict], points: int = 60) -> dict:
    """Mean and 95 % interval (over runs) of the training success on a common step grid."""
    from scipy import stats

    end = min(float(r["step"][-1]) for r in runs)
    grid = np.linspace(0.0, end, points)
    ys = np.stack([np.interp(grid, r["step"], np.nan_to_num(r["success"], nan=0.0), left=0.0) for r in runs])
    mean = ys.mean(0)
    if len(runs) > 1:
        half = stats.t.ppf(0.975, len(runs) - 1) * ys.std(0, ddof=1) / np.sqrt(len(runs))
    else:
        half = np.full_like(mean, np.nan)
    return {"grid": grid, "mean": mean, "low": mean - half, "high": mean + half, "end": end}


def summarise(runs: list[dict]) -> list[dict]:
    """One row per (task, obs): seeds, steps, final training success, steps to each level."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in runs:
        groups.setdefault((r["task"], r["obs"]), []).append(r)
    rows = []
    for (task, obs), rs in sorted(groups.items()):
        rs = sorted(rs, key=lambda r: r["seed"])
        curve = group_curve(rs)
        row = {"task": task, "obs": obs, "seeds": [r["seed"] for r in rs], "steps": curve["end"],
               "final_success": [float(r["success"][-1]) for r in rs], "curve": curve}
        for level in LEVELS:
            row[f"steps_to_{int(level * 100)}"] = [steps_to(r["step"], r["success"], level) for r in rs]
        rows.append(row)
    return rows


def _steps_cell(values: list[float | None]) -> str:
    got = [v for v in values if v is not None]
    if not got:
        return f"not reached (0/{len(values)})"
    mean = f"{np.mean(got) / 1000:.0f}k"
    return mean if len(got) == len(values) else f"{mean} ({len(got)}/{len(values)} seeds; the rest not reached)"


def markdown(rows: list[dict]) -> str:
    lines = ["| task | obs | seeds | steps | final training success (per seed) | steps to 50 % | steps to 90 % |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        final = ", ".join(f"{v:.2f}" for v in r["final_success"])
        lines.append(f"| {r['task']} | {r['obs']} | {len(r['seeds'])} | {r['steps'] / 1000:.0f}k | {final} | "
                     f"{_steps_cell(r['steps_to_50'])} | {_steps_cell(r['steps_to_90'])} |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], out: Path) -> list[Path]:
    from vtpolicy.figures import pyplot, save_figure

    plt = pyplot()
    paths = []
    for task in sorted({r["task"] for r in rows}):
        fig, ax = plt.subplots(figsize=(5.5, 3.4))
        for r in (r for r in rows if r["task"] == task):
            c, colour = r["curve"], COLOURS.get(r["obs"])
            ax.plot(c["grid"], c["mean"], color=colour, label=f"{r['obs']} ({len(r['seeds'])} seed{'s' * (len(r['seeds']) != 1)})")
            if len(r["seeds"]) > 1:
                ax.fill_between(c["grid"], np.clip(c["low"], 0, 1), np.clip(c["high"], 0, 1), color=colour, alpha=0.2)
        ax.set(xlabel="environment steps", ylabel="training success (last 100 episodes)", ylim=(-0.02, 1.02),
               title=f"{task}: mean over training seeds, 95 % interval")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
        fig.tight_layout()
        path = out / f"curves_{task}.png"
        save_figure(fig, path)
        paths.append(path)
    return paths


def register(sub) -> None:
    p = sub.add_parser("curves", help="learning curves of several train-expert runs: mean and interval over seeds",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="RUN", help="train-expert run directories (any tasks and obs types)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=run)


def run(args) -> int:
    runs, bad = [], 0
    for path in args.runs:
        try:
            runs.append(read_run(Path(path)))
        except (CurvesError, OSError, KeyError, json.JSONDecodeError) as e:
            print(f"vtpolicy curves: {e}", file=sys.stderr)
            bad += 1
    if not runs:
        print("vtpolicy curves: no readable run", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = summarise(runs)
    table = markdown(rows)
    (out / "curves.md").write_text(table, encoding="utf-8")
    write_json(out / "curves.json", [{k: v for k, v in r.items() if k != "curve"} for r in rows], newline=True)
    figures = plot(rows, out)
    print(table, end="")
    print(f"figures: {', '.join(str(p) for p in figures)}")
    return 1 if bad else 0
