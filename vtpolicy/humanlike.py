"""``vtpolicy humanlike``: do a policy's contacts look like a human's? (the paper's contact analysis)

For each task present in both stores: the three sensors most active in the reference (share of frames
in contact), the durations of their contact segments (``Dataset.stats(task=...)``) in the rollouts and
in the reference, a Gaussian kernel density estimate of each (scipy), and the mean squared difference of
the two densities on a common grid: 0 for identical distributions, growing as they part. The reference
is any store (human glove sessions, simulated demonstrations); the rollouts are any store too (a DAgger
round, an eval run written as a store). Violin plots show both side by side.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from vtdata.jsonio import write_json

GRID = 256
TOP = 3


def kde_mse(a: np.ndarray, b: np.ndarray, grid: int = GRID) -> float | None:
    """Mean squared difference of the two samples' Gaussian KDEs on a common grid (None when either has
    fewer than two distinct values: no density to estimate)."""
    from scipy.stats import gaussian_kde

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(np.unique(a)) < 2 or len(np.unique(b)) < 2:
        return None
    lo, hi = min(a.min(), b.min()), max(a.max(), b.max())
    pad = 0.1 * (hi - lo)
    x = np.linspace(lo - pad, hi + pad, grid)
    return float(np.mean((gaussian_kde(a)(x) - gaussian_kde(b)(x)) ** 2))


def compare(rollouts, reference, top: int = TOP) -> dict:
    """Per task: the reference's ``top`` most active sensors, their segment durations and the KDE MSE."""
    tasks_r = set(rollouts.sessions.task_id.dropna().astype(int))
    tasks_h = set(reference.sessions.task_id.dropna().astype(int))
    from vtdata.tasks import task_names

    out = {}
    for tid in sorted(tasks_r & tasks_h):
        sr, sh = rollouts.stats(task=tid), reference.stats(task=tid)
        sensors = list(sh["activation_frequency"].sort_values(ascending=False).index[:top])
        rows = []
        for name in sensors:
            dr, dh = sr["contact_segments_s"][name], sh["contact_segments_s"][name]
            rows.append({"sensor": name, "activation_rollouts": float(sr["activation_frequency"][name]),
                         "activation_reference": float(sh["activation_frequency"][name]),
                         "segments_rollouts": len(dr), "segments_reference": len(dh),
                         "median_s_rollouts": float(np.median(dr)) if len(dr) else None,
                         "median_s_reference": float(np.median(dh)) if len(dh) else None,
                         "kde_mse": kde_mse(dr, dh), "durations_rollouts": dr.tolist(), "durations_reference": dh.tolist()})
        scored = [r["kde_mse"] for r in rows if r["kde_mse"] is not None]
        out[task_names()[tid]] = {"sensors": rows, "mean_kde_mse": float(np.mean(scored)) if scored else None}
    return out


def violins(result: dict, path: Path) -> None:
    from vtpolicy.figures import pyplot, save_figure

    plt = pyplot()
    tasks = list(result)
    fig, axes = plt.subplots(1, max(1, len(tasks)), figsize=(3.4 * max(1, len(tasks)), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        rows = result[task]["sensors"]
        for i, r in enumerate(rows):
            for j, (key, color) in enumerate((("durations_reference", "tab:blue"), ("durations_rollouts", "tab:orange"))):
                d = r[key]
                if len(d) >= 2:
                    parts = ax.violinplot([d], positions=[3 * i + j], widths=0.9, showmedians=True)
                    for b in parts["bodies"]:
                        b.set_facecolor(color)
                        b.set_alpha(0.6)
        ax.set_xticks([3 * i + 0.5 for i in range(len(rows))], [r["sensor"] for r in rows], fontsize=7)
        mse = result[task]["mean_kde_mse"]
        ax.set_title(f"{task}\nKDE MSE {'n/a' if mse is None else f'{mse:.3g}'}", fontsize=8)
        ax.set_ylabel("contact segment (s)", fontsize=8)
    axes[0][0].plot([], [], color="tab:blue", lw=6, alpha=0.6, label="reference")
    axes[0][0].plot([], [], color="tab:orange", lw=6, alpha=0.6, label="rollouts")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def register(sub) -> None:
    p = sub.add_parser("humanlike", help="contact durations of rollouts vs a reference store (KDE MSE, violins)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rollouts", nargs="+", required=True, metavar="STORE", help="the policy's episodes as stores")
    p.add_argument("--reference", nargs="+", required=True, metavar="STORE", help="human or demonstration stores")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--top", type=int, default=TOP, help="sensors per task, the reference's most active (default: 3)")
    p.set_defaults(func=run)


def run(args) -> int:
    import vtdata
    from vtdata.dataset import StoreError
    from vtdata.store.manifest import ManifestError

    try:
        result = compare(vtdata.open(args.rollouts), vtdata.open(args.reference), args.top)
    except (StoreError, ManifestError, OSError) as e:
        print(f"vtpolicy humanlike: {e}", file=sys.stderr)
        return 2
    if not result:
        print("vtpolicy humanlike: the rollouts and the reference share no task", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "humanlike.json", result)
    violins(result, out / "humanlike.png")
    for task, r in result.items():
        mse = "n/a" if r["mean_kde_mse"] is None else f"{r['mean_kde_mse']:.4g}"
        print(f"{task}: KDE MSE {mse} over {', '.join(s['sensor'] for s in r['sensors'])}")
    return 0
