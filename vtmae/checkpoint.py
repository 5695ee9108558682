"""Checkpoints: safetensors weights + JSON config; training state as plain tensors + JSON structure.

A checkpoint is a directory::

    model.safetensors   the model's state dict (plain ``load_state_dict``; no timm filters)
    config.json         the MAEConfig
    state.safetensors   optimizer tensors and RNG states (only in training checkpoints)
    state.json          optimizer structure (param groups, non-tensor state), scheduler, progress, args

A run directory holds ``checkpoints/step_XXXXXXXX/`` and ``latest.json`` naming the newest complete one.
Each checkpoint is written to a temporary directory and renamed into place, then ``latest.json`` is
replaced atomically: a kill at any moment leaves the previous checkpoint usable. Nothing is unpickled.
"""

from __future__ import annotations

import json
import os
import random
import shutil
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from vtmae.model import FusionMAE, MAEConfig

LATEST = "latest.json"


class CheckpointError(FileNotFoundError):
    pass


def _write_json(path: Path, doc: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True), encoding="utf-8")
    os.replace(tmp, path)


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
    _write_json(tmp / "config.json", config.to_dict())
    if optimizer is not None:
        tensors, structure = flatten_optimizer(optimizer.state_dict())
        tensors.update(rng_tensors())
        save_file(_plain(tensors), str(tmp / "state.safetensors"))
        _write_json(tmp / "state.json", {"optimizer": structure, **(extra_state or {})})
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)
    return path


def mark_latest(run: str | Path, checkpoint: Path) -> None:
    _write_json(Path(run) / LATEST, {"checkpoint": str(Path(checkpoint).relative_to(run))})


def resolve(path: str | Path) -> Path:
    """A checkpoint directory, or a run directory (its latest checkpoint)."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path} does not exist (expected a checkpoint folder with model.safetensors or "
                              f"a run folder with {LATEST})")
    if (path / "model.safetensors").is_file():
        return path
    if (path / LATEST).is_file():
        ckpt = path / json.loads((path / LATEST).read_text(encoding="utf-8"))["checkpoint"]
        if (ckpt / "model.safetensors").is_file():
            return ckpt
        raise CheckpointError(f"{path}/{LATEST} names {ckpt}, which has no model.safetensors")
    raise CheckpointError(f"{path}: neither a checkpoint (model.safetensors) nor a run directory ({LATEST})")


def load_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[FusionMAE, MAEConfig]:
    ckpt = resolve(path)
    cfg = MAEConfig.from_dict(json.loads((ckpt / "config.json").read_text(encoding="utf-8")))
    model = FusionMAE(cfg)
    model.load_state_dict(load_file(str(ckpt / "model.safetensors")))  # plain load: no timm mask_token filter
    return model.to(device).eval(), cfg


def load_file_state(path: str | Path) -> dict[str, torch.Tensor]:
    """The model state dict of a checkpoint (or of a run's latest checkpoint)."""
    return load_file(str(resolve(path) / "model.safetensors"))


def load_training_state(path: str | Path) -> tuple[dict, dict[str, torch.Tensor], dict]:
    """(state.json, the tensors of state.safetensors, the optimizer state dict)."""
    ckpt = resolve(path)
    if not (ckpt / "state.safetensors").is_file():
        raise CheckpointError(f"{ckpt} has no training state (state.safetensors); it cannot be resumed")
    meta = json.loads((ckpt / "state.json").read_text(encoding="utf-8"))
    tensors = load_file(str(ckpt / "state.safetensors"))
    return meta, tensors, unflatten_optimizer(tensors, meta["optimizer"])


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
