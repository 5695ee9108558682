"""Observation features: the vector ``s`` a policy sees, built from a batch of environment observations.

``state``: proprioception (48) + the privileged object state (14), the paper's state-expert baseline.
``vt`` / ``v`` / ``t``: ``[h_IPL; proprioception]`` with ``h_IPL`` from a frozen ``vtmae`` encoder (fusion,
image-only or tactile-only). The images and tactile of every environment in the batch go through the
encoder in one forward pass (``torch.inference_mode``), never one environment at a time.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from vtmae.checkpoint import EncoderRef  # at run time only where an encoder is used (vtmae imports timm)

OBS_TYPES = ("state", "vt", "v", "t")
PROPRIO_DIM, STATE_DIM = 48, 14
_MODALITIES = {"vt": "VT", "v": "V", "t": "T"}


class Features:
    """Callable: a dict of batched observations -> float32 features ``(B, dim)``.

    ``encoder``: the handle of the encoder (:func:`vtmae.checkpoint.open_encoder`), or the one a policy
    recorded (its ``obs.encoder``, a dict: the weights are verified against its sha256 before use). Pickled
    (to a worker process), the features carry the handle, not the model: the worker loads it again
    without hashing the weights."""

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
        from vtmae.checkpoint import EncoderRef

        ref = encoder if isinstance(encoder, EncoderRef) else EncoderRef.from_dict(encoder)
        want = _MODALITIES[obs_type]
        if ref.modalities != want:
            raise ValueError(f"observation type {obs_type!r} needs a {want} encoder; {ref.path} is {ref.modalities}")
        self.encoder = ref
        self._load(verify=not isinstance(encoder, EncoderRef))
        self.dim = ref.embed_dim + PROPRIO_DIM
        self.blocks = ["h_ipl", "proprio"]

    def _load(self, verify: bool) -> None:
        self.model, cfg = self.encoder.load(self.device, verify=verify)
        self.model.requires_grad_(False)
        self.image_size = cfg.image_size if self.model.use_image else 0

    def __getstate__(self) -> dict:
        return {**self.__dict__, "model": None}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if self.encoder is not None:
            self._load(verify=False)

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        proprio = np.asarray(obs["proprio"], np.float32)
        if self.model is None:
            return np.concatenate([proprio, np.asarray(obs["state"], np.float32)], axis=1)
        return np.concatenate([self.h_ipl(obs), proprio], axis=1)

    def h_ipl(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """``h_IPL`` (B, D) of a batch: one batched encoder forward (:func:`vtmae.encode.encode_batch`)."""
        from vtmae.encode import encode_batch

        images = tactile = None
        if self.model.use_image:
            img = np.asarray(obs["image"])
            if img.shape[1] != self.image_size or img.shape[2] != self.image_size:
                raise ValueError(f"observation images are {img.shape[1]}x{img.shape[2]} px; the encoder "
                                 f"takes {self.image_size} px (make the env with image_size={self.image_size})")
            images = np.ascontiguousarray(img.transpose(0, 3, 1, 2))
        if self.model.use_tactile:
            tactile = obs["tactile"]
        return encode_batch(self.model, images, tactile, self.device)
