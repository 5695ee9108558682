"""``vtmae headroom``: how well contact can be read from the pixels at all, against the same model given pads.

Before any claim that visual-tactile pretraining makes the *image* representation contact-aware, the data
must leave room for it: if a supervised image model reads every pad's contact from the pixels, a V model
can too, and touch cannot add anything. This trains a small CNN with full contact labels on the train
sessions and scores it on held-out (val) sessions, in three variants of the same network and budget:

* ``pixels``: the image alone;
* ``pads``: half of the pads alone (each frame shows a random half; the other half is predicted);
* ``pixels+pads``: the image and half of the pads.

All three are scored on the same hidden half of the val pads (fixed masks): mean AUROC over the pads that
have both classes, and the AUROC of "any pad in contact". ``pixels`` near 1 means no headroom.

The network is ours (a four-layer CNN written here, 60k parameters): a supervised reference of the size
that trains on the 2-core CPU in a few minutes, not a model to reuse.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vtdata.jsonio import write_json
from vtmae.data import frame_images, frames_table, normalise
from vtmae.encode import progress_bar

VARIANTS = ("pixels", "pads", "pixels+pads")


class ContactNet(nn.Module):
    """Image (optional) and a masked pad vector (optional) -> one contact logit per pad."""

    def __init__(self, n_pads: int, use_image: bool, use_pads: bool, width: int = 32):
        super().__init__()
        self.use_image, self.use_pads = use_image, use_pads
        feats = 0
        if use_image:
            chans = [3, width, 2 * width, 2 * width, 2 * width]
            layers: list[nn.Module] = []
            for a, b in zip(chans[:-1], chans[1:]):
                layers += [nn.Conv2d(a, b, 3, stride=2, padding=1), nn.BatchNorm2d(b), nn.ReLU(inplace=True)]
            self.cnn = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten())
            feats += chans[-1]
        if use_pads:
            self.pads = nn.Sequential(nn.Linear(2 * n_pads, 64), nn.ReLU(inplace=True))
            feats += 64
        self.head = nn.Sequential(nn.Linear(feats, 128), nn.ReLU(inplace=True), nn.Linear(128, n_pads))

    def forward(self, images: torch.Tensor | None, pads: torch.Tensor, shown: torch.Tensor) -> torch.Tensor:
        parts = []
        if self.use_image:
            parts.append(self.cnn(images))
        if self.use_pads:
            parts.append(self.pads(torch.cat([pads * shown, shown], dim=1)))
        return self.head(torch.cat(parts, dim=1))


def _load(ds, split: str, image_size: int, progress: bool) -> tuple[np.ndarray, np.ndarray]:
    df = frames_table(ds, split)
    if not len(df):
        raise ValueError(f"no frames in split {split!r}: the headroom fits on train sessions and scores on val")
    images = np.empty((len(df), 3, image_size, image_size), np.uint8)
    with progress_bar(len(df), f"load {split}", "frame", progress) as bar:
        for start in range(0, len(df), 256):
            rows = df.iloc[start:start + 256]
            images[start:start + len(rows)] = frame_images(ds, rows, image_size)
            bar.update(len(rows))
    if df["tactile"].isna().any():
        raise ValueError(f"split {split!r} has frames without tactile: the headroom needs contact labels on every frame")
    return images, np.stack(df["tactile"].to_numpy()).astype(np.float32)


def _aurocs(y: np.ndarray, p: np.ndarray, hidden: np.ndarray) -> tuple[list[float | None], float | None]:
    """Per-pad AUROC over the hidden entries, and any-contact AUROC over frames with a hidden pad."""
    from sklearn.metrics import roc_auc_score

    per = []
    for k in range(y.shape[1]):
        yk, pk = y[hidden[:, k], k], p[hidden[:, k], k]
        per.append(float(roc_auc_score(yk, pk)) if len(set(yk.tolist())) == 2 else None)
    rows = hidden.any(axis=1)
    y_any = (y * hidden).max(axis=1)[rows]
    p_any = np.where(hidden, p, 0.0).max(axis=1)[rows]
    return per, float(roc_auc_score(y_any, p_any)) if len(set(y_any.tolist())) == 2 else None


def _mean(values) -> float | None:
    v = [x for x in values if x is not None and not math.isnan(x)]
    return float(np.mean(v)) if v else None


def fit_variant(variant: str, train: tuple, val: tuple, hidden: np.ndarray, epochs: int, seed: int,
                batch_size: int = 64, lr: float = 1e-3, progress: bool = True) -> dict:
    """Train one variant on ``train`` (images, labels) and score it on ``val``'s ``hidden`` entries."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    (xi, y), (vi, vy) = train, val
    net = ContactNet(y.shape[1], "pixels" in variant, "pads" in variant)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    loss_fn = nn.BCEWithLogitsLoss(reduction="none")
    steps = epochs * math.ceil(len(y) / batch_size)
    t0 = time.process_time()
    net.train()
    with progress_bar(steps, f"headroom {variant}", "step", progress) as bar:
        for _ in range(epochs):
            order = rng.permutation(len(y))
            for start in range(0, len(y), batch_size):
                idx = order[start:start + batch_size]
                target = torch.from_numpy(y[idx])
                shown = torch.from_numpy((rng.random(target.shape) < 0.5).astype(np.float32))
                images = normalise(xi[idx], "cpu") if net.use_image else None
                loss = loss_fn(net(images, target, shown), target)
                weight = 1 - shown if net.use_pads else torch.ones_like(shown)  # shown pads are no question
                loss = (loss * weight).sum() / weight.sum().clamp(min=1)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                bar.update(1)
    net.eval()
    probs = np.zeros_like(vy)
    with torch.inference_mode():
        for start in range(0, len(vy), 256):
            sl = slice(start, start + 256)
            images = normalise(vi[sl], "cpu") if net.use_image else None
            shown = torch.from_numpy((~hidden[sl]).astype(np.float32))
            probs[sl] = torch.sigmoid(net(images, torch.from_numpy(vy[sl]), shown)).numpy()
    per, any_auc = _aurocs(vy, probs, hidden)
    return {"variant": variant, "mean_auroc": _mean(per), "any_contact_auroc": any_auc, "pads": per,
            "pads_scored": sum(p is not None for p in per), "train_steps": steps,
            "cpu_s": round(time.process_time() - t0, 1)}


def run_headroom(data: list[str], out: str | Path, image_size: int = 64, epochs: int = 6, seed: int = 0,
                 variants: tuple[str, ...] = VARIANTS, progress: bool = True) -> dict:
    """Fit every variant, write ``headroom.json``; returns it."""
    import vtdata

    for v in variants:
        if v not in VARIANTS:
            raise ValueError(f"variant {v!r}: expected one of {', '.join(VARIANTS)}")
    torch.set_num_threads(1)
    ds = vtdata.open(data)
    try:
        train, val = (_load(ds, s, image_size, progress) for s in ("train", "val"))
        names = list(ds.layout.names)
        worlds = sorted({str(w) for w in ds.sessions["world"].dropna()}) if "world" in ds.sessions else []
    finally:
        ds.close()
    hidden = np.random.default_rng([seed, 1]).random(val[1].shape) >= 0.5
    result = {"data": [str(d) for d in data], "worlds": worlds, "seed": seed, "epochs": epochs,
              "image_size": image_size, "train_frames": len(train[1]), "val_frames": len(val[1]),
              "val_contact_share": float(val[1].mean()), "pad_names": names,
              "variants": {v: fit_variant(v, train, val, hidden, epochs, seed, progress=progress) for v in variants}}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "headroom.json", result, strict=False)
    return result
