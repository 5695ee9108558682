"""Checkpoints: safetensors weights + JSON config; training state as plain tensors + JSON structure.

A checkpoint is a directory::

    model.safetensors   the model's state dict (plain ``load_state_dict``; no timm filters)
    config.json         the MAEConfig
    state.safetensors   optimizer tensors and RNG states (only in training checkpoints)
    state.json          optimizer structure (param groups, non-tensor state), scheduler, progress, args

A run directory holds ``checkpoints/step_XXXXXXXX/`` and ``latest.json`` naming the newest complete one.
Each checkpoint is written to a temporary directory and renamed into place, then ``latest.json`` is
replaced atomically: a kill at any moment leaves the previous checkpoint usable. Nothing is unpickled.

Loading trusts nothing in the folder: ``config.json`` sizes are bounded (``LIMITS``) before any model is
built, the weights' shapes are read from the safetensors header and compared with the model the config
describes (built on the ``meta`` device: nothing allocated) before any tensor is read, non-finite weights
are refused, ``latest.json`` may only name a checkpoint inside its run, and a resumed optimizer's learning
rates must be finite and at most ``MAX_LR``. Each problem is a :class:`CheckpointError` naming the file.

A frozen encoder travels as one handle, :class:`EncoderRef` (:func:`open_encoder`: the checkpoint resolved,
its config read with these bounds and its weights hashed, once): a policy records it, its features load
the model from it (:meth:`EncoderRef.load`), a worker process receives it instead of the model.
"""

from __future__ import annotations

import json
import os
import random
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from vtdata import latest
from vtdata.jsonio import write_json
from vtdata.latest import LATEST
from vtdata.store.files import sha256_file
from vtmae.model import FusionMAE, MAEConfig
from vtmae.weights import check_shapes, load_checked, meta_shapes

LIMITS = {"image_size": 1024, "patch_size": 64, "in_chans": 4, "embed_dim": 4096, "depth": 64, "num_heads": 64,
          "decoder_embed_dim": 4096, "decoder_depth": 64, "decoder_num_heads": 64, "num_tactile": 4096,
          "mlp_ratio": 16}
"""Upper bounds of a checkpoint's config values (ViT-L is 1024 wide, 24 deep): beyond them it is refused."""
MAX_LR = 10.0


class CheckpointError(FileNotFoundError):
    pass


def _read_json(path: Path, what: str = "a JSON object") -> dict:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CheckpointError(f"{path} is missing") from None
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise CheckpointError(f"{path}: expected {what}, found {type(doc).__name__}")
    return doc


def read_config(ckpt: Path) -> MAEConfig:
    """``config.json`` of a checkpoint, its sizes bounded by ``LIMITS``."""
    path = ckpt / "config.json"
    return checked_config(_read_json(path), path)


def checked_config(doc: dict, path: Path) -> MAEConfig:
    """``doc``, the config of the checkpoint file ``path``, as an MAEConfig: its sizes bounded by ``LIMITS``."""
    for key, hi in LIMITS.items():
        v = doc.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= hi):
            raise CheckpointError(f"{path}: {key} = {v!r}, expected a number in (0, {hi}]")
    try:
        return MAEConfig.from_dict(doc)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: {e}") from None


def check_weights(ckpt: Path, cfg: MAEConfig) -> None:
    """The safetensors header's names and shapes against the model ``cfg`` describes, nothing loaded."""
    check_shapes(ckpt / "model.safetensors", meta_shapes(lambda: FusionMAE(cfg)), CheckpointError,
                 "the model in config.json")


def load_weights(ckpt: Path, cfg: MAEConfig) -> dict[str, torch.Tensor]:
    """The checked weights of a checkpoint: shapes as the config says, every value finite."""
    return load_checked(ckpt / "model.safetensors", meta_shapes(lambda: FusionMAE(cfg)), CheckpointError,
                        "the model in config.json")


