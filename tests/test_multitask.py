"""The distillation baselines on PPO: multitask RL (``--task all``, one-hot task id) and IL + RL
(``--init``: PPO's actor starts as the behaviour-cloned student, with its normalisation)."""

from __future__ import annotations

import csv
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

import vtpolicy  # noqa: E402
from vtdata.tasks import task_names  # noqa: E402
from vtpolicy import policy as policy_io  # noqa: E402
from vtpolicy.experts.train import ExpertConfig, train_expert  # noqa: E402
from vtpolicy.nets import MLP  # noqa: E402

QUICK = {"episode_steps": 16}
N = len(task_names())


def _cfg(out: Path, **kw) -> ExpertConfig:
    base = dict(task="all", out=str(out), steps=5 * 32, envs=N, n_steps=32, batch_size=32, n_epochs=1,
                hidden="32,32", checkpoint_every=10_000, env=dict(QUICK), progress=False, subprocess=False)
    base.update(kw)
    return ExpertConfig(**base)


def _obs(task: str, seed: int) -> dict:
    from vtpolicy.envs import make

    env = make(task, image_size=0, **QUICK)
    env.reset(seed=seed)
    for _ in range(3):
        obs = env.step(np.random.default_rng(seed).uniform(-1, 1, 20).astype(np.float32))[0]
    return obs


def _batch() -> dict:
    obs = [_obs(t, 3 + k) for k, t in enumerate(task_names())]
    return {k: np.stack([o[k] for o in obs]) for k in ("proprio", "state", "task_id")}


def _student(root: Path, hidden=(32, 32)) -> Path:
    """A behaviour-cloned student's format with random weights and non-trivial normalisation."""
    torch.manual_seed(1)
    net = MLP(62 + N, hidden, 20, "elu")
    with torch.no_grad():
        net.head.weight.mul_(4.0)
    config = {"format": "vtpolicy-policy", "schema_version": 1, "kind": "student",
              "obs": {"type": "state", "image_size": 0, "features": ["proprio", "state", "task_one_hot"],
                      "dim": 62 + N, "encoder": None},
              "net": {"in_dim": 62 + N, "hidden": list(hidden), "out_dim": 20, "activation": "elu"},
              "normalization": {"obs": True, "clip": 10.0, "epsilon": 1e-8},
              "action": {"mode": "absolute", "low": -1.0, "high": 1.0},
              "tasks": task_names(), "task_ids": list(range(N)), "task_input": "one_hot"}
    rng = np.random.default_rng(0)
    mean = np.concatenate([rng.normal(0, 0.2, 62), np.zeros(N)])
    var = np.concatenate([rng.uniform(0.5, 2.0, 62), np.full(N, 1 - 1e-8)])
    return policy_io.save_policy(root / "student", config, net, mean, var, {"test": True})


def test_multitask_ppo_is_one_policy_on_every_task_reading_the_task_id(tmp_path):
    out = tmp_path / "mt"
    train_expert(_cfg(out), command=["test"])
    pol = vtpolicy.load(out)
    c = pol.config
    assert c["kind"] == "multitask" and c["tasks"] == task_names() and c["task_input"] == "one_hot"
    assert c["net"]["in_dim"] == 62 + N and c["obs"]["features"][-1] == "task_one_hot"
    with open(out / "metrics.csv", newline="") as fh:
        header = next(csv.reader(fh))
    assert [h for h in header if h.startswith("success_") and h != "success_rate"] == \
        [f"success_{t}" for t in task_names()]
    b = _batch()
    a = pol.act(b)
    other = dict(b, task_id=(b["task_id"] + 1) % N)  # the same states under another task's id
    assert a.shape == (N, 20) and not np.allclose(a, pol.act(other))


def test_il_rl_starts_from_the_students_actor_and_normalisation(tmp_path):
    student = _student(tmp_path)
    out = tmp_path / "ilrl"
    train_expert(_cfg(out, init=str(student), activation="elu", lr=0.0), command=["test"])
    tuned, bc = vtpolicy.load(out), vtpolicy.load(student)
    assert tuned.config["training"]["init"] == str(student.resolve())
    b = _batch()
    # lr 0: PPO's updates leave the actor as it started, and the frozen statistics did not move
    np.testing.assert_allclose(tuned.act(b), bc.act(b), atol=1e-5)
    assert not np.allclose(bc.act(b), 0.0, atol=0.05)


def test_init_must_match_the_runs_inputs_tasks_and_network(tmp_path):
    student = _student(tmp_path, hidden=(16, 16))
    with pytest.raises(ValueError, match=r"--init .*network \[16, 16\] elu differs from --hidden 32,32"):
        train_expert(_cfg(tmp_path / "a", init=str(student), activation="elu"), command=["test"])
    with pytest.raises(ValueError, match=r"--init .*trained on .*this run is lever"):
        train_expert(_cfg(tmp_path / "b", task="lever", envs=2, init=str(student), hidden="16,16",
                          activation="elu"), command=["test"])
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()  # refused before any folder is made
    with pytest.raises(ValueError, match="multiple of 5"):
        train_expert(_cfg(tmp_path / "c", envs=4), command=["test"])
    assert not (tmp_path / "c").exists()
    with pytest.raises(FileNotFoundError):
        train_expert(_cfg(tmp_path / "d", init=str(tmp_path / "nope")), command=["test"])
    assert not (tmp_path / "d").exists()
