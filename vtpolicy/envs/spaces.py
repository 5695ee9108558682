"""The gymnasium spaces every task shares: the action box and the observation dict (keys, shapes, dtypes)."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces


def action_space(n_actuators: int) -> spaces.Box:
    """One value in [-1, 1] per actuator (see ``EnvConfig.action_mode``)."""
    return spaces.Box(-1.0, 1.0, (n_actuators,), np.float32)


def observation_space(image_size: int, n_pads: int, n_joints: int, n_tasks: int) -> spaces.Dict:
    """The observation dict of ``DexTaskEnv`` (``image`` only when ``image_size > 0``)."""
    obs = {}
    if image_size:
        s = image_size
        obs["image"] = spaces.Box(0, 255, (s, s, 3), np.uint8)
    obs["tactile"] = spaces.MultiBinary(n_pads)
    obs["tactile_force"] = spaces.Box(0.0, np.inf, (n_pads,), np.float32)
    obs["proprio"] = spaces.Box(-np.inf, np.inf, (2 * n_joints,), np.float32)
    obs["task_id"] = spaces.Discrete(n_tasks)
    obs["state"] = spaces.Box(-np.inf, np.inf, (14,), np.float32)
    return spaces.Dict(obs)
