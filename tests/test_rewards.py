"""The tasks' rewards and success: thresholds, progress paid only under contact, a tumble is not a turn, the
goal scale of a curriculum, the tabletop's upright term (real MuJoCo, few steps; the env loop itself is
tests/test_envs.py)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tests.test_envs import hold  # noqa: E402
from vtdata.layout import load_layout  # noqa: E402
from vtpolicy.envs import SEG_HAND, make  # noqa: E402
from vtpolicy.envs.tasks import FreeObjectTask, InHandReorient  # noqa: E402


def test_tactile_threshold_zero_is_zero():
    env = make("inhand_reorient", image_size=0, tactile_threshold=0.0)
    obs, _ = env.reset(seed=0)
    assert env.tactile_threshold == 0.0
    np.testing.assert_array_equal(obs["tactile"], (obs["tactile_force"] > 0.0).astype(np.int8))
    assert obs["tactile"].any()  # the object rests on the palm
    assert make("inhand_reorient", image_size=0).tactile_threshold == load_layout("glove20").sim_force_threshold_n


@pytest.mark.parametrize("task, kick, limit", [("bottle_cap", 50.0, 0.5), ("faucet", 50.0, 0.5), ("lever", 2.0, 0.05)])
def test_a_flicked_part_stops_well_short_of_success(task, kick, limit):
    """Give the part one impulse (a flick's joint velocity), hands off: damping and friction loss stop it,
    and the coasting earns no progress reward (progress pays only while the hand touches the part)."""
    env = make(task, image_size=0)
    env.reset(seed=0)
    m, d = env.model, env.data
    hand = env._geom_label == SEG_HAND
    m.geom_contype[hand] = m.geom_conaffinity[hand] = 0  # hands off: the hand cannot touch anything
    dof = m.jnt_dofadr[m.joint("object/joint").id]
    start = env._progress()
    d.qvel[dof] = kick
    for i in range(60):
        prev = env._progress_value
        _, reward, terminated, _, info = env.step(hold(env))
        assert info["touching"] is False and not terminated
        if i == 0:
            assert info["progress"] - prev > 0.01 and reward < 0  # it moved, and no reward for it
    travel = info["progress"] - start
    assert 0 < travel < limit < env.success_threshold, travel
    assert abs(d.qvel[dof]) < 1e-3  # at rest


def _expected_reward(env, info, gain: float, touched: bool) -> float:
    """The step's reward recomputed from the model: −reach + Δprogress when touching at the start (``touched``)
    or the end of the step or on a loss, + the success bonus, − the failure penalty (no upright term)."""
    tips = env.data.site_xpos[env._tips]
    reach = np.linalg.norm(tips - env.data.xpos[env._part], axis=1).mean()
    counts = info["touching"] or touched or gain < 0
    expect = -env.reach_weight * reach + (env.progress_weight * gain if counts else 0.0)
    expect += env.success_bonus if info["is_success"] else 0.0
    return expect - (env.fail_penalty if env._failed() else 0.0)


def test_progress_pays_while_touching():
    from vtpolicy.scripted import ScriptedHand

    env = make("bottle_cap", image_size=0)
    obs, info = env.reset(seed=0)
    assert info["touching"] is False  # the hand starts above the cap
    hand, paid, touched = ScriptedHand(env), 0, False
    for _ in range(300):
        prev = env._progress_value
        obs, reward, terminated, truncated, info = env.step(hand(obs))
        gain = info["progress"] - prev
        assert reward == pytest.approx(_expected_reward(env, info, gain, touched), abs=1e-9)
        touched = info["touching"]
        paid += info["touching"] and gain > 0
        if terminated or truncated:
            break
    assert paid > 10


def _quat(axis, angle: float) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, float) / np.linalg.norm(axis), angle)
    return q


def _then(*rotations) -> np.ndarray:
    """The rotation that applies ``rotations`` in order (world frame)."""
    out = np.array([1.0, 0, 0, 0])
    for r in rotations:
        q = np.zeros(4)
        mujoco.mju_mulQuat(q, r, out)
        out = q
    return out


def _pose(env: FreeObjectTask, q_rel) -> float:
    """Put the free object at rotation ``q_rel`` (world frame) from its start pose; its progress (no physics)."""
    a = env._joint_qadr
    env.data.qpos[a + 3:a + 7] = _then(np.array(env._q0), q_rel)
    mujoco.mj_forward(env.model, env.data)
    return env._progress()


X, Z = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)


def test_a_tumble_is_not_a_turn():
    """Rotation is the twist about world z since the start; a tumble (tilt) is never taken for a turn."""
    table = make("tabletop_reorient", image_size=0)
    table.reset(seed=0)
    assert _pose(table, _quat((0, 1, 0), np.pi)) < 0.01 and table.tilt > 3.0  # upside down: Euler yaw reads pi
    assert not table._is_success(table._progress())
    assert table._is_success(_pose(table, _quat(Z, np.pi - 0.05))) and table.tilt < 1e-6
    # the yaw is there, but tilted by 0.6 rad: not the goal pose
    assert not table._is_success(_pose(table, _then(_quat(X, 0.6), _quat(Z, np.pi - 0.05))))
    # nor tossed through it in the air, nor spun through it on the table
    a, d = table._joint_qadr, table.data
    d.qpos[a + 2] += 0.05
    assert not table._is_success(_pose(table, _quat(Z, np.pi - 0.05))) and not table.on_table()
    d.qpos[a + 2] -= 0.05
    d.qvel[table.model.jnt_dofadr[table.model.joint("object/joint").id] + 5] = 5.0  # spinning about z
    assert not table._is_success(_pose(table, _quat(Z, np.pi - 0.05))) and table.on_table()

    hand = make("inhand_reorient", image_size=0)
    assert isinstance(hand, InHandReorient)
    hand.reset(seed=0)
    # rocking: turn 0.3 rad upright, tip by 0.8 rad and turn back while tipped, ten times -- no net turn
    for _ in range(10):
        for yaw in np.linspace(0, 0.3, 4):
            _pose(hand, _quat(Z, yaw))
        for tilt in np.linspace(0, 0.8, 4):
            _pose(hand, _then(_quat(Z, 0.3), _quat(X, tilt)))
        for yaw in np.linspace(0.3, 0, 4):
            _pose(hand, _then(_quat(Z, yaw), _quat(X, 0.8)))
        for tilt in np.linspace(0.8, 0, 4):
            progress = _pose(hand, _quat(X, tilt))
    assert progress < 1e-6 and hand.upright
    # a pure tumble (over a horizontal axis and back) is no turn
    for tilt in np.linspace(0, 1.2, 8):
        progress = _pose(hand, _quat((1.0, 1.0, 0.0), tilt))
    assert progress < 1e-6
    # tumbled past pi/2, back upright, then turned: nothing counts after a tumble
    for tilt in np.linspace(0, 1.8, 8).tolist() + np.linspace(1.8, 0, 8).tolist():
        _pose(hand, _quat(X, tilt))
    for yaw in np.linspace(0, 3.5, 15):
        progress = _pose(hand, _quat(Z, yaw))
    assert progress < 1e-6 and hand.upright
    hand._touching = True
    assert not hand._is_success(progress)
    # the same yaw turned in steps counts (also while tilted, if it ends upright); success needs contact
    hand.reset(seed=0)
    for yaw in np.linspace(0, 3.5, 15):
        progress = _pose(hand, _then(_quat(X, 0.3 * np.sin(yaw)), _quat(Z, yaw)))
    assert progress == pytest.approx(3.5, abs=0.05) and hand.upright
    hand._touching = True
    assert hand._is_success(progress)
    hand._touching = False
    assert not hand._is_success(progress)


def test_goal_scale_moves_success_and_the_tabletop_target():
    """A training curriculum's goal scale: success at that fraction of the goal; the tabletop's progress
    reward pays the approach to it, so turning past it costs. Scales outside (0, 1] raise."""
    env = make("tabletop_reorient", image_size=0)
    for scale, yaw, expect in ((0.5, np.pi / 2, True), (0.5, np.pi - 0.02, False), (1.0, np.pi / 2, False)):
        env.reset(seed=0)
        env.set_goal_scale(scale)
        env.set_yaw(yaw)
        assert env.step(hold(env))[4]["is_success"] is expect, (scale, yaw)
    env.reset(seed=0)
    env.set_goal_scale(0.5)
    assert env._potential(np.pi / 2) > env._potential(np.pi / 2 + 0.5)  # past the goal is worse
    cap = make("bottle_cap", image_size=0)
    cap.reset(seed=0)
    cap.set_goal_scale(0.5)
    cap.set_progress(3.1)
    assert cap.step(hold(cap))[4]["is_success"] is True
    for bad in (0.0, 1.5, -0.2):
        with pytest.raises(ValueError, match="goal scale must be within"):
            cap.set_goal_scale(bad)


def test_tabletop_reward_has_the_upright_term():
    """reward = −reach + gated Δprogress − tilt_weight × Δtilt (+ bonus): a tilted object costs, and the
    term's sum over an episode is minus the final tilt."""
    from vtpolicy.scripted import ScriptedHand

    env = make("tabletop_reorient", image_size=0)
    obs, info = env.reset(seed=0)
    hand, touched, tilt_prev, shaped, moved = ScriptedHand(env), info["touching"], 0.0, 0.0, 0.0
    assert env.tilt_weight > 0
    for _ in range(120):
        prev = env._progress_value
        obs, reward, terminated, truncated, info = env.step(hand(obs))
        term = -env.tilt_weight * (env.tilt - tilt_prev)
        shaped, tilt_prev, moved = shaped + term, env.tilt, max(moved, abs(term))
        expect = _expected_reward(env, info, info["progress"] - prev, touched) + term
        assert reward == pytest.approx(expect, abs=1e-9)
        touched = info["touching"]
        if terminated or truncated:
            break
    assert moved > 1e-4 and shaped == pytest.approx(-env.tilt_weight * env.tilt, abs=1e-9)
