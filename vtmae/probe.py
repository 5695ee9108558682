"""``vtmae probe``: what frozen ``h_IPL`` encodes, by linear probes fitted on train sessions and scored on
val sessions.

* Contact, when and where: one logistic regression per pad, from ``h_IPL`` to the frame's binary contact
  on that pad; AUROC and F1 per pad, and their mean over the pads that have both classes in val.
* The task: a multinomial logistic regression from ``h_IPL`` to the task id; accuracy and macro F1.

Probing contact from a model that is fed the tactile is trivial (the pads are its input). The comparison
that counts is a VT model encoded with ``--drop tactile`` (its tactile tokens left out of the sequence:
the image alone through the fusion encoder) against a V model of equal budget: whether visual-tactile
pretraining made the *image* representation contact-aware. The logistic regression is scikit-learn's on
standardised features (fitted on train only), seeded.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from vtdata.jsonio import write_json
from vtmae.checkpoint import load_model, resolve
from vtmae.data import frames_table
from vtmae.encode import encode_rows, progress_bar

DROPPABLE = ("tactile", "image")


def encode_frames(model, cfg, ds, split: str, drop: tuple[str, ...], batch_size: int = 64, device: str = "cpu",
                  max_frames: int | None = None, seed: int = 0, progress: bool = True):
    """(h_IPL (N, D), tactile (N, T) uint8, task id (N,), session id (N,)) of a split's frames (a seeded
    subsample of ``max_frames`` when given)."""
    df = frames_table(ds, split)
    if max_frames and len(df) > max_frames:
        keep = np.sort(np.random.default_rng(seed).choice(len(df), max_frames, replace=False))
        df = df.iloc[keep].reset_index(drop=True)
    with progress_bar(len(df), f"encode {split}", "frame", progress) as bar:
        h = encode_rows(model, cfg, ds, df, batch_size, device, drop, bar)
    tac = np.stack(df["tactile"].to_numpy()).astype(np.uint8)
    return h, tac, df["task_id"].fillna(-1).to_numpy().astype(np.int64), df["session_id"].to_numpy()


def _fit(x_train: np.ndarray, y_train: np.ndarray, seed: int, c: float):
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    clf = make_pipeline(StandardScaler(), LogisticRegression(C=c, max_iter=2000, random_state=seed))
    return clf.fit(x_train, y_train)


def probe_binary(x_train, y_train, x_val, y_val, seed: int = 0, c: float = 1.0) -> dict:
    """A logistic probe of one binary target: AUROC and F1 (threshold 0.5) on val, with the class shares.
    ``None`` where a split lacks one of the classes (AUROC is undefined there)."""
    from sklearn.metrics import f1_score, roc_auc_score

    y_train, y_val = np.asarray(y_train).astype(int), np.asarray(y_val).astype(int)
    out = {"train_positive": float(y_train.mean()) if len(y_train) else None,
           "val_positive": float(y_val.mean()) if len(y_val) else None, "auroc": None, "f1": None}
    if len(set(y_train.tolist())) < 2 or len(set(y_val.tolist())) < 2:
        return out
    clf = _fit(x_train, y_train, seed, c)
    p = clf.predict_proba(x_val)[:, 1]
    out["auroc"] = float(roc_auc_score(y_val, p))
    out["f1"] = float(f1_score(y_val, (p >= 0.5).astype(int), zero_division=0))
    return out


def probe_multiclass(x_train, y_train, x_val, y_val, seed: int = 0, c: float = 1.0) -> dict:
    from sklearn.metrics import accuracy_score, f1_score

    classes = sorted(set(np.asarray(y_train).tolist()))
    out = {"classes": classes, "accuracy": None, "macro_f1": None,
           "majority_accuracy": float(np.mean(np.asarray(y_val) == np.bincount(y_train).argmax())) if len(y_val) else None}
    if len(classes) < 2 or not len(y_val):
        return out
    pred = _fit(x_train, y_train, seed, c).predict(x_val)
    out["accuracy"] = float(accuracy_score(y_val, pred))
    out["macro_f1"] = float(f1_score(y_val, pred, average="macro", zero_division=0))
    return out


def _mean(values) -> float | None:
    v = [x for x in values if x is not None and not math.isnan(x)]
    return float(np.mean(v)) if v else None


def run_probe(checkpoint: str | Path, data: list[str], out: str | Path, drop: tuple[str, ...] = (),
              train_split: str = "train", val_split: str = "val", max_frames: int | None = None, seed: int = 0,
              device: str = "cpu", progress: bool = True) -> dict:
    """Encode both splits, fit and score the probes, write ``probe.json``, ``probe_pads.csv``, ``probe.png``."""
    import vtdata

    model, cfg = load_model(checkpoint, device)
    for d in drop:
        if d not in DROPPABLE:
            raise ValueError(f"--drop {d!r}: expected one of {', '.join(DROPPABLE)}")
        if not getattr(model, f"use_{d}"):
            raise ValueError(f"--drop {d}: a {cfg.modalities} model has no {d} tokens to drop")
    ds = vtdata.open(data)
    try:
        sessions = ds.sessions
        for split in (train_split, val_split):
            if not (sessions.split == split).any():
                raise ValueError(f"{', '.join(map(str, data))}: no sessions in split {split!r}; the probe fits on "
                                 f"{train_split!r} sessions and scores on {val_split!r} sessions")
        htr, ttr, ktr, _ = encode_frames(model, cfg, ds, train_split, drop, device=device, max_frames=max_frames,
                                         seed=seed, progress=progress)
        hva, tva, kva, sva = encode_frames(model, cfg, ds, val_split, drop, device=device, max_frames=max_frames,
                                           seed=seed, progress=progress)
        names = list(ds.layout.names)
    finally:
        ds.close()
    pads = [dict(pad=names[k], **probe_binary(htr, ttr[:, k], hva, tva[:, k], seed)) for k in range(len(names))]
    any_train, any_val = ttr.any(axis=1), tva.any(axis=1)
    result = {
        "checkpoint": str(resolve(checkpoint)), "modalities": cfg.modalities, "drop": list(drop),
        "data": [str(d) for d in data], "train_frames": len(htr), "val_frames": len(hva),
        "val_sessions": int(len(set(sva.tolist()))), "seed": seed,
        "contact": {"mean_auroc": _mean(p["auroc"] for p in pads), "mean_f1": _mean(p["f1"] for p in pads),
                    "pads_scored": sum(p["auroc"] is not None for p in pads),
                    "any_contact": probe_binary(htr, any_train, hva, any_val, seed), "pads": pads},
        "task": probe_multiclass(htr, ktr, hva, kva, seed),
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "probe.json", result, strict=False)
    with open(out / "probe_pads.csv", "w", encoding="utf-8") as fh:
        fh.write("pad,auroc,f1,train_positive,val_positive\n")
        for p in pads:
            fh.write(",".join("" if p[k] is None else (f"{p[k]:.4f}" if isinstance(p[k], float) else str(p[k]))
                              for k in ("pad", "auroc", "f1", "train_positive", "val_positive")) + "\n")
    _plot(result, out / "probe.png")
    return result


def _plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pads = result["contact"]["pads"]
    x = np.arange(len(pads))
    fig, ax = plt.subplots(figsize=(10, 3.2))
    ax.bar(x - 0.2, [p["auroc"] or 0 for p in pads], 0.4, label="AUROC")
    ax.bar(x + 0.2, [p["f1"] or 0 for p in pads], 0.4, label="F1")
    ax.axhline(0.5, color="grey", lw=0.8, ls="--")
    ax.set_xticks(x, [p["pad"] for p in pads], rotation=60, fontsize=7)
    ax.set_ylim(0, 1)
    drop = f" --drop {', '.join(result['drop'])}" if result["drop"] else ""
    task = result["task"]["accuracy"]
    ax.set_title(f"{result['modalities']}{drop}: contact probe per pad on {result['val_sessions']} val sessions "
                 f"(mean AUROC {result['contact']['mean_auroc'] or float('nan'):.3f}; task accuracy "
                 f"{float('nan') if task is None else task:.3f})", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)
