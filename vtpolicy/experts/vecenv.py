"""Vector environments for PPO: subprocess task envs -> features ``s`` -> normalisation.

Workers (stable-baselines3's ``SubprocVecEnv``, started with ``forkserver``: no EGL context or OpenMP pool
is ever inherited through fork) turn their own observation into features (``encode_in="workers"``, the
default for ``vt|v|t`` on the CPU: each worker renders and encodes one observation, so the K workers keep
every core busy, one torch thread each, and only the feature vector crosses the pipe), or send only the
observation keys the features need and the main process turns the batch of all K envs into features in
one call (``encode_in="main"``: one batched encoder forward, the choice for an accelerator in the main
process; ``state`` features always, as they cost nothing). ``VecNormalize`` then normalises observations
and rewards. A multitask vector env (``tasks`` of more than one task: env ``i`` runs task ``i mod T``)
appends each env's one-hot task id to its features. Time-outs reach PPO as truncations
(``TimeLimit.truncated``), so it bootstraps them instead of treating them as terminal states.

Why workers on the CPU (``benchmarks/ppo_step.py``, issue 26 item 1): encoding in the main process
serialises the step: the workers wait while the main process encodes, and the main process waits while
they render; in the workers both overlap across the cores. A torch pool of several threads in the main
process instead degrades badly as soon as anything else runs on the machine (measured: 2.6x slower than
one thread beside two other processes).
"""

from __future__ import annotations

import functools
import os
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from safetensors.torch import load_file, save_file
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecEnvWrapper, VecNormalize

from vtpolicy.features import Features

NEEDS: dict[str, tuple[str, ...]] = {
    "state": ("proprio", "state"),
    "vt": ("image", "tactile", "proprio"),
    "v": ("image", "proprio"),
    "t": ("tactile", "proprio"),
}
"""Observation keys each feature type reads (and the only ones workers send)."""


class KeepKeys(gym.ObservationWrapper):
    """Drop the observation keys the features do not read (less to send between processes)."""

    def __init__(self, env: gym.Env, keys: tuple[str, ...]):
        super().__init__(env)
        self.keys = keys
        self.observation_space = spaces.Dict({k: env.observation_space[k] for k in keys})

    def observation(self, observation: dict) -> dict:
        return {k: observation[k] for k in self.keys}


def with_task(x: np.ndarray, task_ids, n_tasks: int) -> np.ndarray:
    """Features ``x`` (B, D) with each row's one-hot task id appended (``n_tasks`` 0: unchanged)."""
    if not n_tasks:
        return x
    ids = np.asarray(task_ids, np.int64).reshape(-1)
    return np.concatenate([x, np.eye(n_tasks, dtype=np.float32)[ids]], axis=1)


def feature_space(features: Features, n_tasks: int) -> spaces.Box:
    return spaces.Box(-np.inf, np.inf, (features.dim + n_tasks,), np.float32)


class EncodeObs(gym.ObservationWrapper):
    """One env's observation -> its feature vector, in the env's own (worker) process: a batch of one
    through the same :class:`Features` (unpickled in the worker: its encoder loaded there, once)."""

    def __init__(self, env: gym.Env, features: Features, n_tasks: int = 0):
        super().__init__(env)
        self.features, self.n_tasks = features, n_tasks
        self.observation_space = feature_space(features, n_tasks)

    def observation(self, observation: dict) -> np.ndarray:
        batch = {k: np.asarray(v)[None] for k, v in observation.items()}
        return with_task(self.features(batch), batch.get("task_id"), self.n_tasks)[0]


