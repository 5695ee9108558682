"""The faster camera path of PPO (issue 26 item 1) gives the observations of the path before it: the same
pixels from the image-sized offscreen buffer, and the same features (h_IPL + proprioception, one-hot task
ids, terminal observations) whether each worker encodes its own observation or the main process encodes
the batch of all envs."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tests.test_experts import _tiny_encoder  # noqa: E402
from vtpolicy.envs import make  # noqa: E402
from vtpolicy.experts import vecenv  # noqa: E402
from vtpolicy.features import Features  # noqa: E402


def _images(env, buffer: tuple[int, int] | None, steps: int = 6) -> np.ndarray:
    if buffer is not None:  # the buffer before the change: 640x480 for any image size
        env.unwrapped.model.vis.global_.offwidth, env.unwrapped.model.vis.global_.offheight = buffer
    obs, _ = env.reset(seed=5)
    rng = np.random.default_rng(1)
    out = [obs["image"]]
    for _ in range(steps):
        out.append(env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))[0]["image"])
    env.close()
    return np.stack(out)


def test_the_image_sized_offscreen_buffer_renders_the_same_pixels():
    kw = {"image_size": 32, "randomization": {"enabled": True}, "episode_steps": 20}
    model = make("lever", **kw).unwrapped.model
    assert (model.vis.global_.offwidth, model.vis.global_.offheight) == (32, 32)
    np.testing.assert_array_equal(_images(make("lever", **kw), None), _images(make("lever", **kw), (640, 480)))


def _rollout(venv, steps: int, seed: int = 0):
    """Raw features of every step and of every finished episode's last observation."""
    rng = np.random.default_rng(seed)
    venv.reset()
    feats, finals = [venv.get_original_obs().copy()], []
    for _ in range(steps):
        _, _, dones, infos = venv.step(rng.uniform(-1, 1, (venv.num_envs, venv.action_space.shape[0])))
        feats.append(venv.get_original_obs().copy())
        finals += [(i, venv.unnormalize_obs(infos[i]["terminal_observation"])) for i, d in enumerate(dones) if d]
    venv.close()
    return np.stack(feats), finals


def test_features_encoded_in_the_workers_equal_the_batched_forward(tmp_path):
    tasks = ["lever", "bottle_cap"]  # a multitask env: the one-hot task ids too
    features = Features("vt", _open(tmp_path))
    kw = {"image_size": features.image_size, "randomization": {"enabled": True}, "episode_steps": 5}
    main, main_finals = _rollout(vecenv.build(tasks, features, 2, kw, seed=3, subprocess=False), 12)
    workers, worker_finals = _rollout(vecenv.build(tasks, features, 2, kw, seed=3, encode_in="workers"), 12)
    assert main.shape == workers.shape == (13, 2, features.dim + 5)
    np.testing.assert_allclose(workers, main, rtol=0, atol=1e-5)
    assert [i for i, _ in worker_finals] == [i for i, _ in main_finals] and len(main_finals) >= 4
    for (_, a), (_, b) in zip(worker_finals, main_finals):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)  # through the normaliser and back
    # env i runs task i mod 2: its one-hot block says so
    assert (workers[:, 0, -5:].argmax(-1) != workers[:, 1, -5:].argmax(-1)).all()


def test_encode_in_is_checked():
    with pytest.raises(ValueError, match="encode_in 'gpu'"):
        vecenv.build("lever", Features("state"), 1, {"image_size": 0}, seed=0, subprocess=False, encode_in="gpu")


def _open(tmp_path):
    from vtmae.checkpoint import open_encoder

    return open_encoder(_tiny_encoder(tmp_path))
