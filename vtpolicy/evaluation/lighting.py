"""``vtpolicy lighting EVAL... --out DIR``: policies of several kinds (e.g. VT and V experts over their
training seeds) under the lighting sweep, on one figure, with intervals and paired differences.

Each EVAL is a ``vtpolicy eval --lighting sweep --out`` folder: one kind of policy, any number of runs of
it (training seeds). For each lighting condition (one factor moved from the nominal light, the others at
the nominal: ``vtpolicy.evaluation.run.LIGHT_SWEEP``) a kind's success is the mean over its runs of each
run's success rate, with the 95 % Student-t interval over the runs. The first EVAL minus each other, per
condition, is paired on the same episodes (same task, objects, seed, episode, reset seed and training
seed: :func:`vtpolicy.evaluation.intervals.paired_bootstrap`, training seeds resampled, then episodes).

    vtpolicy lighting runs/claims/lighting_vt runs/claims/lighting_v --names VT V --out runs/claims/lighting

Writes ``lighting.png`` (one panel per factor, one line and band per kind, the nominal light dashed),
``lighting.md`` and ``lighting.csv``.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from vtpolicy.evaluation.intervals import PAIR_KEYS, paired_bootstrap, seed_interval

FACTORS = ("azimuth", "elevation", "intensity")
UNITS = {"azimuth": "deg", "elevation": "deg", "intensity": "×"}


class LightingError(ValueError):
    pass


def read(path: Path) -> pd.DataFrame:
    """The episodes of one ``vtpolicy eval --lighting sweep`` folder, each with its condition's
    ``factor`` and ``value`` (``nominal`` for the nominal light)."""
    f = path / "episodes.csv" if path.is_dir() else path
    if not f.is_file():
        raise LightingError(f"{path}: no episodes.csv (expected a `vtpolicy eval --lighting sweep --out` folder)")
    df = pd.read_csv(f)
    missing = [c for c in ("sweep", "success", "policy", *FACTORS) if c not in df]
    if missing:
        raise LightingError(f"{f}: no column {missing[0]!r} (evaluate with `vtpolicy eval --lighting sweep`)")
    if not df["sweep"].isin(FACTORS).any():
        raise LightingError(f"{f}: no swept episodes (evaluate with `vtpolicy eval --lighting sweep`)")
    if "train_seed" not in df or df["train_seed"].isna().any():
        df["train_seed"] = pd.factorize(df["policy"])[0]  # one run a training seed; pairing then by run order
    df["factor"] = df["sweep"]
    df["value"] = np.nan
    for f in FACTORS:
        df.loc[df["sweep"] == f, "value"] = df.loc[df["sweep"] == f, f]
    return df


def conditions(df: pd.DataFrame, kind: str) -> pd.DataFrame:
    """One row per (task, split, factor, value): runs, episodes, success and its interval over runs."""
    rows = []
    for (task, split, factor, value), g in df[df["factor"] != "nominal"].groupby(["task", "split", "factor", "value"]):
        per_run = g.groupby("train_seed")["success"].mean()
        ci = seed_interval(per_run.to_numpy())
        rows.append({"kind": kind, "task": task, "split": split, "factor": factor, "value": float(value),
                     "runs": len(per_run), "episodes": len(g), **ci})
    nominal = df[df["factor"] == "nominal"]
    for (task, split), g in nominal.groupby(["task", "split"]):
        ci = seed_interval(g.groupby("train_seed")["success"].mean().to_numpy())
        rows.append({"kind": kind, "task": task, "split": split, "factor": "nominal", "value": np.nan,
                     "runs": int(g["train_seed"].nunique()), "episodes": len(g), **ci})
    return pd.DataFrame(rows)


def differences(a: pd.DataFrame, b: pd.DataFrame, resamples: int = 2000) -> pd.DataFrame:
    """a − b per (task, split, factor, value) on the episodes both ran, paired by training seed."""
    keys = [*PAIR_KEYS, "train_seed", "factor", "value"]
    pairs = a[keys + ["success"]].merge(b[keys + ["success"]], on=keys, suffixes=("_a", "_b"))
    pairs = pairs.fillna({"value": -1.0})  # the nominal light: one group
    rows = []
    for (task, split, factor, value), g in pairs.groupby(["task", "split", "factor", "value"]):
        d = (g["success_a"] - g["success_b"]).to_numpy(np.float64)
        mean, lo, hi = paired_bootstrap(d, g["train_seed"].to_numpy(), resamples)
        rows.append({"task": task, "split": split, "factor": factor, "value": np.nan if factor == "nominal" else value,
                     "episodes": len(g), "diff": mean, "diff_lo": lo, "diff_hi": hi,
                     "verdict": "a better" if lo > 0 else "b better" if hi < 0 else "no difference measured"})
    return pd.DataFrame(rows)


def _cell(r) -> str:
    if not np.isfinite(r.low):
        return f"{r.mean:.2f} ({r.runs} run)"
    return f"{r.mean:.2f} [{r.low:.2f}, {r.high:.2f}]"


def markdown(table: pd.DataFrame, diffs: dict[str, pd.DataFrame], names: list[str]) -> str:
    head = ["task", "objects", "light", *[f"{n} (95 % over runs)" for n in names],
            *[f"{names[0]} − {n} (paired, 95 %)" for n in names[1:]]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    order = {f: i for i, f in enumerate(("nominal", *FACTORS))}
    keys = table[["task", "split", "factor", "value"]].drop_duplicates()
    keys = keys.assign(o=keys["factor"].map(order)).sort_values(["task", "split", "o", "value"])
    def same(df, k):
        hit = (df["task"] == k.task) & (df["split"] == k.split) & (df["factor"] == k.factor)
        return df[hit & ((df["value"] == k.value) | (df["value"].isna() & (k.factor == "nominal")))]

    for k in keys.itertuples():
        light = "nominal" if k.factor == "nominal" else f"{k.factor} {k.value:g} {UNITS[k.factor]}"
        cells = []
        for n in names:
            r = same(table[table["kind"] == n], k)
            cells.append(_cell(next(r.itertuples())) if len(r) else "–")
        for n in names[1:]:
            d = same(diffs[n], k) if len(diffs[n]) else diffs[n]
            cells.append("–" if not len(d) else
                         "{:+.2f} ({:+.2f} to {:+.2f}): {}".format(*next(d[["diff", "diff_lo", "diff_hi", "verdict"]]
                                                                        .itertuples(index=False))))
        lines.append(f"| {k.task} | {k.split} | {light} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(table: pd.DataFrame, names: list[str], path: Path) -> None:
    from vtpolicy.figures import pyplot, save_figure

    plt = pyplot()
    panels = [(t, s) for t, s in table[["task", "split"]].drop_duplicates().itertuples(index=False)]
    factors = [f for f in FACTORS if table["factor"].eq(f).any()]
    fig, axes = plt.subplots(len(panels), len(factors), figsize=(4 * len(factors), 3.2 * len(panels)), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (task, split) in enumerate(panels):
        for j, factor in enumerate(factors):
            ax = axes[i][j]
            for c, name in enumerate(names):
                mine = table[(table["kind"] == name) & (table["task"] == task) & (table["split"] == split)]
                g = mine[mine["factor"] == factor].sort_values("value")
                colour = colours[c % len(colours)]
                ax.plot(g["value"], g["mean"], marker="o", color=colour, label=f"{name} ({int(g['runs'].max())} runs)")
                ax.fill_between(g["value"], g["low"], g["high"], color=colour, alpha=0.15, linewidth=0)
                nominal = mine[mine["factor"] == "nominal"]
                if len(nominal):
                    ax.axhline(float(nominal["mean"].iloc[0]), color=colour, linestyle="--", linewidth=0.8)
            ax.set(xlabel=f"{factor} ({UNITS[factor]})", ylabel="success rate", ylim=(-0.03, 1.03),
                   title=f"{task}, {split} objects" if j == 0 else None)
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle("success under the lighting sweep: mean and 95 % interval over training runs (dashed: nominal light)",
                 fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


def register(sub) -> None:
    p = sub.add_parser("lighting", help="kinds of policy under the lighting sweep on one figure, with paired differences",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("evals", nargs="+", type=Path, metavar="EVAL",
                   help="`vtpolicy eval --lighting sweep --out` folders, one kind of policy each")
    p.add_argument("--names", nargs="+", metavar="NAME", help="a name per EVAL (default: the folders' names)")
    p.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples (default 2000)")
    p.add_argument("--out", required=True, type=Path, metavar="DIR")
    p.set_defaults(func=run)


def run(args) -> int:
    names = args.names or [Path(e).name for e in args.evals]
    try:
        if len(names) != len(args.evals) or len(set(names)) != len(names):
            raise LightingError(f"--names: {len(names)} distinct names for {len(args.evals)} folders expected")
        frames = {n: read(e) for n, e in zip(names, args.evals)}
        table = pd.concat([conditions(df, n) for n, df in frames.items()], ignore_index=True)
        diffs = {n: differences(frames[names[0]], frames[n], args.resamples) for n in names[1:]}
    except (LightingError, OSError, KeyError, pd.errors.ParserError) as exc:
        print(f"vtpolicy lighting: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    text = markdown(table, diffs, names)
    (args.out / "lighting.md").write_text(text, encoding="utf-8")
    table.to_csv(args.out / "lighting.csv", index=False)
    for n, d in diffs.items():
        if len(d):
            safe = re.sub(r"[^A-Za-z0-9_.-]", "_", f"differences_{names[0]}_minus_{n}")  # names become file names
            d.to_csv(args.out / f"{safe}.csv", index=False)
    plot(table, names, args.out / "lighting.png")
    print(text, end="")
    return 0
