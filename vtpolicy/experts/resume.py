"""PPO's training state as safetensors + JSON: what ``train-expert --resume`` reads.

Written by hand because stable-baselines3 has no pickle-free save: ``PPO.save`` writes a zip whose data
entry is cloudpickle, and ``PPO.load`` runs whatever a replaced zip holds. A run folder copied from someone
else is untrusted input, so resume builds PPO afresh from the run's ``expert_config.json`` (the network and
optimizer follow from it) and loads only tensors and JSON into it::

    resume/ppo.safetensors   policy.<name>: every parameter and buffer of PPO's policy (actor, critic,
                             log_std); optimizer.<i>.<key>: Adam's state of parameter i (step, exp_avg,
                             exp_avg_sq), flattened as vtmae's checkpoints flatten theirs
    resume/ppo.json          the step count, the number of updates, the optimizer state's structure

Before anything is read, the header's names and shapes are compared with the fresh model's, so a file that
declares other or larger tensors is refused in one line (:class:`ResumeError`) without allocating them;
non-finite values are refused too. Learning rate and clip range come from the config, not the file.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import save_file

from vtdata.jsonio import write_json
from vtmae.checkpoint import flatten_optimizer, unflatten_optimizer
from vtmae.weights import load_checked

TENSORS, STATE = "ppo.safetensors", "ppo.json"
LEGACY_ZIP = "ppo.zip"
FORMAT = "vtpolicy-ppo-state"
_OPTIM_KEYS = ("step", "exp_avg", "exp_avg_sq")  # Adam's state of one parameter


class ResumeError(ValueError):
    pass


def save(ppo, folder: Path) -> None:
    """Write ``folder/ppo.safetensors`` and ``folder/ppo.json`` (the folder exists)."""
    optim, structure = flatten_optimizer(ppo.policy.optimizer.state_dict())
    tensors = {f"policy.{k}": v for k, v in ppo.policy.state_dict().items()} | optim
    save_file({k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}, str(folder / TENSORS))
    doc = {"format": FORMAT, "version": 1, "num_timesteps": int(ppo.num_timesteps), "n_updates": int(ppo._n_updates),
           "optimizer": {"state": structure["state"]}}  # the param groups (lr, ...) come from the config
    write_json(folder / STATE, doc, strict=False)


def expected_shapes(ppo) -> dict[str, tuple]:
    """Every name the state file may hold, with its shape, from the freshly built ``ppo``."""
    shapes = {f"policy.{k}": tuple(v.shape) for k, v in ppo.policy.state_dict().items()}
    params = [p for g in ppo.policy.optimizer.param_groups for p in g["params"]]
    for i, p in enumerate(params):
        shapes[f"optimizer.{i}.step"] = ()
        shapes[f"optimizer.{i}.exp_avg"] = shapes[f"optimizer.{i}.exp_avg_sq"] = tuple(p.shape)
    return shapes


def load(ppo, folder: Path) -> None:
    """Load a checkpoint's ``resume/`` state into the freshly built ``ppo``; a :class:`ResumeError` naming
    the file when it is missing, damaged, or does not fit the run's network."""
    tensors_path, state_path = folder / TENSORS, folder / STATE
    if not tensors_path.is_file() and (folder / LEGACY_ZIP).is_file():
        raise ResumeError(f"{folder}: holds only stable-baselines3's {LEGACY_ZIP} (cloudpickle, from a vtdex "
                          "before resume state was safetensors); resume never unpickles: start the run again "
                          "with --overwrite")
    try:
        doc = json.loads(state_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ResumeError(f"{state_path}: not readable JSON ({e})") from None
    steps, updates = (doc.get(k) if isinstance(doc, dict) else None for k in ("num_timesteps", "n_updates"))
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not all(
            isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**53 for v in (steps, updates)):
        raise ResumeError(f"{state_path}: expected {{'format': '{FORMAT}', 'num_timesteps': N, 'n_updates': N}}")
    tensors = load_checked(tensors_path, expected_shapes(ppo), ResumeError, "this run's network",
                           optional=lambda name: name.startswith("optimizer."))
    fresh = ppo.policy.optimizer.state_dict()  # its param groups: lr and the rest from the run's config
    try:
        state = unflatten_optimizer(tensors, {"state": doc["optimizer"]["state"], "param_groups": []})["state"]
        if any(set(v) != set(_OPTIM_KEYS) or not all(isinstance(x, torch.Tensor) for x in v.values())
               for v in state.values()):
            raise ValueError(f"each entry needs the tensors {', '.join(_OPTIM_KEYS)}")
        ppo.policy.load_state_dict({k[len("policy."):]: v for k, v in tensors.items() if k.startswith("policy.")})
        ppo.policy.optimizer.load_state_dict({"state": state, "param_groups": fresh["param_groups"]})
    except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as e:
        raise ResumeError(f"{state_path}: the optimizer state does not fit this run ({type(e).__name__}: {e})"[:300]) from None
    ppo.num_timesteps, ppo._n_updates = steps, updates
