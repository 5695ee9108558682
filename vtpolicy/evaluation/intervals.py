"""Intervals that make evaluation results statements: a 95 % Wilson interval for each success rate, and
paired differences between two policies on the same episodes with a bootstrap interval.

Wilson (score) interval, not the normal approximation: it stays inside [0, 1] and is not empty at 0 or
10 of 10. A difference between two policies is computed on paired episodes (same task, objects, seed,
episode and reset seed: the same initial state), its interval by a hierarchical bootstrap (seeds
resampled, then episodes within each seed), so that the evaluation seeds' spread is in it. Where a side
holds several runs of one configuration (training seeds), runs are paired by training seed and the
bootstrap resamples the training seeds first (then episodes): the spread between training runs is then in
the interval, which is what "VT learns better than V" is a statement about. Written by
hand: a few lines of numpy; scipy's ``bootstrap`` neither pairs nor resamples in two levels.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

Z95 = 1.959963984540054
PAIR_KEYS = ("task", "split", "object", "seed", "episode", "reset_seed")
"""What makes two episodes the same episode for two policies."""


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of ``successes`` of ``n`` (NaN, NaN for n = 0)."""
    if n <= 0:
        return float("nan"), float("nan")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def seed_interval(values, confidence: float = 0.95) -> dict:
    """Mean of per-run values (e.g. each training seed's success rate) with the Student-t interval over
    the runs: ``{"mean", "low", "high"}``; the interval is NaN with fewer than 2 runs."""
    from scipy import stats

    v = np.asarray(values, np.float64)
    mean = float(v.mean()) if len(v) else float("nan")
    if len(v) < 2:
        return {"mean": mean, "low": float("nan"), "high": float("nan")}
    half = float(stats.t.ppf(0.5 + confidence / 2, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v)))
    return {"mean": mean, "low": mean - half, "high": mean + half}


def paired_bootstrap(diff: np.ndarray, seeds: np.ndarray, resamples: int = 2000, rng_seed: int = 0) -> tuple[float, float, float]:
    """Mean of the per-episode differences ``diff`` and its 95 % interval: resample the seeds with
    replacement, then each chosen seed's episodes with replacement."""
    diff, seeds = np.asarray(diff, np.float64), np.asarray(seeds)
    groups = [diff[seeds == s] for s in np.unique(seeds)]
    rng = np.random.default_rng(rng_seed)
    stats = np.empty(resamples)
    for b in range(resamples):
        picked = [groups[i] for i in rng.integers(0, len(groups), len(groups))]
        stats[b] = np.concatenate([g[rng.integers(0, len(g), len(g))] for g in picked]).mean()
    lo, hi = np.percentile(stats, [2.5, 97.5])
    return float(diff.mean()), float(lo), float(hi)


def _runs(df: pd.DataFrame) -> int:
    return int(df["policy"].nunique()) if "policy" in df else 1


class CompareError(ValueError):
    """Two evaluations that cannot be compared; the message is one line saying why."""


def compare(a: pd.DataFrame, b: pd.DataFrame, resamples: int = 2000) -> pd.DataFrame:
    """Per (task, split): success of ``a`` and of ``b`` on their shared nominal episodes, the difference a - b
    with its 95 % paired bootstrap interval, and the verdict (better, worse, or no difference measured)."""
    def nominal(df):
        return df[df["sweep"] == "nominal"] if "sweep" in df else df

    a, b = nominal(a), nominal(b)
    keys = list(PAIR_KEYS)
    by_run = max(_runs(a), _runs(b)) > 1
    if by_run:
        for side, df in (("a", a), ("b", b)):
            if "train_seed" not in df or df["train_seed"].isna().any():
                raise CompareError(f"policy {side} has several runs but its episodes carry no training seed to pair "
                                   "them by (evaluations before train_seed was recorded): evaluate again")
        keys.append("train_seed")
    pairs = a[keys + ["success"]].merge(b[keys + ["success"]], on=keys, suffixes=("_a", "_b"))
    if pairs.empty:
        raise CompareError("the two evaluations share no episode (same task, objects, seed, episode and reset seed"
                           f"{', training seed' if by_run else ''}): evaluate both with the same --tasks, --objects, "
                           "--seeds and --episodes")
    top = "train_seed" if by_run else "seed"
    rows = []
    for (task, split), g in pairs.groupby(["task", "split"], sort=False):
        d = (g["success_a"] - g["success_b"]).to_numpy(np.float64)
        mean, lo, hi = paired_bootstrap(d, g[top].to_numpy(), resamples)
        verdict = "a better" if lo > 0 else "b better" if hi < 0 else "no difference measured"
        rows.append({"task": task, "split": split, "episodes": len(g), "seeds": int(g["seed"].nunique()),
                     "runs": int(g["train_seed"].nunique()) if by_run else 1,
                     "success_a": float(g["success_a"].mean()), "success_b": float(g["success_b"].mean()),
                     "diff": mean, "diff_lo": lo, "diff_hi": hi, "verdict": verdict})
    return pd.DataFrame(rows)
