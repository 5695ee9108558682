"""``vtpolicy budget``: students' success against their label budget, online (β < 1 in some round) against
offline imitation (β = 1 throughout), with intervals over training seeds and the paired difference.

Each EVAL is a ``vtpolicy eval --out`` folder of distill runs (any number of runs, budgets and modes, e.g.
one folder per budget and mode, each with the runs of 3 training seeds). A run's mode comes from its
``distill_config.json`` (β), its labels from its ``metrics.csv`` (the frames of the aggregate after the last
round). Runs of one mode whose requested budget (rounds × steps per round) is the same form one point: the
mean success over training seeds (each seed's success: the mean over its evaluation episodes, nominal
light) with the 95 % Student-t interval, at the mean of their label counts. Where both modes have a
budget, online − offline is computed on the same episodes, paired by training seed
(:func:`vtpolicy.evaluation.intervals.compare`: bootstrap over training seeds, then episodes).

    vtpolicy budget runs/budget/eval_* --out runs/budget/summary [--split train]

Writes ``budget.png`` (one panel per object split), ``budget.md`` and ``budget.csv``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import pandas as pd

from vtpolicy.evaluation.intervals import CompareError, compare, seed_interval

COLOURS = {"online": "tab:green", "offline": "tab:gray"}


class BudgetError(ValueError):
    pass


def run_info(policy: str) -> dict:
    """Mode, requested budget, labels and seed of the distill run a policy path belongs to."""
    path = Path(policy)
    for d in (path, *path.parents):
        cfg_path = d / "distill_config.json"
        if cfg_path.is_file():
            break
    else:
        raise BudgetError(f"{policy}: not inside a vtpolicy distill run (no distill_config.json above it)")
    cfg = json.loads(cfg_path.read_text(encoding="utf-8"))
    rows = list(csv.DictReader((d / "metrics.csv").open(encoding="utf-8"))) if (d / "metrics.csv").is_file() else []
    if not rows:
        raise BudgetError(f"{d}: no metrics.csv rows (the run has no finished round)")
    beta = [float(b) for b in cfg["beta"]]
    rounds = int(cfg["rounds"])
    online = any(beta[min(r, len(beta) - 1)] < 1.0 for r in range(rounds))
    return {"run": str(d), "mode": "online" if online else "offline", "budget": rounds * int(cfg["steps_per_round"]),
            "labels": int(rows[-1]["frames"]), "train_seed": int(cfg["seed"])}


def read(evals: list[Path]) -> pd.DataFrame:
    """Every nominal-light episode of the folders, with its run's mode, budget and labels."""
    frames = []
    for e in evals:
        f = e / "episodes.csv" if e.is_dir() else e
        if not f.is_file():
            raise BudgetError(f"{e}: no episodes.csv (expected a `vtpolicy eval --out` folder)")
        df = pd.read_csv(f)
        frames.append(df[df["sweep"] == "nominal"] if "sweep" in df else df)
    df = pd.concat(frames, ignore_index=True)
    info = pd.DataFrame([run_info(p) for p in dict.fromkeys(df["policy"])]).assign(policy=list(dict.fromkeys(df["policy"])))
    return df.drop(columns=[c for c in ("train_seed",) if c in df]).merge(info, on="policy")


def points(df: pd.DataFrame) -> pd.DataFrame:
    """One row per (split, mode, budget): seeds, mean labels, mean success and its t interval over seeds."""
    rows = []
    for (split, mode, budget), g in df.groupby(["split", "mode", "budget"]):
        per_seed = g.groupby("train_seed")["success"].mean()
        ci = seed_interval(per_seed.to_numpy())
        rows.append({"split": split, "mode": mode, "budget": int(budget), "labels": float(g.groupby("train_seed")["labels"].first().mean()),
                     "seeds": len(per_seed), "episodes": len(g), "success": ci["mean"], "low": ci["low"], "high": ci["high"]})
    return pd.DataFrame(rows)


def differences(df: pd.DataFrame) -> pd.DataFrame:
    """online − offline per (budget, task, split) on the same episodes, paired by training seed."""
    out = []
    for budget, g in df.groupby("budget"):
        on, off = g[g["mode"] == "online"], g[g["mode"] == "offline"]
        if on.empty or off.empty:
            continue
        try:
            out.append(compare(on, off).assign(budget=int(budget)))
        except CompareError as exc:
            raise BudgetError(f"budget {budget}: {exc}") from None
    return pd.concat(out, ignore_index=True) if out else pd.DataFrame()


def markdown(pts: pd.DataFrame, diffs: pd.DataFrame) -> str:
    lines = ["| objects | budget (steps) | labels | online (95 % interval over seeds) | offline | online − offline "
             "(paired, 95 %) | verdict |", "|---|---|---|---|---|---|---|"]
    for (split, budget), g in pts.groupby(["split", "budget"]):
        cell = {}
        for r in g.itertuples():
            cell[r.mode] = f"{r.success:.2f} [{r.low:.2f}, {r.high:.2f}] ({r.seeds} seeds)"
        labels = ", ".join(f"{r.mode} {r.labels:.0f}" for r in g.itertuples())
        d = diffs[(diffs["budget"] == budget) & (diffs["split"] == split)] if len(diffs) else diffs
        if len(d):  # over tasks: the mean of the per-task differences is not a paired statement; list them
            diff = "; ".join(f"{r.task} {r.diff:+.2f} ({r.diff_lo:+.2f} to {r.diff_hi:+.2f})" for r in d.itertuples())
            verdict = "; ".join(f"{r.task}: {r.verdict}" for r in d.itertuples())
        else:
            diff = verdict = "–"
        lines.append(f"| {split} | {budget} | {labels} | {cell.get('online', '–')} | {cell.get('offline', '–')} | "
                     f"{diff} | {verdict} |")
    return "\n".join(lines) + "\n"


def plot(pts: pd.DataFrame, path: Path) -> None:
    from vtpolicy.figures import pyplot, save_figure

    plt = pyplot()
    splits = list(dict.fromkeys(pts["split"]))
    fig, axes = plt.subplots(1, len(splits), figsize=(4.6 * len(splits), 3.4), squeeze=False)
    for ax, split in zip(axes[0], splits):
        for mode, g in pts[pts["split"] == split].groupby("mode"):
            g = g.sort_values("labels")
            ax.errorbar(g["labels"], g["success"], yerr=[g["success"] - g["low"], g["high"] - g["success"]],
                        marker="o", capsize=3, color=COLOURS.get(mode), label=f"{mode} ({int(g['seeds'].min())}+ seeds)")
        ax.set(xscale="log", xlabel="labels (frames in the aggregate)", ylabel="success (mean over tasks)",
               ylim=(-0.02, 1.02), title=f"{split} objects")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def register(sub) -> None:
    p = sub.add_parser("budget", help="students' success against their label budget, online vs offline imitation",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("evals", nargs="+", type=Path, metavar="EVAL", help="`vtpolicy eval --out` folders of distill runs")
    p.add_argument("--out", required=True, type=Path, metavar="DIR")
    p.set_defaults(func=run)


def run(args) -> int:
    try:
        df = read(args.evals)
        pts, diffs = points(df), differences(df)
    except (BudgetError, OSError, KeyError, json.JSONDecodeError) as exc:
        print(f"vtpolicy budget: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    table = markdown(pts, diffs)
    (args.out / "budget.md").write_text(table, encoding="utf-8")
    pts.to_csv(args.out / "budget.csv", index=False)
    if len(diffs):
        diffs.to_csv(args.out / "differences.csv", index=False)
    plot(pts, args.out / "budget.png")
    print(table, end="")
    return 0
