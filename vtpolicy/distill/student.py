"""The unified student: one MLP on ``[s; one-hot task id]`` -> 20 joint targets, fitted with MSE to the
experts' labels on the aggregate of all rounds, read through ``vtdata.open([...]).torch(...)`` with the
tasks balanced in every batch. Nothing of the aggregate is held in memory beyond a batch: normalisation
statistics are accumulated over record batches of the frames table, training streams from the shards.

The features of a stored frame are the policy's features of the observation it was recorded from:
``state`` = [proprio; state], ``vt|v|t`` = [h_IPL; proprio] (``h_IPL`` stored by the round, never re-encoded).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from vtdata.tasks import task_names
from vtpolicy.features import Features
from vtpolicy.nets import MLP
from vtpolicy.policy import Policy

FEATURE_COLUMNS = {"state": ("proprio", "state"), "vt": ("h_ipl", "proprio"), "v": ("h_ipl", "proprio"),
                   "t": ("h_ipl", "proprio")}
"""Frames columns that make a stored frame's features, in the order :class:`~vtpolicy.features.Features` uses."""
EPSILON, CLIP = 1e-8, 10.0


@dataclass
class StudentSpec:
    obs: str
    hidden: tuple[int, ...]
    activation: str = "elu"


def n_tasks() -> int:
    return len(task_names())


def new_net(features: Features, spec: StudentSpec, out_dim: int, seed: int) -> MLP:
    torch.manual_seed(seed)
    return MLP(features.dim + n_tasks(), spec.hidden, out_dim, spec.activation)


def policy_config(features: Features, spec: StudentSpec, tasks: list[str], out_dim: int, env: dict,
                  training: dict) -> dict:
    """``policy.json`` of a student (the policy-run format: ``vtpolicy eval`` and ``vtpolicy.load`` read it)."""
    return {
        "format": "vtpolicy-policy", "schema_version": 1, "kind": "student",
        "obs": {"type": spec.obs, "image_size": features.image_size, "features": [*features.blocks, "task_one_hot"],
                "dim": features.dim + n_tasks(), "encoder": features.encoder.as_dict() if features.encoder else None},
        "net": {"in_dim": features.dim + n_tasks(), "hidden": list(spec.hidden), "out_dim": out_dim,
                "activation": spec.activation},
        "normalization": {"obs": True, "clip": CLIP, "epsilon": EPSILON},
        "action": {"mode": "absolute", "low": -1.0, "high": 1.0},
        "tasks": tasks, "task_ids": [task_names().index(t) for t in tasks], "task_input": "one_hot", "env": env,
        "training": training,
    }


def student_policy(config: dict, net: MLP, mean: np.ndarray, var: np.ndarray, features: Features) -> Policy:
    return Policy(config, net, mean, var, features, name="student")


def stored_features(batch: dict, obs: str) -> torch.Tensor:
    """(B, dim) features of a loader batch of stored frames."""
    return torch.cat([batch[c].float() for c in FEATURE_COLUMNS[obs]], dim=1)


def feature_stats(ds, obs: str) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of the stored features over every frame of ``ds``, one record batch at a time;
    the task one-hot block is left as is (mean 0, variance 1 - epsilon: divided by exactly 1)."""
    cols = FEATURE_COLUMNS[obs]
    total, s1, s2 = 0, None, None
    for rb in ds.iter_frames(columns=list(cols)):
        parts = []
        for c in cols:
            arr = rb.column(c)
            if arr.null_count:
                raise ValueError(f"frames column {c!r} is null in some frames; a {obs!r} student needs it in every frame")
            width = len(arr[0]) if len(arr) else 0
            parts.append(np.asarray(arr.flatten().to_numpy(zero_copy_only=False), np.float64).reshape(-1, width))
        x = np.concatenate(parts, axis=1)
        s1 = x.sum(0) if s1 is None else s1 + x.sum(0)
        s2 = (x * x).sum(0) if s2 is None else s2 + (x * x).sum(0)
        total += len(x)
    if not total:
        raise ValueError("the aggregate holds no frames")
    mean = s1 / total
    var = np.maximum(s2 / total - mean * mean, 0.0)
    k = n_tasks()
    return (np.concatenate([mean, np.zeros(k)]).astype(np.float32),
            np.concatenate([var, np.full(k, 1.0 - EPSILON)]).astype(np.float32))


@dataclass
class FitResult:
    steps: int
    loss_first: float
    loss_last: float
    """Mean MSE over the last 10 % of the steps."""


def fit(net: MLP, ds, obs: str, mean: np.ndarray, var: np.ndarray, steps: int, batch_size: int, lr: float,
        seed: int, workers: int = 0, optimizer: torch.optim.Optimizer | None = None,
        progress=None) -> FitResult:
    """``steps`` Adam steps of MSE to ``expert_action`` on ``ds`` (tasks balanced in every batch)."""
    fields = (*FEATURE_COLUMNS[obs], "task_id", "expert_action")
    loader = ds.torch("train", fields=fields, batch_size=batch_size, num_workers=workers, seed=seed,
                      balance="task_id", shuffle_buffer=4 * batch_size, mp_context="forkserver")
    opt = optimizer or torch.optim.Adam(net.parameters(), lr=lr, fused=True)  # one kernel a step: 4x faster than the per-tensor loop on the CPU
    mu, sd = torch.from_numpy(mean), torch.from_numpy(np.sqrt(var.astype(np.float64) + EPSILON).astype(np.float32))
    eye = torch.eye(n_tasks())
    losses: list[float] = []
    net.train()
    epoch = 0
    while len(losses) < steps:
        loader.set_epoch(epoch)
        for batch in loader:
            x = torch.cat([stored_features(batch, obs), eye[batch["task_id"].long()]], dim=1)
            x = ((x - mu) / sd).clamp(-CLIP, CLIP)
            loss = torch.nn.functional.mse_loss(net(x), batch["expert_action"].float())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(loss.item())
            if progress is not None:
                progress(1)
            if len(losses) >= steps:
                break
        epoch += 1
    net.eval()
    tail = losses[-max(1, math.ceil(len(losses) / 10)):]
    return FitResult(len(losses), losses[0], float(np.mean(tail)))
