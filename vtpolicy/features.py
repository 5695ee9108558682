"""Observation features: the vector ``s`` a policy sees, built from a batch of environment observations.

``state``: proprioception (48) + the privileged object state (14), the paper's state-expert baseline.
``vt`` / ``v`` / ``t``: ``[h_IPL; proprioception]`` with ``h_IPL`` from a frozen ``vtmae`` encoder (fusion,
image-only or tactile-only). The images and tactile of every environment in the batch go through the
encoder in one forward pass (``torch.inference_mode``), never one environment at a time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vtdata.store.files import sha256_file as sha256_of

OBS_TYPES = ("state", "vt", "v", "t")
PROPRIO_DIM, STATE_DIM = 48, 14
_MODALITIES = {"vt": "VT", "v": "V", "t": "T"}


@dataclass
class EncoderRef:
    """A frozen vtmae checkpoint: where it is and what it must be (checked at load)."""

    path: str
    sha256: str
    modalities: str
    embed_dim: int
    config: dict = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def encoder_ref(checkpoint: str | Path) -> EncoderRef:
    """Describe a vtmae checkpoint (or run directory: its latest checkpoint)."""
    import json

    from vtmae.checkpoint import resolve

    ckpt = resolve(checkpoint).resolve()
    cfg = json.loads((ckpt / "config.json").read_text(encoding="utf-8"))
    return EncoderRef(str(ckpt), sha256_of(ckpt / "model.safetensors"), cfg.get("modalities", "VT"),
                      int(cfg["embed_dim"]), cfg)


class Features:
    """Callable: a dict of batched observations -> float32 features ``(B, dim)``."""

    def __init__(self, obs_type: str, encoder: EncoderRef | dict | None = None, device: str = "cpu"):
        if obs_type not in OBS_TYPES:
            raise ValueError(f"observation type {obs_type!r}: expected one of {', '.join(OBS_TYPES)}")
        self.obs_type = obs_type
        self.model = None
        self.image_size = 0
        self.device = device
        if obs_type == "state":
            if encoder is not None:
                raise ValueError("a state policy takes no encoder")
            self.encoder = None
            self.dim = PROPRIO_DIM + STATE_DIM
            self.blocks = ["proprio", "state"]
            return
        if encoder is None:
            raise ValueError(f"observation type {obs_type!r} needs --encoder (a vtmae run or checkpoint)")
        ref = encoder if isinstance(encoder, EncoderRef) else EncoderRef(**encoder)
        want = _MODALITIES[obs_type]
        if ref.modalities != want:
            raise ValueError(f"observation type {obs_type!r} needs a {want} encoder; {ref.path} is {ref.modalities}")
        ckpt = Path(ref.path)
        if not (ckpt / "model.safetensors").is_file():
            raise FileNotFoundError(f"encoder {ckpt}: no model.safetensors (moved or deleted?)")
        actual = sha256_of(ckpt / "model.safetensors")
        if actual != ref.sha256:
            raise ValueError(f"encoder {ckpt}/model.safetensors: sha256 {actual[:12]}… differs from the "
                             f"{ref.sha256[:12]}… this policy was trained with")
        from vtmae.checkpoint import load_model

        self.encoder = ref
        self.model, cfg = load_model(ckpt, device)
        self.model.requires_grad_(False)
        self.image_size = cfg.image_size if self.model.use_image else 0
        self.dim = ref.embed_dim + PROPRIO_DIM
        self.blocks = ["h_ipl", "proprio"]

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        proprio = np.asarray(obs["proprio"], np.float32)
        if self.model is None:
            return np.concatenate([proprio, np.asarray(obs["state"], np.float32)], axis=1)
        return np.concatenate([self.h_ipl(obs), proprio], axis=1)

    def h_ipl(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """``h_IPL`` (B, D) of a batch: one batched encoder forward."""
        import torch

        from vtmae.data import normalise

        with torch.inference_mode():
            images = tactile = None
            if self.model.use_image:
                img = np.asarray(obs["image"])
                if img.shape[1] != self.image_size or img.shape[2] != self.image_size:
                    raise ValueError(f"observation images are {img.shape[1]}x{img.shape[2]} px; the encoder "
                                     f"takes {self.image_size} px (make the env with image_size={self.image_size})")
                images = normalise(np.ascontiguousarray(img.transpose(0, 3, 1, 2)), self.device)
            if self.model.use_tactile:
                tactile = torch.as_tensor(np.asarray(obs["tactile"], np.float32), device=self.device)
            return self.model.encode(images, tactile).float().cpu().numpy()
