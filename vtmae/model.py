"""The visual-tactile fusion MAE with the IPL token.

Token sequence seen by the encoder (all modalities on, "VT")::

    [IPL] + visible image patches (2-D sin-cos pos + image embedding)
          + visible tactile tokens (1-D sin-cos pos + tactile embedding)

Image patches and tactile tokens are masked per sample with separate ratios; the encoder sees only the
visible tokens and the IPL token. The decoder inserts mask tokens back into each modality's full sequence,
adds its own positions and modality embeddings, and predicts per-patch-normalised pixels and the 20
tactile values; ``forward_loss`` scores them (as in MAE: ``forward`` = encoder, decoder, loss). ``encode``
runs the same encoder on every token (no masking) and returns ``h_IPL``, the representation policies use.

Modalities ``V`` (image only) and ``T`` (tactile only) are the paper's ablations; the module then simply
has no parameters for the missing modality. Everything comes from timm's ``PatchEmbed`` and ``Block``.

One file a little over 400 lines on purpose, like MAE's ``models_mae.py``: the config, the model and its
presets read together.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass
from functools import partial

import numpy as np
import torch
import torch.nn.functional as F
from timm.layers import PatchEmbed
from timm.models.vision_transformer import Block
from torch import nn

from vtmae.pos_embed import sincos_1d, sincos_2d

MODALITIES = ("VT", "V", "T")


@dataclass
class MAEConfig:
    image_size: int = 112
    patch_size: int = 16
    in_chans: int = 3
    embed_dim: int = 192
    depth: int = 4
    num_heads: int = 3
    decoder_embed_dim: int = 128
    decoder_depth: int = 2
    decoder_num_heads: int = 4
    mlp_ratio: float = 4.0
    layout: str = "glove20"
    num_tactile: int = 20
    mask_ratio_image: float = 0.75
    mask_ratio_tactile: float = 0.5
    lambda_v: float = 1.0  # weight of the image loss
    lambda_c: float = 10.0  # weight of the tactile (contact) loss
    norm_pix_loss: bool = True
    loss_on: str = "masked"  # "masked": masked tokens only; "all": every token
    tactile_loss: str = "mse"  # "mse" on 0/1 targets, or "bce" (the tactile head then outputs logits)
    modalities: str = "VT"  # "VT" fusion, "V" image only, "T" tactile only

    def __post_init__(self) -> None:
        if self.modalities not in MODALITIES:
            raise ValueError(f"modalities {self.modalities!r}: expected one of {', '.join(MODALITIES)}")
        if self.loss_on not in ("masked", "all"):
            raise ValueError(f"loss_on {self.loss_on!r}: expected 'masked' or 'all'")
        if self.tactile_loss not in ("mse", "bce"):
            raise ValueError(f"tactile_loss {self.tactile_loss!r}: expected 'mse' or 'bce'")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        for name in ("mask_ratio_image", "mask_ratio_tactile"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> MAEConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown MAE config keys: {', '.join(sorted(unknown))}")
        return cls(**d)


PRESETS: dict[str, dict] = {
    # the CPU recipe (docs/results.md): 64 px in 8 px patches, learns masked tactile beyond the per-sensor
    # majority on held-out sessions in ~1500 steps at lr 1e-3 (vtmae.train.PRESET_LR)
    "tiny": dict(image_size=64, patch_size=8, embed_dim=192, depth=4, num_heads=3,
                 decoder_embed_dim=128, decoder_depth=2, decoder_num_heads=4),
    # the paper: ViT-S/16 encoder at 224 px, decoder dim 192 depth 6
    "vits": dict(image_size=224, patch_size=16, embed_dim=384, depth=12, num_heads=6,
                 decoder_embed_dim=192, decoder_depth=6, decoder_num_heads=6),
}


def make_config(preset: str = "tiny", **overrides) -> MAEConfig:
    """A preset with overrides (``None`` values are ignored); ``num_tactile`` follows the layout."""
    if preset not in PRESETS:
        raise KeyError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    d = dict(PRESETS[preset])
    d.update({k: v for k, v in overrides.items() if v is not None})
    if "num_tactile" not in overrides or overrides["num_tactile"] is None:
        from vtdata.layout import load_layout

        d["num_tactile"] = len(load_layout(d.get("layout", "glove20")))
    return MAEConfig(**d)


@dataclass
class MAEOutput:
    loss: torch.Tensor
    loss_image: torch.Tensor | None
    loss_tactile: torch.Tensor | None
    pred_image: torch.Tensor | None  # (B, L, p*p*3), in the (normalised) target space
    pred_tactile: torch.Tensor | None  # (B, T): values (mse) or logits (bce)
    mask_image: torch.Tensor | None  # (B, L) 1 = masked
    mask_tactile: torch.Tensor | None  # (B, T) 1 = masked


def random_masking(batch: int, length: int, ratio: float, device=None, generator: torch.Generator | None = None):
    """Per-sample random masking (MAE's argsort of uniform noise).

    Returns ``ids_keep`` (B, n_keep), ``mask`` (B, L; 1 = masked, 0 = kept) and ``ids_restore`` (B, L),
    with exactly ``round(L * ratio)`` masked tokens in every sample.
    """
    n_keep = length - round(length * ratio)
    noise = torch.rand(batch, length, device=device, generator=generator)
    ids_shuffle = torch.argsort(noise, dim=1)
    ids_restore = torch.argsort(ids_shuffle, dim=1)
    ids_keep = ids_shuffle[:, :n_keep]
    mask = torch.ones(batch, length, device=device)
    mask[:, :n_keep] = 0
    mask = torch.gather(mask, 1, ids_restore)
    return ids_keep, mask, ids_restore


def _gather(x: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
    return torch.gather(x, 1, ids.unsqueeze(-1).expand(-1, -1, x.shape[-1]))


def _unshuffle(x_vis: torch.Tensor, mask_token: torch.Tensor, ids_restore: torch.Tensor) -> torch.Tensor:
    """Visible tokens + mask tokens, back in the original token order."""
    b, length = ids_restore.shape
    fill = mask_token.expand(b, length - x_vis.shape[1], -1).to(x_vis.dtype)
    return _gather(torch.cat([x_vis, fill], dim=1), ids_restore)


class FusionMAE(nn.Module):
    def __init__(self, cfg: MAEConfig):
        super().__init__()
        self.cfg = cfg
        self.use_image, self.use_tactile = "V" in cfg.modalities, "T" in cfg.modalities
        d, dd = cfg.embed_dim, cfg.decoder_embed_dim
        norm = partial(nn.LayerNorm, eps=1e-6)
        grid = cfg.image_size // cfg.patch_size

        # ---- encoder
        self.ipl_token = nn.Parameter(torch.zeros(1, 1, d))
        if self.use_image:
            self.patch_embed = PatchEmbed(cfg.image_size, cfg.patch_size, cfg.in_chans, d)
            self.image_embed = nn.Parameter(torch.zeros(1, 1, d))  # learned modality embedding
            self.register_buffer("pos_image", torch.from_numpy(sincos_2d(d, grid, grid))[None], persistent=False)
        if self.use_tactile:
            t = cfg.num_tactile
            # each tactile scalar gets its own projection to a token: x_i * w_i + b_i
            self.tactile_weight = nn.Parameter(torch.zeros(t, d))
            self.tactile_bias = nn.Parameter(torch.zeros(t, d))
            self.tactile_embed = nn.Parameter(torch.zeros(1, 1, d))
            self.register_buffer("pos_tactile", torch.from_numpy(sincos_1d(d, np.arange(t)))[None],
                                 persistent=False)
        self.blocks = nn.ModuleList([Block(d, cfg.num_heads, cfg.mlp_ratio, qkv_bias=True, norm_layer=norm)
                                     for _ in range(cfg.depth)])
        self.norm = norm(d)

        # ---- decoder
        self.decoder_embed = nn.Linear(d, dd)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, dd))
        if self.use_image:
            self.decoder_image_embed = nn.Parameter(torch.zeros(1, 1, dd))
            self.register_buffer("decoder_pos_image", torch.from_numpy(sincos_2d(dd, grid, grid))[None],
                                 persistent=False)
            self.decoder_pred_image = nn.Linear(dd, cfg.patch_size**2 * cfg.in_chans)
        if self.use_tactile:
            self.decoder_tactile_embed = nn.Parameter(torch.zeros(1, 1, dd))
            self.register_buffer("decoder_pos_tactile",
                                 torch.from_numpy(sincos_1d(dd, np.arange(cfg.num_tactile)))[None],
                                 persistent=False)
            self.decoder_pred_tactile = nn.Linear(dd, 1)
        self.decoder_blocks = nn.ModuleList([
            Block(dd, cfg.decoder_num_heads, cfg.mlp_ratio, qkv_bias=True, norm_layer=norm)
            for _ in range(cfg.decoder_depth)])
        self.decoder_norm = norm(dd)
        self._init_weights()

    def _init_weights(self) -> None:
        for p in (self.ipl_token, self.mask_token):
            nn.init.normal_(p, std=0.02)
        for name in ("image_embed", "tactile_embed", "decoder_image_embed", "decoder_tactile_embed"):
            if hasattr(self, name):
                nn.init.normal_(getattr(self, name), std=0.02)
        if self.use_tactile:
            nn.init.xavier_uniform_(self.tactile_weight)
        self.apply(self._init_module)
        if self.use_image:  # like nn.Linear, on the flattened kernel
            w = self.patch_embed.proj.weight
            nn.init.xavier_uniform_(w.view(w.shape[0], -1))

    @staticmethod
    def _init_module(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)

    def no_weight_decay(self) -> set[str]:
        """Parameters kept out of weight decay besides biases and 1-D ones (timm's convention, read by
        ``timm.optim.param_groups_weight_decay``): the learned tokens and modality embeddings."""
        return {name for name, _ in self.named_parameters() if name.endswith(("_token", "_embed"))}

    # ---- pixels <-> patches
    def patchify(self, imgs: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, L, p*p*C), patches row-major, each patch (p, p, C) flattened."""
        p, c = self.cfg.patch_size, self.cfg.in_chans
        b, _, h, w = imgs.shape
        x = imgs.reshape(b, c, h // p, p, w // p, p)
        return torch.einsum("bchpwq->bhwpqc", x).reshape(b, (h // p) * (w // p), p * p * c)

    def unpatchify(self, x: torch.Tensor) -> torch.Tensor:
        p, c = self.cfg.patch_size, self.cfg.in_chans
        g = self.cfg.image_size // p
        x = x.reshape(x.shape[0], g, g, p, p, c)
        return torch.einsum("bhwpqc->bchpwq", x).reshape(x.shape[0], c, g * p, g * p)

    # ---- tokens
    def image_tokens(self, imgs: torch.Tensor) -> torch.Tensor:
        return self.patch_embed(imgs) + self.pos_image + self.image_embed

    def tactile_tokens(self, tactile: torch.Tensor) -> torch.Tensor:
        x = tactile.unsqueeze(-1) * self.tactile_weight + self.tactile_bias
        return x + self.pos_tactile + self.tactile_embed

    def token_counts(self, masked: bool = True) -> dict[str, int]:
        """Tokens per sample: encoder (IPL + visible, or all when not masked) and decoder."""
        cfg = self.cfg
        n_img = cfg.num_patches if self.use_image else 0
        n_tac = cfg.num_tactile if self.use_tactile else 0
        vis_img = n_img - round(n_img * cfg.mask_ratio_image) if masked else n_img
        vis_tac = n_tac - round(n_tac * cfg.mask_ratio_tactile) if masked else n_tac
        return {"encoder": 1 + vis_img + vis_tac, "decoder": 1 + n_img + n_tac}

    # ---- encoder / decoder
    def forward_encoder(self, imgs, tactile, generator=None, masked: bool = True, drop: tuple[str, ...] = ()):
        """Encoding: (latent (B, 1 + visible, D), masks {modality: (B, L)}, ids_restore {modality: ...}).

        ``masked=False`` keeps every token (no randomness; ``masks`` and ``ids_restore`` are empty).
        ``drop`` leaves a modality's tokens out of the sequence altogether (``("tactile",)``: a VT model
        sees the image alone), for probing what the other modality's tokens carry.
        """
        parts, masks, restore = [], {}, {}
        use_image, use_tactile = self.use_image and "image" not in drop, self.use_tactile and "tactile" not in drop
        if not (use_image or use_tactile):
            raise ValueError(f"a {self.cfg.modalities} model with {', '.join(drop)} dropped has no tokens left")
        b = (imgs if use_image else tactile).shape[0]
        streams = []
        if use_image:
            streams.append(("image", self.image_tokens, imgs, self.cfg.mask_ratio_image))
        if use_tactile:
            streams.append(("tactile", self.tactile_tokens, tactile, self.cfg.mask_ratio_tactile))
        for name, embed, data, ratio in streams:  # image first: the masks consume ``generator`` in this order
            x = embed(data)
            if masked:
                keep, masks[name], restore[name] = random_masking(b, x.shape[1], ratio, x.device, generator)
                x = _gather(x, keep)
            parts.append(x)
        x = torch.cat([self.ipl_token.expand(b, -1, -1), *parts], dim=1)
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x), masks, restore

    def forward_decoder(self, latent, restore):
        x = self.decoder_embed(latent)
        seq, i = [x[:, :1]], 1
        if self.use_image:
            n_vis = restore["image"].shape[1] - round(restore["image"].shape[1] * self.cfg.mask_ratio_image)
            xi = _unshuffle(x[:, i:i + n_vis], self.mask_token, restore["image"])
            seq.append(xi + self.decoder_pos_image + self.decoder_image_embed)
            i += n_vis
        if self.use_tactile:
            xt = _unshuffle(x[:, i:], self.mask_token, restore["tactile"])
            seq.append(xt + self.decoder_pos_tactile + self.decoder_tactile_embed)
        x = torch.cat(seq, dim=1)
        for blk in self.decoder_blocks:
            x = blk(x)
        x = self.decoder_norm(x)
        pred_image = pred_tactile = None
        if self.use_image:
            n = self.cfg.num_patches
            pred_image = self.decoder_pred_image(x[:, 1:1 + n])
        if self.use_tactile:
            pred_tactile = self.decoder_pred_tactile(x[:, -self.cfg.num_tactile:]).squeeze(-1)
        return pred_image, pred_tactile

    # ---- loss
    def image_target(self, imgs: torch.Tensor) -> torch.Tensor:
        target = self.patchify(imgs)
        if self.cfg.norm_pix_loss:
            mean = target.mean(dim=-1, keepdim=True)
            var = target.var(dim=-1, keepdim=True)
            target = (target - mean) / (var + 1e-6) ** 0.5
        return target

    def _reduce(self, per_token: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if self.cfg.loss_on == "all":
            return per_token.mean()
        return (per_token * mask).sum() / mask.sum().clamp_min(1.0)

    def forward_loss(self, images, tactile, pred_image, pred_tactile, masks) -> tuple:
        """(loss, loss_image, loss_tactile) of float32 predictions against the inputs:
        ``lambda_v`` × image MSE (per-patch-normalised target) + ``lambda_c`` × tactile MSE or BCE, each
        over the masked tokens (``loss_on="masked"``) or all of them. A missing modality's loss is ``None``."""
        loss = (pred_image if self.use_image else pred_tactile).new_zeros((), dtype=torch.float32)
        loss_image = loss_tactile = None
        if self.use_image:
            per_patch = ((pred_image - self.image_target(images.float())) ** 2).mean(dim=-1)
            loss_image = self._reduce(per_patch, masks["image"])
            loss = loss + self.cfg.lambda_v * loss_image
        if self.use_tactile:
            target = tactile.float()
            if self.cfg.tactile_loss == "bce":
                per_sensor = F.binary_cross_entropy_with_logits(pred_tactile, target, reduction="none")
            else:
                per_sensor = (pred_tactile - target) ** 2
            loss_tactile = self._reduce(per_sensor, masks["tactile"])
            loss = loss + self.cfg.lambda_c * loss_tactile
        return loss, loss_image, loss_tactile

    def forward(self, images=None, tactile=None, generator: torch.Generator | None = None) -> MAEOutput:
        latent, masks, restore = self.forward_encoder(images, tactile, generator)
        pred_image, pred_tactile = self.forward_decoder(latent, restore)
        pred_image = None if pred_image is None else pred_image.float()
        pred_tactile = None if pred_tactile is None else pred_tactile.float()
        loss, loss_image, loss_tactile = self.forward_loss(images, tactile, pred_image, pred_tactile, masks)
        return MAEOutput(loss, loss_image, loss_tactile, pred_image, pred_tactile,
                         masks.get("image"), masks.get("tactile"))

    def tactile_probability(self, pred_tactile: torch.Tensor) -> torch.Tensor:
        """Predicted contact probability from the tactile head (threshold at 0.5 for a contact)."""
        return torch.sigmoid(pred_tactile) if self.cfg.tactile_loss == "bce" else pred_tactile.clamp(0, 1)

    # ---- representation
    def encode_tokens(self, images=None, tactile=None, drop: tuple[str, ...] = ()) -> torch.Tensor:
        """Encoder output over every token, no masking: (B, 1 + L + T, D); index 0 is the IPL token."""
        return self.forward_encoder(images, tactile, masked=False, drop=drop)[0]

    def encode(self, images=None, tactile=None, drop: tuple[str, ...] = ()) -> torch.Tensor:
        """``h_IPL`` (B, D): the IPL token's encoder output with every token visible (what policies use);
        ``drop``: see :meth:`forward_encoder`."""
        return self.encode_tokens(images, tactile, drop)[:, 0]

    def token_slices(self) -> dict[str, slice]:
        """Where each modality sits in the unmasked encoder sequence (for reading attention maps)."""
        out, i = {"ipl": slice(0, 1)}, 1
        if self.use_image:
            out["image"] = slice(i, i + self.cfg.num_patches)
            i += self.cfg.num_patches
        if self.use_tactile:
            out["tactile"] = slice(i, i + self.cfg.num_tactile)
        return out


@contextlib.contextmanager
def record_attention(model: FusionMAE, blocks: list[int] | None = None, decoder: bool = False):
    """Record attention probabilities of chosen blocks while the context is open.

    Yields a dict ``{block index: (B, heads, N, N)}`` refilled by every forward pass. Fused attention
    (which hides the weights) is switched off only on the chosen blocks and restored on exit; the maps
    are captured by a forward hook on each block's ``attn_drop`` (its input is the softmax output).
    """
    stack = model.decoder_blocks if decoder else model.blocks
    chosen = range(len(stack)) if blocks is None else blocks
    maps: dict[int, torch.Tensor] = {}
    saved, handles = [], []
    try:
        for i in chosen:
            attn = stack[i].attn
            saved.append((attn, attn.fused_attn))
            attn.fused_attn = False
            handles.append(attn.attn_drop.register_forward_hook(
                lambda _m, inputs, _out, i=i: maps.__setitem__(i, inputs[0].detach())))
        yield maps
    finally:
        for h in handles:
            h.remove()
        for attn, fused in saved:
            attn.fused_attn = fused


@torch.no_grad()
def ipl_attention(model: FusionMAE, images=None, tactile=None, blocks: list[int] | None = None) -> torch.Tensor:
    """Per-layer attention of the IPL token over the unmasked sequence: (B, layers, heads, 1 + L + T).

    Columns follow :meth:`FusionMAE.token_slices`.
    """
    with record_attention(model, blocks) as maps:
        model.encode_tokens(images, tactile)
    return torch.stack([maps[i][:, :, 0, :] for i in sorted(maps)], dim=1)
