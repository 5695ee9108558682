"""Task names, construction and gymnasium registration."""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym

from vtpolicy.envs.base import TASK_ORDER, DexTaskEnv
from vtpolicy.envs.objects import Split
from vtpolicy.envs.tasks import TASK_CLASSES

_BY_NAME: dict[str, type[DexTaskEnv]] = {cls.name: cls for cls in TASK_CLASSES}
assert tuple(_BY_NAME) == TASK_ORDER, "task classes must follow TASK_ORDER (task ids are positions)"

TASKS: tuple[str, ...] = TASK_ORDER
"""The task names, in task-id order."""
GYM_IDS: dict[str, str] = {
    name: "vtpolicy/" + "".join(part.capitalize() for part in name.split("_")) + "-v0" for name in TASKS
}
"""Gymnasium ids, e.g. ``vtpolicy/BottleCap-v0``."""


def task_class(name: str) -> type[DexTaskEnv]:
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown task {name!r}; tasks: {', '.join(TASKS)}") from None


def make(name: str, **config: Any) -> DexTaskEnv:
    """Build task ``name``; keyword arguments are :class:`~vtpolicy.envs.config.EnvConfig` fields
    (plus ``render_mode``)."""
    return task_class(name)(**config)


def objects(name: str, split: Split | None = None) -> list[str]:
    """Object variant names of a task (optionally one split)."""
    return [v.name for v in task_class(name).variants if split is None or v.split == split]


def make_vec(name: str, num_envs: int, *, asynchronous: bool = True, split: Split = "train",
             **config: Any) -> gym.vector.VectorEnv:
    """A vector of ``num_envs`` copies of task ``name`` (async: one process each), cycling the split's objects.

    Workers are started with ``forkserver`` so that no EGL context is ever inherited through fork.
    """
    names = objects(name, split) if "object" not in config else [config.pop("object")]
    fns = [functools.partial(make, name, split=split, object=names[i % len(names)], **config)
           for i in range(num_envs)]
    if asynchronous:
        return gym.vector.AsyncVectorEnv(fns, context="forkserver")
    return gym.vector.SyncVectorEnv(fns)


def register_all() -> None:
    """Register every task with gymnasium (idempotent)."""
    for name, gym_id in GYM_IDS.items():
        if gym_id not in gym.registry:
            gym.register(id=gym_id, entry_point=f"{task_class(name).__module__}:{task_class(name).__name__}")