def make_env(task: str, obs_type: str, env_kwargs: dict[str, Any], task_id: bool = False,
             features: Features | None = None, n_tasks: int = 0) -> gym.Env:
    """One monitored task env (runs in a worker process); ``task_id``: send the task id too; ``features``:
    send the features instead of the observation (with ``n_tasks`` > 0 the one-hot task id appended).

    A worker renders in its own thread (``LP_NUM_THREADS=0``: Mesa's llvmpipe without its raster threads,
    unless set otherwise): the K workers already share the cores, and at the encoders' 64-112 px the
    threads' hand-offs cost more than they save (same pixels; measured in ``benchmarks/ppo_step.py``)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("LP_NUM_THREADS", "0")
    torch.set_num_threads(1)
    from vtpolicy.envs import make

    env = KeepKeys(make(task, **env_kwargs), NEEDS[obs_type] + (("task_id",) if task_id else ()))
    if features is not None:
        env = EncodeObs(env, features, n_tasks)
    return Monitor(env, info_keywords=("is_success",))


def env_tasks(tasks: str | list[str], n: int) -> list[str]:
    """The task of each of ``n`` envs: env ``i`` runs ``tasks[i mod T]``."""
    tasks = [tasks] if isinstance(tasks, str) else list(tasks)
    return [tasks[i % len(tasks)] for i in range(n)]


def env_fns(tasks: str | list[str], obs_type: str, n: int, env_kwargs: dict[str, Any],
            features: Features | None = None) -> list:
    """``n`` env constructors; each task's envs cycle through the split's objects (unless one is named);
    ``features``: each env sends its features (:class:`EncodeObs`)."""
    from vtdata.tasks import task_names
    from vtpolicy.envs import objects

    kwargs = dict(env_kwargs)
    named = kwargs.pop("object", None)
    per_task = env_tasks(tasks, n)
    multi = len(set(per_task)) > 1 or not isinstance(tasks, str)
    fns, seen = [], {}
    for task in per_task:
        names = [named] if named else objects(task, kwargs.get("split", "train"))
        k = seen[task] = seen.get(task, -1) + 1
        fns.append(functools.partial(make_env, task, obs_type, {**kwargs, "object": names[k % len(names)]}, multi,
                                     features, len(task_names()) if multi and features is not None else 0))
    return fns


class FeatureVecEnv(VecEnvWrapper):
    """Dict observations of every env -> one float32 feature matrix (terminal observations too); with
    ``one_hot`` the observation's task id is appended as a one-hot block (multitask policies)."""

    def __init__(self, venv: VecEnv, features: Features, one_hot: bool = False):
        from vtdata.tasks import task_names

        self.n_tasks = len(task_names()) if one_hot else 0
        self._features = features
        super().__init__(venv, observation_space=feature_space(features, self.n_tasks))

    def features(self, obs: dict) -> np.ndarray:
        return with_task(self._features(obs), obs.get("task_id"), self.n_tasks)

    def reset(self) -> np.ndarray:
        return self.features(self.venv.reset())

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        done = [i for i, d in enumerate(dones) if d and "terminal_observation" in infos[i]]
        if done:  # the final observations of finished episodes: one batched call as well
            keys = infos[done[0]]["terminal_observation"].keys()
            batch = {k: np.stack([infos[i]["terminal_observation"][k] for i in done]) for k in keys}
            for i, f in zip(done, self.features(batch)):
                infos[i]["terminal_observation"] = f
        return self.features(obs), rewards, dones, infos


ENCODE_IN = ("workers", "main")


def build(tasks: str | list[str], features: Features, n: int, env_kwargs: dict[str, Any], seed: int,
          subprocess: bool = True, gamma: float = 0.99, clip_obs: float = 10.0,
          encode_in: str = "workers") -> VecNormalize:
    """``tasks``: one task name, or a list (a multitask env: one-hot task ids appended); ``encode_in``:
    where an encoder's features are computed with subprocess envs (``workers`` or ``main``; see above)."""
    if encode_in not in ENCODE_IN:
        raise ValueError(f"encode_in {encode_in!r}: expected one of {', '.join(ENCODE_IN)}")
    one_hot = not isinstance(tasks, str)
    in_workers = subprocess and features.model is not None and encode_in == "workers"
    fns = env_fns(tasks, features.obs_type, n, env_kwargs, features if in_workers else None)
    base = SubprocVecEnv(fns, start_method="forkserver") if subprocess else DummyVecEnv(fns)
    base.seed(seed)
    venv = base if in_workers else FeatureVecEnv(base, features, one_hot=one_hot)
    return VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=clip_obs, gamma=gamma)


# ---- normalisation statistics <-> safetensors (VecNormalize.save would pickle)
def norm_tensors(vn: VecNormalize) -> dict[str, torch.Tensor]:
    out = {}
    for name, rms in (("obs_rms", vn.obs_rms), ("ret_rms", vn.ret_rms)):
        out[f"{name}.mean"] = torch.as_tensor(np.asarray(rms.mean, np.float64))
        out[f"{name}.var"] = torch.as_tensor(np.asarray(rms.var, np.float64))
        out[f"{name}.count"] = torch.tensor([float(rms.count)], dtype=torch.float64)
    return out


def save_norm(vn: VecNormalize, path) -> None:
    save_file(norm_tensors(vn), str(path))


def load_norm(vn: VecNormalize, path) -> None:
    t = load_file(str(path))
    for name, rms in (("obs_rms", vn.obs_rms), ("ret_rms", vn.ret_rms)):
        mean = t[f"{name}.mean"].numpy()
        if np.shape(mean) != np.shape(rms.mean):
            raise ValueError(f"{path}: {name} has shape {mean.shape}, expected {np.shape(rms.mean)}")
        rms.mean, rms.var, rms.count = mean.copy(), t[f"{name}.var"].numpy().copy(), float(t[f"{name}.count"][0])
