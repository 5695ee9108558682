"""Where the IPL token looks, as arrays: attention maps over the image patches and the 20 tactile tokens.

The paper's central analysis (its Fig. 6B): with touch, the IPL token's attention concentrates on the
hand and the object and shifts when contact begins; with vision alone it does not. Everything here runs
the encoder with nothing masked (the whole image and every tactile token visible) and reads the IPL row
of the attention matrices (:func:`vtmae.model.record_attention`).

* :func:`ipl_attention_maps` -> :class:`AttentionMaps`: per frame, the IPL attention over the patch grid
  renormalised over the image tokens (sums to 1), the share of the row that goes to tactile tokens, and
  the attention on each tactile token. Heads averaged (``heads="mean"``) or each; the last block, a
  chosen one or every block (``layer="last" | int | "all"``); or attention rollout (Abnar & Zuidema 2020:
  average the heads, add the identity for the residual, renormalise rows, multiply through the blocks).
* :func:`store_attention` does the same for frames of a store (random access, like ``vtmae encode``).
* :func:`summarise`: the tactile share and the hand/object attention lift, per session and overall.

Pictures and files (overlays, grids, MP4, ``attention.npz``) and ``vtmae attention`` are :mod:`vtmae.attention`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from vtmae.data import frames_table, normalise
from vtmae.model import FusionMAE, record_attention

LAYERS = ("last", "all")
HEADS = ("mean", "each")


@dataclass
class AttentionMaps:
    """IPL attention of N frames. Axes of ``image``: ``dims`` = (frame, [layer], [head], y, x).

    ``image``: renormalised over image tokens (each map sums to 1 over the patch grid).
    ``tactile``: (frame, [layer], [head], T) the raw attention on each tactile token (its sum over T is
    ``tactile_share``); ``None`` for an image-only model. ``image_share`` + ``tactile_share`` + the IPL
    token's attention on itself = 1. Metadata (session ids, frame indices, timestamps, contacts, the
    frames and masks themselves) is filled by :func:`store_attention` and optional otherwise.
    """

    image: np.ndarray
    image_share: np.ndarray
    tactile_share: np.ndarray
    tactile: np.ndarray | None
    dims: tuple[str, ...]
    layers: list[int]  # block indices along the layer axis (or the one block the maps come from)
    heads: str = "mean"
    rollout: bool = False
    session_id: np.ndarray | None = None
    frame_index: np.ndarray | None = None
    position: np.ndarray | None = None  # position of each frame in its session (Dataset.image's index)
    timestamps_ns: np.ndarray | None = None
    contact: np.ndarray | None = None  # (N, T) uint8 binary tactile observed
    frames: np.ndarray | None = None  # (N, H, W, 3) uint8 RGB at store resolution
    masks: np.ndarray | None = None  # (N, H, W) uint8 labels (255 where a frame has no mask)
    has_mask: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return self.image.shape[0]

    @property
    def grid(self) -> tuple[int, int]:
        return self.image.shape[-2], self.image.shape[-1]

    def select(self, index) -> AttentionMaps:
        """The frames at ``index`` (a boolean mask, indices or a slice)."""
        pick = {}
        for name in ("image", "image_share", "tactile_share", "tactile", "session_id", "frame_index", "position",
                     "timestamps_ns", "contact", "frames", "masks", "has_mask"):
            v = getattr(self, name)
            pick[name] = None if v is None else v[index]
        return replace(self, **pick)

    def sessions(self) -> list[str]:
        """Session ids in order of first appearance."""
        if self.session_id is None:
            return []
        return list(dict.fromkeys(self.session_id.tolist()))

    def display_maps(self) -> np.ndarray:
        """(N, k, gh, gw): the maps to draw side by side (every layer, or every head; k = 1 otherwise)."""
        x = self.image
        return x.reshape(x.shape[0], -1, *self.grid)

    def display_tactile(self) -> np.ndarray | None:
        """(N, T): per-pad attention to draw (the last layer's; heads averaged)."""
        if self.tactile is None:
            return None
        t = self.tactile
        if "layer" in self.dims:
            t = t[:, -1]
        if "head" in self.dims:
            t = t.mean(axis=1)
        return t


def _as_input(model: FusionMAE, images, device) -> torch.Tensor:
    """Model input from normalised float tensors (as-is) or uint8 frames (N, H, W, 3) / (N, 3, H, W)."""
    if isinstance(images, torch.Tensor) and images.is_floating_point():
        return images.to(device)
    x = np.asarray(images.cpu() if isinstance(images, torch.Tensor) else images)
    if x.ndim == 3:
        x = x[None]
    if x.shape[-1] == 3 and x.shape[1] != 3:
        x = x.transpose(0, 3, 1, 2)
    s = model.cfg.image_size
    if x.shape[-2:] != (s, s):
        x = np.stack([cv2.resize(im.transpose(1, 2, 0), (s, s), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
                      for im in x])
    return normalise(np.ascontiguousarray(x, np.uint8), device)


def attention_rollout(attn: list[torch.Tensor]) -> list[torch.Tensor]:
    """Attention rollout (Abnar & Zuidema 2020) through blocks in order: per block the head-averaged
    matrix A, Â = (A + I) with rows renormalised, R_l = Â_l · R_(l-1). Returns R after every block
    ((B, N, N) each; rows sum to 1)."""
    out, r = [], None
    for a in attn:
        a = a.float().mean(dim=1)
        eye = torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
        a = a + eye
        a = a / a.sum(dim=-1, keepdim=True)
        r = a if r is None else a @ r
        out.append(r)
    return out


def _blocks_for(layer, depth: int, use_rollout: bool) -> tuple[list[int], list[int]]:
    """(blocks to record, blocks whose maps are returned)."""
    if layer == "last":
        chosen = [depth - 1]
    elif layer == "all":
        chosen = list(range(depth))
    else:
        i = int(layer)
        if not -depth <= i < depth:
            raise ValueError(f"layer {layer}: the encoder has {depth} blocks")
        chosen = [i % depth]
    record = list(range(max(chosen) + 1)) if use_rollout else chosen
    return record, chosen


def _f32(v: np.ndarray | None) -> np.ndarray | None:
    return None if v is None else v.astype(np.float32)


@torch.no_grad()
def ipl_attention_maps(model: FusionMAE, images, tactile=None, layer: str | int = "last", heads: str = "mean",
                       rollout: bool = False, batch_size: int = 64, device=None) -> AttentionMaps:
    """The IPL token's attention over the image patches and tactile tokens of every frame.

    ``images``: normalised model input (B, 3, S, S) float, or uint8 RGB frames (N, H, W, 3) (resized and
    normalised like training). ``tactile``: (N, T) binary contacts (required when the model uses touch).
    ``layer``: "last", a block index, or "all" (a layer axis). ``heads``: "mean" or "each" (a head axis;
    not with rollout, which averages heads by definition). ``rollout``: attention rollout up to the
    chosen block(s) instead of the block's own attention.
    """
    if layer not in LAYERS and not isinstance(layer, (int, np.integer)):
        raise ValueError(f"layer {layer!r}: expected 'last', 'all' or a block index")
    if heads not in HEADS:
        raise ValueError(f"heads {heads!r}: expected 'mean' or 'each'")
    if rollout and heads == "each":
        raise ValueError("rollout averages the heads (Abnar & Zuidema); use heads='mean' with rollout")
    if not model.use_image:
        raise ValueError("the model has no image tokens (modalities 'T'): there is no image attention map")
    device = device or next(model.parameters()).device
    was_training = model.training
    model.eval()
    if not isinstance(images, torch.Tensor):
        images = np.asarray(images)
        images = images[None] if images.ndim == 3 else images
    n = images.shape[0]
    t = None
    if model.use_tactile:
        if tactile is None:
            raise ValueError("the model uses touch: pass the frames' tactile vectors")
        t = torch.as_tensor(np.asarray(tactile.cpu() if isinstance(tactile, torch.Tensor) else tactile),
                            dtype=torch.float32).reshape(n, -1)
    sl = model.token_slices()
    depth = len(model.blocks)
    record, chosen = _blocks_for(layer, depth, rollout)
    rows = []  # per batch: (B, layers, heads or 1, N_tokens)
    try:
        with record_attention(model, record) as maps:
            for start in range(0, n, batch_size):  # frames converted batch by batch: bounded memory
                x = _as_input(model, images[start:start + batch_size], device)
                model.encode_tokens(x, None if t is None else t[start:start + batch_size].to(device))
                if rollout:
                    r = attention_rollout([maps[i] for i in record])
                    rows.append(torch.stack([r[i][:, 0] for i in chosen], dim=1)[:, :, None].float().cpu())
                else:
                    a = torch.stack([maps[i][:, :, 0] for i in chosen], dim=1).float()
                    if heads == "mean":
                        a = a.mean(dim=2, keepdim=True)
                    rows.append(a.cpu())
    finally:
        model.train(was_training)
    row = torch.cat(rows).numpy().astype(np.float64)  # (N, layers, heads, tokens)
    img = row[..., sl["image"]]
    image_share = img.sum(-1)
    g = model.cfg.image_size // model.cfg.patch_size
    image = (img / np.maximum(image_share[..., None], 1e-30)).reshape(*img.shape[:-1], g, g)
    tac = row[..., sl["tactile"]] if "tactile" in sl else None
    tactile_share = tac.sum(-1) if tac is not None else np.zeros_like(image_share)
    dims = ["frame", "layer", "head"]
    if layer != "all":
        image, image_share, tactile_share = image[:, 0], image_share[:, 0], tactile_share[:, 0]
        tac = None if tac is None else tac[:, 0]
        dims.remove("layer")
    if heads == "mean":
        ax = 2 if "layer" in dims else 1
        image, image_share, tactile_share = (np.take(v, 0, axis=ax) for v in (image, image_share, tactile_share))
        tac = None if tac is None else np.take(tac, 0, axis=ax)
        dims.remove("head")
    meta = {"layer": layer if isinstance(layer, str) else int(layer), "heads": heads, "rollout": bool(rollout),
            "modalities": model.cfg.modalities, "image_size": model.cfg.image_size, "patch_size": model.cfg.patch_size}
    return AttentionMaps(_f32(image), _f32(image_share), _f32(tactile_share), _f32(tac), (*dims, "y", "x"), chosen,
                         heads, bool(rollout), meta=meta)


def store_attention(model: FusionMAE, data, sessions: list[str] | None = None, split: str | None = None,
                    stride: int = 1, layer: str | int = "last", heads: str = "mean", rollout: bool = False,
                    batch_size: int = 64, with_frames: bool = True, with_masks: bool = True,
                    max_frames: int | None = None) -> AttentionMaps:
    """:func:`ipl_attention_maps` of a store's frames (``sessions``, or a ``split``, or all; every
    ``stride``-th frame), with session ids, frame indices, timestamps, contacts and, on request, the
    frames (store resolution) and hand/object masks. ``data`` is a store path (or list), or a Dataset."""
    import vtdata

    ds = vtdata.open(data) if isinstance(data, (str, Path, list, tuple)) else data
    try:
        df = frames_table(ds, None if sessions else split)
        if sessions:
            unknown = set(sessions) - set(ds.sessions.index)
            if unknown:
                raise KeyError(f"unknown session(s) {', '.join(sorted(unknown))}")
            df = df[df.session_id.isin(sessions)].reset_index(drop=True)
        if stride > 1:
            df = df[df.position % stride == 0].reset_index(drop=True)
        if max_frames is not None:
            df = df.iloc[:max_frames].reset_index(drop=True)
        if not len(df):
            raise ValueError(f"no frames selected (sessions={sessions}, split={split!r})")
        frames = np.stack([ds.image(s, int(p)) for s, p in zip(df.session_id, df.position)])  # RGB, store size
        tactile = np.stack(df["tactile"].to_numpy()).astype(np.uint8)
        maps = ipl_attention_maps(model, frames, tactile if model.use_tactile else None, layer=layer, heads=heads,
                                  rollout=rollout, batch_size=batch_size)
        maps.session_id = df.session_id.to_numpy().astype(str)
        maps.frame_index = df.frame_index.to_numpy().astype(np.int64)
        maps.position = df.position.to_numpy().astype(np.int64)
        maps.timestamps_ns = df.timestamp_ns.to_numpy().astype(np.int64)
        maps.contact = tactile
        if with_frames:
            maps.frames = np.ascontiguousarray(frames)
        if with_masks:
            from vtmae.analysis import read_masks

            maps.masks, maps.has_mask = read_masks(ds, df.session_id, df.position)
    finally:
        if ds is not data:
            ds.close()
    return maps


def summarise(maps: AttentionMaps) -> dict:
    """Per session and overall: tactile share and (where masks exist) hand/object lift, contact vs not."""
    from vtmae.analysis import frame_lifts, lift_report

    def reduce(x):  # per frame: average the head/layer axes
        return x.reshape(len(x), -1).mean(axis=1) if x.ndim > 1 else x

    share = reduce(maps.tactile_share)
    lifts = np.full(len(maps), np.nan)
    if maps.masks is not None:
        lifts = reduce(frame_lifts(maps, maps.masks, maps.has_mask))
    contact = maps.contact if maps.contact is not None else np.zeros((len(maps), 1))
    report = {"all": lift_report(lifts, contact, share), "sessions": {}}
    for sid in maps.sessions():
        sel = maps.session_id == sid
        report["sessions"][sid] = lift_report(lifts[sel], contact[sel], share[sel])
    return report
