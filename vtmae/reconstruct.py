"""``vtmae reconstruct``: the classic MAE figure, with the tactile pads.

One row per frame: original | masked | reconstruction | reconstruction + visible | pads observed |
pads masked (grey = masked) | pads predicted (visible pads shown as observed, masked ones predicted and
circled in red). Pads are drawn on the glove's grid (rows distal, middle, proximal, knuckle; columns
little..thumb). A key under the panels says what the marks mean.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import torch

from vtdata.jsonio import write_json
from vtmae.checkpoint import load_model
from vtmae.data import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    frame_images,
    frames_table,
    normalise,
    tactile_tensor,
    to_rgb,
)


def pick_frames(df, n: int, seed: int):
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(df), size=min(n, len(df)), replace=False))
    return df.iloc[idx].reset_index(drop=True)


def grid_names(layout) -> tuple[list[str], list[str]]:
    """Names of the pad grid's rows and columns from the layout's sensor names (``<finger>_<segment>``)."""
    rows, cols = layout.grid_shape
    cells = [(s.name, s.grid) for s in layout.sensors]

    def names(axis: int, i: int, part: int) -> str:
        return "/".join(dict.fromkeys(n.split("_")[part] if "_" in n else n for n, g in cells if g[axis] == i))

    return [names(0, r, -1) for r in range(rows)], [names(1, c, 0) for c in range(cols)]


def legend(fig, cmap, cfg, image: bool, tactile: bool, layout) -> float:
    """The figure's key under the panels: what the grey patches, the pad colours, the grey pad cells and
    the red circles mean, and how the pad grid is laid out. Returns the height it takes, in inches."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles, lines = [], []
    if image:
        handles.append(Patch(facecolor="0.5", edgecolor="0.3", label="masked image patch (hidden from the encoder)"))
        lines.append(f"{cfg.mask_ratio_image:.0%} of the image patches masked; reconstruction: the decoder's "
                     "prediction of every patch; + visible: the predicted patches pasted into the visible ones")
    if tactile:
        handles += [Patch(facecolor=cmap(0.0), edgecolor="0.3", label="pad: no contact (0)"),
                    Patch(facecolor=cmap(1.0), edgecolor="0.3", label="pad: contact (1)"),
                    Patch(facecolor=cmap.get_bad(), edgecolor="0.3", label="grey cell: masked pad (hidden)"),
                    Line2D([], [], marker="o", linestyle="", markerfacecolor="none", markeredgecolor="red",
                           markersize=7, label="red circle: masked pad, colour = predicted contact probability")]
        rows, cols = grid_names(layout)
        lines.append(f"{cfg.mask_ratio_tactile:.0%} of the pads masked; pad grid rows (top to bottom): "
                     f"{', '.join(rows)}; columns (left to right): {', '.join(cols)}")
    width, height = fig.get_figwidth(), fig.get_figheight()
    lines = [w for line in lines for w in textwrap.wrap(line, int(width * 17))]  # ~17 characters an inch at 6.5 pt
    text_h = 0.12 * len(lines)
    fig.text(0.5, 0.04 / height, "\n".join(lines), ha="center", va="bottom", fontsize=6.5, color="0.25")
    ncol = max(1, min(len(handles), 3, int(width // 4)))
    fig.legend(handles=handles, loc="lower center", ncol=ncol, fontsize=7, frameon=False, borderaxespad=0,
               bbox_to_anchor=(0.5, (0.08 + text_h) / height))
    return 0.12 + text_h + 0.2 * -(-len(handles) // ncol) + 0.05


@torch.no_grad()
def reconstruct(checkpoint: str | Path, data: list[str], out: str | Path, n: int = 6, split: str | None = "val",
                seed: int = 0, device: str = "cpu") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import vtdata

    model, cfg = load_model(checkpoint, device)
    ds = vtdata.open(data)
    df = frames_table(ds, split)
    if len(df) == 0 and split:
        df = frames_table(ds, None)
    rows = pick_frames(df, n, seed)
    images = normalise(frame_images(ds, rows, cfg.image_size), device)
    tactile = tactile_tensor(rows, device)
    g = torch.Generator(device=device)
    g.manual_seed(seed)
    res = model(images if model.use_image else None, tactile if model.use_tactile else None, generator=g)
    layout = ds.layout
    ds.close()

    cols = []
    if model.use_image:
        target = model.patchify(images)
        pred = res.pred_image
        if cfg.norm_pix_loss:  # undo the per-patch normalisation with the true patch statistics (for display)
            pred = pred * (target.var(-1, keepdim=True) + 1e-6) ** 0.5 + target.mean(-1, keepdim=True)
        m = res.mask_image.unsqueeze(-1)
        recon = model.unpatchify(pred)
        pasted = model.unpatchify(target * (1 - m) + pred * m)
        grey = torch.tensor([(0.5 - a) / s for a, s in zip(IMAGENET_MEAN, IMAGENET_STD)], device=device)
        masked = model.unpatchify(target * (1 - m) + grey.repeat(cfg.patch_size**2) * m)
        cols += [("original", images), ("masked", masked), ("reconstruction", recon), ("reconstruction + visible", pasted)]
    if model.use_tactile:
        mt = res.mask_tactile.cpu().numpy().astype(bool)
        obs = tactile.cpu().numpy()
        prob = model.tactile_probability(res.pred_tactile).cpu().numpy()
        hidden = np.where(mt, np.nan, obs)
        predicted = np.where(mt, prob, obs)
        cols += [("pads observed", obs), ("pads masked", hidden), ("pads predicted", predicted)]

    fig, axes = plt.subplots(len(rows), len(cols), figsize=(2.2 * len(cols), 2.2 * len(rows)), squeeze=False)
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.6")
    for i in range(len(rows)):
        for j, (title, value) in enumerate(cols):
            ax = axes[i, j]
            if isinstance(value, torch.Tensor):
                ax.imshow(to_rgb(value[i]))
            else:
                ax.imshow(layout.vector_to_grid(value[i], fill=np.nan), cmap=cmap, vmin=0, vmax=1)
                if title == "pads predicted":  # outline the masked pads
                    r, c = np.nonzero(layout.vector_to_grid(mt[i].astype(float)) > 0)
                    ax.scatter(c, r, s=60, facecolors="none", edgecolors="red", linewidths=1)
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(title, fontsize=8)
        axes[i, 0].set_ylabel(f"{rows['session_id'][i][:8]}:{rows['frame_index'][i]}", fontsize=7)
    key = legend(fig, cmap, cfg, model.use_image, model.use_tactile, layout)
    fig.tight_layout(rect=(0, key / fig.get_figheight(), 1, 1))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "reconstruction.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    summary = {"frames": rows[["session_id", "frame_index"]].to_dict("records"), "loss": float(res.loss)}
    if model.use_tactile:
        summary["masked_tactile_acc"] = float(((prob > 0.5) == (obs > 0.5))[mt].mean()) if mt.any() else None
    write_json(out / "reconstruction.json", summary, strict=False, default=int)
    return path