def _plain(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu").contiguous().clone() for k, v in sd.items()}


# ---- optimizer state <-> (tensors, JSON)
def flatten_optimizer(sd: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors, state = {}, {}
    for pid, entry in sd["state"].items():
        state[str(pid)] = {}
        for k, v in entry.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optimizer.{pid}.{k}"] = v
                state[str(pid)][k] = {"tensor": f"optimizer.{pid}.{k}"}
            else:
                state[str(pid)][k] = {"value": v}
    return tensors, {"state": state, "param_groups": sd["param_groups"]}


def unflatten_optimizer(tensors: dict[str, torch.Tensor], structure: dict) -> dict:
    state = {}
    for pid, entry in structure["state"].items():
        state[int(pid)] = {k: tensors[v["tensor"]] if "tensor" in v else v["value"] for k, v in entry.items()}
    groups = []
    for g in structure["param_groups"]:
        g = dict(g)
        if isinstance(g.get("betas"), list):
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    return {"state": state, "param_groups": groups}


# ---- RNG state <-> tensors
def rng_tensors() -> dict[str, torch.Tensor]:
    out = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            out[f"rng.cuda.{i}"] = s
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    out["rng.numpy.keys"] = torch.from_numpy(np.asarray(keys, np.int64))
    out["rng.numpy.meta"] = torch.tensor([pos, has_gauss], dtype=torch.int64)
    out["rng.numpy.gauss"] = torch.tensor([gauss], dtype=torch.float64)
    version, internal, gauss_next = random.getstate()
    out["rng.python"] = torch.tensor(internal, dtype=torch.int64)
    out["rng.python.gauss"] = torch.tensor([float("nan") if gauss_next is None else gauss_next], dtype=torch.float64)
    return out


def set_rng(t: dict[str, torch.Tensor]) -> None:
    torch.set_rng_state(t["rng.torch"])
    cuda = sorted(k for k in t if k.startswith("rng.cuda."))
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([t[k] for k in cuda])
    pos, has_gauss = (int(x) for x in t["rng.numpy.meta"])
    np.random.set_state(("MT19937", t["rng.numpy.keys"].numpy().astype(np.uint32), pos, has_gauss,
                         float(t["rng.numpy.gauss"][0])))
    g = float(t["rng.python.gauss"][0])
    random.setstate((3, tuple(int(x) for x in t["rng.python"]), None if np.isnan(g) else g))


# ---- save / load
def save_checkpoint(path: str | Path, model: torch.nn.Module, config: MAEConfig, optimizer=None,
                    extra_state: dict | None = None) -> Path:
    """Write a checkpoint directory atomically (temporary name, then rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file(_plain(model.state_dict()), str(tmp / "model.safetensors"))
    write_json(tmp / "config.json", config.to_dict(), sort_keys=True, strict=False)  # in the temporary folder
    if optimizer is not None:
        tensors, structure = flatten_optimizer(optimizer.state_dict())
        tensors.update(rng_tensors())
        save_file(_plain(tensors), str(tmp / "state.safetensors"))
        write_json(tmp / "state.json", {"optimizer": structure, **(extra_state or {})}, sort_keys=True, strict=False)
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)
    return path


def mark_latest(run: str | Path, checkpoint: Path) -> None:
    latest.mark_latest(run, checkpoint, "checkpoint")


def resolve(path: str | Path) -> Path:
    """A checkpoint directory, or a run directory (its latest checkpoint)."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path} does not exist (expected a checkpoint folder with model.safetensors or "
                              f"a run folder with {LATEST})")
    if (path / "model.safetensors").is_file():
        return path
    ckpt = latest.read_latest(path, "checkpoint", "model.safetensors", CheckpointError)
    if ckpt is not None:
        return ckpt
    raise CheckpointError(f"{path}: neither a checkpoint (model.safetensors) nor a run directory ({LATEST})")


def load_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[FusionMAE, MAEConfig]:
    ckpt = resolve(path)
    cfg = read_config(ckpt)
    return _model(ckpt, cfg, device), cfg


def _model(ckpt: Path, cfg: MAEConfig, device: str | torch.device) -> FusionMAE:
    sd = load_weights(ckpt, cfg)
    model = FusionMAE(cfg)
    model.load_state_dict(sd)  # plain load: no timm mask_token filter
    return model.to(device).eval()


@dataclass(frozen=True)
class EncoderRef:
    """A frozen encoder: its checkpoint folder (resolved), the sha256 of its ``model.safetensors``, its
    modalities, width and ``config.json``. A small picklable value (a policy's ``obs.encoder``, see
    :meth:`as_dict`); :meth:`load` makes the model of it."""

    path: str
    sha256: str
    modalities: str
    embed_dim: int
    config: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> EncoderRef:
        """The handle a policy recorded (:meth:`as_dict`); not checked against the files: see :meth:`verify`."""
        return cls(**doc)

    def as_dict(self) -> dict[str, Any]:
        return {"path": self.path, "sha256": self.sha256, "modalities": self.modalities, "embed_dim": self.embed_dim,
                "config": self.config}

    def verify(self) -> None:
        """Refuse a checkpoint whose weights are gone or are not the ones this handle names (a handle read
        from a file: the weights may have changed since it was written)."""
        weights = Path(self.path) / "model.safetensors"
        if not weights.is_file():
            raise FileNotFoundError(f"encoder {weights.parent}: no model.safetensors (moved or deleted?)")
        actual = sha256_file(weights)
        if actual != self.sha256:
            raise ValueError(f"encoder {weights}: sha256 {actual[:12]}… differs from the "
                             f"{self.sha256[:12]}… this policy was trained with")

    def load(self, device: str | torch.device = "cpu", verify: bool = False) -> tuple[FusionMAE, MAEConfig]:
        """The encoder's model (in eval mode, on ``device``) and config: its weights checked as in
        :func:`load_model`, the config this handle holds (bounded as ``config.json`` is; a handle without
        one reads the checkpoint's). ``verify``: first :meth:`verify` (the weights are hashed again)."""
        if verify:
            self.verify()
        ckpt = Path(self.path)
        cfg = checked_config(self.config, ckpt / "config.json") if self.config else read_config(ckpt)
        return _model(ckpt, cfg, device), cfg


def open_encoder(path: str | Path) -> EncoderRef:
    """The handle of a vtmae checkpoint, or of a run directory's latest one (``latest.json``): resolved,
    its ``config.json`` read with the bounds of :func:`read_config`, its weights hashed."""
    ckpt = resolve(path).resolve()
    doc = _read_json(ckpt / "config.json")
    cfg = checked_config(doc, ckpt / "config.json")
    return EncoderRef(str(ckpt), sha256_file(ckpt / "model.safetensors"), cfg.modalities, int(cfg.embed_dim), doc)


def load_file_state(path: str | Path) -> dict[str, torch.Tensor]:
    """The model state dict of a checkpoint (or of a run's latest checkpoint), checked as in :func:`load_model`."""
    ckpt = resolve(path)
    return load_weights(ckpt, read_config(ckpt))


def load_training_state(path: str | Path) -> tuple[dict, dict[str, torch.Tensor], dict]:
    """(state.json, the tensors of state.safetensors, the optimizer state dict)."""
    ckpt = resolve(path)
    if not (ckpt / "state.safetensors").is_file():
        raise CheckpointError(f"{ckpt} has no training state (state.safetensors); it cannot be resumed")
    meta = _read_json(ckpt / "state.json")
    try:
        groups = meta["optimizer"]["param_groups"]
        lrs = [float(g["lr"]) for g in groups] + [float(g.get("initial_lr", 0.0)) for g in groups]
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(f"{ckpt / 'state.json'}: optimizer.param_groups with an lr each expected") from None
    if any(not np.isfinite(lr) or not 0.0 <= lr <= MAX_LR for lr in lrs):
        raise CheckpointError(f"{ckpt / 'state.json'}: saved learning rate {max(lrs, key=abs)!r} is not in "
                              f"[0, {MAX_LR}]; refusing to resume")
    try:
        tensors = load_file(str(ckpt / "state.safetensors"))
        return meta, tensors, unflatten_optimizer(tensors, meta["optimizer"])
    except Exception as e:  # noqa: BLE001 (a damaged file or structure: one line, not a traceback)
        raise CheckpointError(f"{ckpt}: training state does not load ({type(e).__name__}: {e})") from None


def prune(run: str | Path, keep: int) -> None:
    """Keep the newest ``keep`` checkpoints of a run (never the one latest.json names)."""
    if keep <= 0:
        return
    ckpts = sorted(p for p in (Path(run) / "checkpoints").glob("step_*") if not p.name.endswith(".tmp"))
    try:
        latest = resolve(run)
    except CheckpointError:
        latest = None
    for p in ckpts[:-keep]:
        if p != latest:
            shutil.rmtree(p, ignore_errors=True)
