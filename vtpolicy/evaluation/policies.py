"""What ``vtpolicy eval --policy`` accepts: policy runs (``vtpolicy.load``) or ``scripted``."""

from __future__ import annotations

import numpy as np


class ScriptedPolicy:
    """The scripted keyframe hand behind the policy interface (stateful: one cycle clock per batch entry)."""

    name = "scripted"
    image_size = 0
    obs_type = "state"

    def __init__(self):
        from vtpolicy.envs import TASKS

        self.tasks = list(TASKS)
        self._templates: dict[int, object] = {}
        self._hands: dict[int, object] = {}

    def _hand(self, i: int, task_id: int):
        from vtpolicy.envs import TASKS, make
        from vtpolicy.scripted import ScriptedHand

        hand = self._hands.get(i)
        if hand is None or hand.env.task_id != task_id:
            if task_id not in self._templates:
                self._templates[task_id] = make(TASKS[task_id], image_size=0)
            hand = self._hands[i] = ScriptedHand(self._templates[task_id])
        return hand

    def reset(self, mask: np.ndarray | None = None) -> None:
        for i, hand in self._hands.items():
            if mask is None or (i < len(mask) and mask[i]):
                hand.reset()

    def act(self, observation: dict) -> np.ndarray:
        ids = np.asarray(observation["task_id"]).reshape(-1)
        single = np.asarray(observation["task_id"]).ndim == 0
        out = np.stack([self._hand(i, int(t))() for i, t in enumerate(ids)]).astype(np.float32)
        return out[0] if single else out


def open_policy(spec: str, device: str = "cpu"):
    if spec == "scripted":
        return ScriptedPolicy()
    from vtpolicy.policy import load

    return load(spec, device)


def config_key(policy) -> str:
    """What makes runs "the same configuration": what the policy sees and is, how it was trained, but
    not the training seed (nor fields derived from others, such as task_ids)."""
    import json

    cfg = getattr(policy, "config", None)
    if not isinstance(cfg, dict):
        return policy.name
    obs = dict(cfg["obs"])
    obs["encoder"] = (obs.get("encoder") or {}).get("sha256")
    training = {k: v for k, v in (cfg.get("training") or {}).items() if k != "seed"}
    key = {k: cfg.get(k) for k in ("kind", "net", "normalization", "action", "tasks", "task_input", "env")}
    return json.dumps({**key, "obs": obs, "training": training}, sort_keys=True)
