"""``vtpolicy compare EVAL [EVAL] [--a NAME --b NAME]``: paired differences between two policies on the
same episodes, with 95 % intervals (:func:`vtpolicy.evaluation.intervals.compare`), so that "better" and
"no difference" are statements. EVAL: a ``vtpolicy eval --out`` folder (its ``episodes.csv``) or the file.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

from vtpolicy.evaluation.intervals import CompareError, compare


def _episodes(path: Path) -> pd.DataFrame:
    f = path / "episodes.csv" if path.is_dir() else path
    if not f.is_file():
        raise CompareError(f"{path}: no episodes.csv (expected a `vtpolicy eval --out` folder or its episodes.csv)")
    df = pd.read_csv(f)
    if "config" not in df:
        df["config"] = df["policy"]
    return df


def _one(df: pd.DataFrame, name: str | None, where: str) -> tuple[str, pd.DataFrame]:
    configs = list(dict.fromkeys(df["config"]))
    if name is None:
        if len(configs) != 1:
            raise CompareError(f"{where}: holds {len(configs)} policies ({', '.join(map(str, configs[:4]))}); "
                               "name one with --a / --b")
        name = configs[0]
    match = [c for c in configs if str(c) == name or str(c).endswith("/" + name) or Path(str(c)).name == name]
    if len(match) != 1:
        raise CompareError(f"{where}: no single policy named {name!r}; it holds {', '.join(map(str, configs[:6]))}")
    return match[0], df[df["config"] == match[0]]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("compare", help="paired differences between two policies on the same episodes",
                       description="Success of policy a minus policy b on the episodes both were evaluated on (same "
                       "task, objects, seed, episode and reset seed), per task and objects, with a 95 %% interval "
                       "(bootstrap over seeds, then episodes; with several training runs a side, the runs paired by "
                       "training seed and the bootstrap over training seeds, then episodes) and the verdict: a better, "
                       "b better, or no difference measured (the interval covers 0).")
    p.add_argument("evals", nargs="+", type=Path, metavar="EVAL", help="one or two `vtpolicy eval --out` folders")
    p.add_argument("--a", help="policy a (a run's path or name; default: the first folder's only policy)")
    p.add_argument("--b", help="policy b (default: the second folder's only policy)")
    p.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples (default 2000)")
    p.add_argument("--out", type=Path, help="also write the table as CSV")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        if len(args.evals) > 2:
            raise CompareError("give one evaluation folder with two policies, or two folders")
        first = _episodes(args.evals[0])
        second = _episodes(args.evals[-1]) if len(args.evals) == 2 else first
        if len(args.evals) == 1 and (args.a is None or args.b is None) and first["config"].nunique() != 2:
            raise CompareError(f"{args.evals[0]}: name the two policies to compare with --a and --b")
        if len(args.evals) == 1 and args.a is None:
            a_name, b_name = list(dict.fromkeys(first["config"]))
            a, b = first[first["config"] == a_name], first[first["config"] == b_name]
        else:
            a_name, a = _one(first, args.a, str(args.evals[0]))
            b_name, b = _one(second, args.b, str(args.evals[-1]))
        table = compare(a, b, args.resamples)
    except CompareError as exc:
        print(f"vtpolicy compare: {exc}", file=sys.stderr)
        return 1
    print(f"a = {a_name}\nb = {b_name}\n")
    print("| task | objects | training runs | seeds | episodes | success a | success b | a - b (95 % interval) | verdict |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in table.itertuples():
        print(f"| {r.task} | {r.split} | {r.runs} | {r.seeds} | {r.episodes} | {r.success_a:.2f} | {r.success_b:.2f} | "
              f"{r.diff:+.2f} ({r.diff_lo:+.2f} to {r.diff_hi:+.2f}) | {r.verdict} |")
    if args.out:
        table.assign(a=a_name, b=b_name).to_csv(args.out, index=False)
    return 0
