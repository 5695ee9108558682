"""The policy-run format (``schemas/policy_run.schema.json``) and ``vtpolicy.load``.

Every policy -- a PPO expert, the unified student, a user's own -- is a directory of ``policy.json``
(validated against the schema), ``policy.safetensors`` (MLP weights and observation normalisation) and
``provenance.json``. Loading never unpickles: stable-baselines3's zip files (cloudpickle) only serve to
resume one's own training run and are never read here. ``load(RUN).act(observation)`` is what ``vtpolicy
eval``, ``vtpolicy distill`` and users' scripts call.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import save_file

from vtdata import latest
from vtdata.contract import validator
from vtdata.jsonio import write_json
from vtdata.latest import LATEST
from vtdata.tasks import task_names
from vtmae.weights import load_checked, meta_shapes
from vtpolicy.features import Features
from vtpolicy.nets import MLP

POLICY_JSON, WEIGHTS, PROVENANCE = "policy.json", "policy.safetensors", "provenance.json"
_PACKAGES = ("vtdex", "torch", "numpy", "mujoco", "gymnasium", "stable_baselines3", "timm", "safetensors")


class PolicyError(ValueError):
    pass


def _validator():
    return validator("policy_run.schema.json")


def validate_config(config: dict, where: str = "policy.json") -> None:
    errors = sorted(_validator().iter_errors(config), key=lambda e: list(e.path))
    if errors:
        e = errors[0]
        field = "/".join(str(p) for p in e.path) or "(top level)"
        raise PolicyError(f"{where}: field {field}: {e.message}")


def provenance(command: list[str] | None = None, stores: list[dict] | None = None) -> dict[str, Any]:
    """Where a policy came from: project commit, package versions, the command, the stores' checksums."""
    root = Path(__file__).resolve().parent.parent
    commit = dirty = None
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10).stdout.strip() or None
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                    capture_output=True, text=True, timeout=10).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    versions = {}
    for p in _PACKAGES:
        try:
            versions[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            versions[p] = None
    return {"commit": commit, "dirty": dirty, "packages": versions, "python": platform.python_version(),
            "command": list(command if command is not None else sys.argv), "stores": stores or [],
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def save_policy(path: str | Path, config: dict, net: MLP, obs_mean: np.ndarray, obs_var: np.ndarray,
                prov: dict) -> Path:
    """Write a policy directory atomically (a temporary directory renamed into place)."""
    validate_config(config)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    tensors = {k: v.detach().cpu().float().contiguous().clone() for k, v in net.state_dict().items()}
    tensors["obs_norm.mean"] = torch.as_tensor(np.asarray(obs_mean, np.float32))
    tensors["obs_norm.var"] = torch.as_tensor(np.asarray(obs_var, np.float32))
    save_file(tensors, str(tmp / WEIGHTS))
    write_json(tmp / POLICY_JSON, config, sort_keys=True, strict=False)  # in the temporary folder
    write_json(tmp / PROVENANCE, prov, sort_keys=True, strict=False)
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)
    return path


def resolve(path: str | Path) -> Path:
    """A policy directory, or a run directory (the policy its ``latest.json`` names)."""
    path = Path(path)
    if (path / POLICY_JSON).is_file():
        return path
    target = latest.read_latest(path, "policy", POLICY_JSON, PolicyError)
    if target is not None:
        return target
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such policy run")
    raise PolicyError(f"{path}: neither a policy directory ({POLICY_JSON}) nor a run with {LATEST}")


def mark_latest(run: str | Path, policy_dir: Path) -> None:
    latest.mark_latest(run, policy_dir, "policy")


class Policy:
    """A loaded policy: ``act(observation) -> action`` on one observation or a batch (dict of arrays)."""

    def __init__(self, config: dict, net: MLP, obs_mean: np.ndarray, obs_var: np.ndarray,
                 features: Features, path: Path | None = None, name: str | None = None):
        self.config, self.net, self.features, self.path = config, net.eval(), features, path
        self.name = name or (path.name if path else "policy")
        norm = config["normalization"]
        self._norm = norm["obs"]
        self._mean = obs_mean.astype(np.float32)
        self._std = np.sqrt(obs_var.astype(np.float64) + norm["epsilon"]).astype(np.float32)
        self._clip = float(norm["clip"])
        self._one_hot = config["task_input"] == "one_hot"
        self._low, self._high = config["action"]["low"], config["action"]["high"]

    @property
    def obs_type(self) -> str:
        return self.config["obs"]["type"]

    @property
    def image_size(self) -> int:
        """The camera side the policy needs (0: it needs no camera)."""
        return int(self.config["obs"]["image_size"])

    @property
    def tasks(self) -> list[str]:
        return list(self.config["tasks"])

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Episode starts (``mask``: which batch entries); MLP policies keep no state."""

    def inputs(self, obs: dict[str, np.ndarray], features: np.ndarray | None = None) -> np.ndarray:
        """The normalised network input (B, in_dim) of a batch of observations; ``features`` (B, dim), when
        given, are this policy's features of ``obs`` computed already (one encoder pass shared by policies)."""
        x = self.features(obs) if features is None else np.asarray(features, np.float32)
        if self._one_hot:
            ids = np.asarray(obs["task_id"], np.int64).reshape(-1)
            x = np.concatenate([x, np.eye(len(task_names()), dtype=np.float32)[ids]], axis=1)
        if self._norm:
            x = np.clip((x - self._mean) / self._std, -self._clip, self._clip)
        return x.astype(np.float32)

    def act(self, observation: dict[str, Any], features: np.ndarray | None = None) -> np.ndarray:
        """Actions of one observation or a batch (``features``: see :meth:`inputs`)."""
        single = np.asarray(observation["proprio"]).ndim == 1
        obs = {k: np.asarray(v)[None] for k, v in observation.items()} if single else observation
        if single and features is not None:
            features = np.asarray(features)[None]
        with torch.inference_mode():
            out = self.net(torch.from_numpy(self.inputs(obs, features))).numpy()
        out = np.clip(out, self._low, self._high).astype(np.float32)
        return out[0] if single else out


def load(path: str | Path, device: str = "cpu") -> Policy:
    """Load a policy directory or run (its latest policy) without unpickling anything."""
    d = resolve(path)
    try:
        config = json.loads((d / POLICY_JSON).read_text(encoding="utf-8"))
    except ValueError as e:
        raise PolicyError(f"{d / POLICY_JSON}: not valid JSON ({e})") from None
    validate_config(config, str(d / POLICY_JSON))
    unknown = [t for t in config["tasks"] if t not in task_names()]
    if unknown:
        raise PolicyError(f"{d / POLICY_JSON}: field tasks: unknown task(s) {', '.join(unknown)}; "
                          f"known: {', '.join(task_names())}")
    ids = config.get("task_ids")
    if ids is not None and ids != [task_names().index(t) for t in config["tasks"]]:
        raise PolicyError(f"{d / POLICY_JSON}: field task_ids: {ids} do not match tasks {config['tasks']} in "
                          "schemas/tasks.json (trained with another task order?)")
    n = config["net"]

    def build() -> MLP:
        return MLP(n["in_dim"], n["hidden"], n["out_dim"], n["activation"])

    # sizes bounded by the schema; the header checked against them before a byte of weights is allocated
    expected = meta_shapes(build) | {"obs_norm.mean": (n["in_dim"],), "obs_norm.var": (n["in_dim"],)}
    tensors = load_checked(d / WEIGHTS, expected, PolicyError, f"the network in {POLICY_JSON}")
    mean, var = tensors.pop("obs_norm.mean").numpy(), tensors.pop("obs_norm.var").numpy()
    net = build()
    net.load_state_dict(tensors, strict=True)
    features = Features(config["obs"]["type"], config["obs"]["encoder"], device)
    extra = len(task_names()) if config["task_input"] == "one_hot" else 0
    if features.dim + extra != n["in_dim"]:
        raise PolicyError(f"{d / POLICY_JSON}: net.in_dim {n['in_dim']} != feature size {features.dim + extra}")
    return Policy(config, net, mean, var, features, d, name=str(path).rstrip("/") or str(path))
