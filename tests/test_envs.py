"""vtpolicy simulation tasks: real MuJoCo, small images, few steps."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

from vtdata.layout import load_layout  # noqa: E402
from vtpolicy.envs import GYM_IDS, SEG_HAND, SEG_OBJECT, TASKS, make, make_vec, objects  # noqa: E402
from vtpolicy.envs.objects import ObjectVariant  # noqa: E402
from vtpolicy.envs.tasks import ArticulatedTask, TabletopReorient  # noqa: E402

SIZE = 32


def hold(env) -> np.ndarray:
    """The absolute action that keeps the current actuator targets."""
    return ((env._target - env._ctrl_mid) / env._ctrl_half).astype(np.float32)


@pytest.mark.parametrize("task", TASKS)
def test_env_checker_passes(task):
    env = make(task, image_size=SIZE)
    check_env(env, skip_render_check=True)
    assert set(env.observation_space.spaces) == {"image", "tactile", "tactile_force", "proprio", "task_id", "state"}
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_same_seed_same_episode(task):
    a, b = make(task, image_size=SIZE), make(task, image_size=SIZE)
    actions = np.random.default_rng(1).uniform(-1, 1, (8, 20)).astype(np.float32)
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    for act in actions:
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
        assert ra == rb
    for key in oa:
        np.testing.assert_array_equal(oa[key], ob[key])
    oc, _ = b.reset(seed=4)
    assert not np.array_equal(oc["proprio"], a.reset(seed=3)[0]["proprio"])  # the seed matters
    a.close()
    b.close()


@pytest.mark.parametrize("task", TASKS)
def test_success_fires_past_threshold_only(task):
    env = make(task, image_size=0)
    thr = env.success_threshold
    for value, expect in ((0.8 * thr, False), (thr + 0.04, True)):
        env.reset(seed=0)
        if isinstance(env, ArticulatedTask):
            env.set_progress(value)
        else:
            env.set_yaw(min(value, np.pi - 0.02) if expect else value)
        _, reward, terminated, truncated, info = env.step(hold(env))
        assert info["is_success"] is expect, (task, value, info)
        assert terminated is expect and truncated is False
        if expect:
            assert reward > env.success_bonus / 2


def test_time_out_is_truncation_not_termination():
    env = make("bottle_cap", image_size=0, episode_steps=3)
    env.reset(seed=0)
    flags = [env.step(hold(env))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


def test_task_ids_and_gym_ids():
    for i, task in enumerate(TASKS):
        env = gym.make(GYM_IDS[task], image_size=0)
        obs, _ = env.reset(seed=0)
        assert obs["task_id"] == i
        env.close()
    assert all(objects(t, "train") and objects(t, "heldout") for t in TASKS)
    assert not set(objects("bottle_cap", "train")) & set(objects("bottle_cap", "heldout"))


class _Probe(TabletopReorient):
    """The tabletop scene with a tiny free sphere as the object, to poke each pad."""

    variants = (ObjectVariant("probe", "ellipsoid", (0.003, 0.003, 0.003), density=5e7),)  # heavy: firm contact
    settle_steps = 0


def test_touch_pads_follow_the_glove20_order():
    layout = load_layout("glove20")
    env = _Probe(image_size=0, reset_noise=0.0)
    env.reset(seed=0)
    m, d = env.model, env.data
    qadr = env._joint_qadr
    assert env.observation_space["tactile"].n == len(layout) == 20
    for i, sensor in enumerate(layout.sensors):
        site = m.site(f"hand/pad/{sensor.name}")
        # Probe: just inside the pad's surface on the site's -y side (palmar for fingers and palm).
        inward = site.size[1] - 0.002 - 0.0015
        local = np.array([0.0, -inward, 0.0])
        d.qpos[qadr:qadr + 3] = d.site_xpos[site.id] + d.site_xmat[site.id].reshape(3, 3) @ local
        d.qvel[:] = 0
        mujoco.mj_forward(m, d)
        force = d.sensordata[env._touch]
        fired = np.flatnonzero(force > layout.sim_force_threshold_n)
        assert fired.tolist() == [i], f"probing {sensor.name} fired {[layout.names[j] for j in fired]}"


def test_action_mapping_absolute_and_relative():
    env = make("lever", image_size=0)
    env.reset(seed=0)
    env.step(np.full(20, -1.0, np.float32))
    np.testing.assert_allclose(env.data.ctrl, env.model.actuator_ctrlrange[:, 0])
    # Out-of-range actions act as +-1: MuJoCo clamps each target to its range (no clip in step()).
    over, full = make("lever", image_size=0), make("lever", image_size=0)
    over.reset(seed=0), full.reset(seed=0)
    for _ in range(20):
        over.step(np.full(20, 2.5, np.float32)), full.step(np.ones(20, np.float32))
    np.testing.assert_allclose(over.data.qpos, full.data.qpos, rtol=0, atol=1e-9)
    np.testing.assert_allclose(over.data.actuator_force, full.data.actuator_force, rtol=0, atol=1e-6)
    assert np.abs(full.data.qpos - env.data.qpos).max() > 0.1  # +1 drove the hand somewhere else than -1
    rel = make("lever", image_size=0, action_mode="relative", relative_step=0.1)
    rel.reset(seed=0)
    before = rel.data.ctrl.copy()
    rel.step(np.ones(20, np.float32))
    span = np.diff(rel.model.actuator_ctrlrange, axis=1)[:, 0]
    np.testing.assert_allclose(rel.data.ctrl, np.minimum(before + 0.1 * span, rel.model.actuator_ctrlrange[:, 1]))
    assert rel.substeps * rel.model.opt.timestep == pytest.approx(1 / 60)


VISUAL = ("mat_rgba", "mat_texid", "light_dir", "light_diffuse", "cam_pos", "cam_quat", "headlight")
EXPECT = {
    "object_color": {"mat_rgba"},
    "object_texture": {"mat_texid"},
    "light": {"light_dir", "light_diffuse", "headlight"},
    "camera": {"cam_pos", "cam_quat"},
    "joint_noise": set(),
    "tactile_threshold": set(),
}


def _only(item: str) -> dict:
    cfg = {"enabled": True, "object_color": False, "object_texture": False, "light": False,
           "camera_pos_jitter": 0.0, "camera_rot_jitter": 0.0, "joint_pos_noise": 0.0, "joint_vel_noise": 0.0,
           "tactile_threshold": None}
    cfg.update({"object_color": {"object_color": True}, "object_texture": {"object_texture": True},
                "light": {"light": True}, "camera": {"camera_pos_jitter": 0.02, "camera_rot_jitter": 0.05},
                "joint_noise": {"joint_pos_noise": 0.01, "joint_vel_noise": 0.1},
                "tactile_threshold": {"tactile_threshold": (0.02, 0.05)}}[item])
    return cfg


def _visuals(model) -> dict[str, np.ndarray]:
    out = {k: getattr(model, k).copy() for k in VISUAL if k != "headlight"}
    h = model.vis.headlight
    out["headlight"] = np.concatenate([h.ambient, h.diffuse, h.specular])
    return out


def _rollout(env, seed=5, steps=4):
    obs, _ = env.reset(seed=seed)
    snapshot = _visuals(env.model)
    acts = np.random.default_rng(0).uniform(-1, 1, (steps, 20)).astype(np.float32)
    for a in acts:
        obs, *_ = env.step(a)
    return obs, snapshot, env.data.qpos.copy()


def _peak_joint_speed(env, steps: int = 240) -> tuple[float, float]:
    """Bang-bang actions (each actuator flips sign on its own phase): the fastest commanded target change
    and the fastest hand joint, in rad/s."""
    env.reset(seed=0)
    cmd, joint, prev = 0.0, 0.0, env.data.ctrl.copy()
    for t in range(steps):
        env.step(np.sign(np.sin(t / 6.0 + np.arange(20))).astype(np.float32))
        cmd = max(cmd, float(np.abs(env.data.ctrl - prev).max()) / env.control_dt)
        prev = env.data.ctrl.copy()
        joint = max(joint, float(np.abs(env.data.qvel[env._hand_dadr]).max()))
    return cmd, joint


def test_joint_speed_limit_holds_in_the_model():
    """max_joint_speed: the targets never move faster than the limit, so the joints follow at about that
    speed (the servo overshoots on the light thumb base: measured 1.42x absolute, 1.51x relative); without
    it a jump in the action moves targets at once and the joints twice as fast. Both action modes; a bad limit is one line."""
    from vtpolicy.envs.hand import SHADOW_JOINT_SPEED

    free_cmd, free_joint = _peak_joint_speed(make("bottle_cap", image_size=0))
    assert free_cmd > 10 * SHADOW_JOINT_SPEED and free_joint > 1.8 * SHADOW_JOINT_SPEED
    for mode in ("absolute", "relative"):
        env = make("bottle_cap", image_size=0, max_joint_speed=SHADOW_JOINT_SPEED, action_mode=mode, relative_step=0.5)
        cmd, joint = _peak_joint_speed(env)
        assert cmd <= SHADOW_JOINT_SPEED * (1 + 1e-9), mode
        assert cmd > 0.9 * SHADOW_JOINT_SPEED and joint < 1.6 * SHADOW_JOINT_SPEED, (mode, cmd, joint)
    with pytest.raises(ValueError, match="max_joint_speed must be a positive speed"):
        make("bottle_cap", image_size=0, max_joint_speed=0)


@pytest.mark.parametrize("item", list(EXPECT))
def test_randomisation_changes_what_it_should_and_nothing_else(item):
    plain_obs, plain_model, plain_qpos = _rollout(make("bottle_cap", image_size=SIZE))
    env = make("bottle_cap", image_size=SIZE, randomization=_only(item))
    obs, model, qpos = _rollout(env)
    changed = {k for k in VISUAL if not np.array_equal(model[k], plain_model[k])}
    assert changed == EXPECT[item]
    np.testing.assert_array_equal(qpos, plain_qpos)  # physics untouched
    np.testing.assert_array_equal(obs["state"], plain_obs["state"])
    np.testing.assert_array_equal(obs["tactile_force"], plain_obs["tactile_force"])
    assert np.array_equal(obs["image"], plain_obs["image"]) == (item in ("joint_noise", "tactile_threshold"))
    assert np.array_equal(obs["proprio"], plain_obs["proprio"]) == (item != "joint_noise")
    assert (env.tactile_threshold != 0.01) == (item == "tactile_threshold")
    again, model2, _ = _rollout(make("bottle_cap", image_size=SIZE, randomization=_only(item)))
    np.testing.assert_array_equal(again["image"], obs["image"])  # seeded
    assert all(np.array_equal(model[k], model2[k]) for k in VISUAL)
    env.reset(seed=5)  # the same seed again on the same env: nominal values were restored before the draw
    assert all(np.array_equal(v, model[k]) for k, v in _visuals(env.model).items())
    if item == "tactile_threshold":
        first = env.tactile_threshold
        env.reset(seed=6)
        assert 0.02 <= env.tactile_threshold <= 0.05 and env.tactile_threshold != first  # drawn per episode


def test_lighting_override_changes_the_lights_only():
    plain = make("bottle_cap", image_size=SIZE)
    plain_obs, plain_model, plain_qpos = _rollout(plain)
    env = make("bottle_cap", image_size=SIZE, lighting={"azimuth": 30.0, "elevation": 20.0, "intensity": 0.5})
    obs, model, qpos = _rollout(env)
    changed = {k for k in VISUAL if not np.array_equal(model[k], plain_model[k])}
    assert changed == {"light_dir", "light_diffuse", "headlight"}
    np.testing.assert_array_equal(qpos, plain_qpos)  # physics untouched
    for key in ("state", "tactile", "tactile_force", "proprio"):
        np.testing.assert_array_equal(obs[key], plain_obs[key])
    assert not np.array_equal(obs["image"], plain_obs["image"])
    # from azimuth 30 deg, 20 deg up: the light points the other way, downwards
    el, az = np.radians(20.0), np.radians(30.0)
    np.testing.assert_allclose(model["light_dir"][0], -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                                                  np.sin(el)]), atol=1e-6)
    np.testing.assert_allclose(model["light_diffuse"], plain_model["light_diffuse"] * 0.5, rtol=1e-6)
    np.testing.assert_allclose(model["headlight"], plain_model["headlight"] * 0.5, rtol=1e-6)
    # deterministic, also on top of randomisation (which still draws the rest: the object colour here)
    rnd = make("bottle_cap", image_size=SIZE, lighting={"azimuth": 30.0, "elevation": 20.0, "intensity": 0.5},
               randomization={"enabled": True})
    _, rnd_model, _ = _rollout(rnd)
    for key in ("light_dir", "light_diffuse", "headlight"):
        np.testing.assert_allclose(rnd_model[key], model[key], rtol=1e-6)
    assert not np.array_equal(rnd_model["mat_rgba"], model["mat_rgba"])
    only = make("bottle_cap", image_size=0, lighting={"intensity": 2.0})  # a key left out keeps the nominal value
    only.reset(seed=0)
    np.testing.assert_allclose(only.model.light_dir, plain_model["light_dir"], atol=1e-6)
    with pytest.raises(ValueError, match="unknown lighting keys: azimut"):
        make("bottle_cap", image_size=0, lighting={"azimut": 10.0})
    with pytest.raises(ValueError, match="elevation"):
        make("bottle_cap", image_size=0, lighting={"elevation": 120.0})


@pytest.mark.parametrize("task", TASKS)
def test_random_policy_never_succeeds(task):
    env = make(task, image_size=0)
    rng = np.random.default_rng(0)
    for seed in (0, 1, 2):
        env.reset(seed=seed)
        for _ in range(600):
            _, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, 20).astype(np.float32))
            assert not info["is_success"], (task, seed, info)
            if terminated or truncated:
                break
        assert truncated or terminated


def test_segmentation_labels_hand_and_object():
    env = make("tabletop_reorient", image_size=64)
    env.reset(seed=0)
    seg = env.render_segmentation()
    assert seg.shape == (64, 64) and seg.dtype == np.uint8
    assert {SEG_HAND, SEG_OBJECT} <= set(np.unique(seg).tolist())
    rgb = env.render_camera()  # segmentation mode is switched back off
    assert rgb.shape == (64, 64, 3) and len(np.unique(rgb.reshape(-1, 3), axis=0)) > 20


def test_vector_env_async():
    envs = make_vec("inhand_reorient", 2, image_size=SIZE)
    try:
        obs, _ = envs.reset(seed=0)
        assert obs["image"].shape == (2, SIZE, SIZE, 3) and obs["tactile"].shape == (2, 20)
        obs, reward, term, trunc, _ = envs.step(np.zeros((2, 20), np.float32))
        assert reward.shape == (2,) and obs["proprio"].shape == (2, 48)
        assert not np.array_equal(obs["state"][0], obs["state"][1])  # different objects per worker
    finally:
        envs.close()


def test_rendering_then_a_torch_optimizer_does_not_crash():
    """EGL (Mesa llvmpipe) then triton's LLVM (torch's first optimizer imports it) segfaulted the process."""
    import subprocess
    import sys

    code = ("from vtpolicy.envs import make\n"
            "e = make('lever', image_size=16); e.reset(seed=0); e.render_camera()\n"
            "import torch\ntorch.optim.Adam([torch.zeros(2, requires_grad=True)])\nprint('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "MUJOCO_GL": "egl"})
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-500:]
