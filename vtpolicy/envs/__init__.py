"""MuJoCo Shadow Hand tasks with an egocentric camera and the glove's 20 touch pads.

``TASKS`` names the tasks; ``make(name, **config)`` builds one; each is also a gymnasium id
(``GYM_IDS``, e.g. ``gymnasium.make("vtpolicy/BottleCap-v0")``).
"""

from vtpolicy.envs.base import SEG_BACKGROUND, SEG_HAND, SEG_OBJECT, DexTaskEnv
from vtpolicy.envs.config import EnvConfig
from vtpolicy.envs.randomization import RandomizationConfig
from vtpolicy.envs.registry import GYM_IDS, TASKS, make, make_vec, objects, register_all, task_class

register_all()

__all__ = [
    "GYM_IDS", "SEG_BACKGROUND", "SEG_HAND", "SEG_OBJECT", "TASKS", "DexTaskEnv", "EnvConfig",
    "RandomizationConfig", "make", "make_vec", "objects", "register_all", "task_class",
]
