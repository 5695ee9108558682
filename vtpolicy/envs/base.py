"""The one task base class: the env loop (reset, step, observations, reward hooks) over the composed model.

A task is a scene in ``assets/scenes/`` plus a small subclass (``vtpolicy.envs.tasks``) that adds its
procedural object, says how far the task has progressed and when it has succeeded. Here, once: mapping
actions to actuator targets at 60 Hz, reading the 20 touch pads as one vector, the observation dict,
the shaped reward and gymnasium's terminated/truncated semantics. Beside it: the options
(``vtpolicy.envs.config``), composing the hand and camera into the scene (``vtpolicy.envs.scene``), the
camera's images (``vtpolicy.envs.camera``) and randomisation and lighting (``vtpolicy.envs.randomization``).

The hot path (``step``, ``_observation``, ``touching``) reads views bound once in ``_bind_views`` and
indices built in ``_index_model``; they stay beside each other here to keep that contract visible.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from vtdata.labels import LABEL_BACKGROUND, LABEL_HAND, LABEL_OBJECT
from vtdata.layout import load_layout
from vtdata.tasks import task_info, task_names
from vtpolicy.envs.assets import asset_path
from vtpolicy.envs.camera import EgoCamera
from vtpolicy.envs.config import EnvConfig
from vtpolicy.envs.hand import HAND_PREFIX, MOUNT
from vtpolicy.envs.objects import ObjectVariant, select
from vtpolicy.envs.randomization import SceneRandomizer
from vtpolicy.envs.scene import CAMERA, add_camera, attach_hand, set_options
from vtpolicy.envs.spaces import action_space, observation_space

TASK_ORDER: tuple[str, ...] = tuple(task_names())
"""Task names from ``schemas/tasks.json``; a task's index is its ``task_id`` (the unified policy's one-hot position)."""
SEG_BACKGROUND, SEG_HAND, SEG_OBJECT = LABEL_BACKGROUND, LABEL_HAND, LABEL_OBJECT
"""Segmentation labels (``schemas/segmentation.json``): what :meth:`DexTaskEnv.render_segmentation` returns per pixel."""
OBJECT_ROOT = "object"
"""Every scene's object (fixture and moving part) is the world child body of this name."""
OBJECT_PART = "object/part"
"""The moving part whose pose is the task state (the object itself for free-object tasks)."""
FINGERTIPS = ("ff", "mf", "rf", "lf", "th")


class DexTaskEnv(gym.Env):
    """A Shadow Hand task with egocentric camera and the glove's 20 touch pads (gymnasium API).

    Observations (a dict): ``image`` (H×W×3 uint8, when ``image_size > 0``; never clipped or scaled),
    ``tactile`` (20 binary, layout order), ``tactile_force`` (20 float, N), ``proprio`` (24 joint
    positions then 24 velocities, with optional noise), ``task_id`` and the privileged ``state``
    (part position 3, quaternion 4, linear and angular velocity 6, task progress 1) for state experts.

    Reward (shaped, per step): ``progress_weight × Δprogress`` (a gain counts only when a hand geom
    touches the part at the start or the end of the step -- a flicked part earns nothing while it
    coasts; a loss counts always, so the progress reward of an episode never exceeds its net progress
    and letting go and pushing back cannot farm it) ``− reach_weight × mean fingertip distance to the
    part + success_bonus on success − fail_penalty on failure``; each task defines progress and
    success (a physical test of the object, never of the reward). Success terminates
    (``terminate_on_success``); failure (a dropped object) terminates; running out of steps truncates
    -- it is a time-out, never a terminal state. ``info``: ``is_success``, ``progress``, ``touching`` (a
    hand geom in contact with the part this step), ``part_speed`` and ``hand_speed`` (:meth:`part_speed`).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 60}

    # -- what a task class sets --------------------------------------------------------------------
    name: ClassVar[str]
    scene: ClassVar[str]
    success_threshold: ClassVar[float]
    variants: ClassVar[tuple[ObjectVariant, ...]]
    palm_up: ClassVar[bool] = False
    palm_pos: ClassVar[tuple[float, float, float]] = (0.0, 0.0, 0.15)
    camera_pos: ClassVar[tuple[float, float, float]] = (0.0, 0.3, 0.42)
    camera_target: ClassVar[tuple[float, float, float]] = (0.0, -0.08, 0.05)
    part_body: ClassVar[str] = OBJECT_PART
    """The body whose pose is the task state and the reach target."""
    hand_qpos0: ClassVar[dict[str, float]] = {}
    """Initial joint positions by short name (``FFJ2``); others start at 0 (clipped to their range)."""
    settle_steps: ClassVar[int] = 0
    """Physics steps run at reset with the hand holding its pose (lets a dropped object come to rest)."""
    progress_weight: ClassVar[float] = 1.0
    reach_weight: ClassVar[float] = 0.1
    success_bonus: ClassVar[float] = 10.0
    fail_penalty: ClassVar[float] = 10.0
    tilt_weight: ClassVar[float] = 0.0
    """Upright term (free objects): ``− tilt_weight × Δtilt`` per step (rad), a potential-based shaping whose
    sum over an episode is ``− tilt_weight ×`` the final tilt, so it guides without being farmable."""

    def __init__(self, config: EnvConfig | dict | None = None, render_mode: str | None = None,
                 **overrides: Any) -> None:
        self.config = EnvConfig.build(config, **overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.layout = load_layout("glove20")
        self.task_id = TASK_ORDER.index(self.name)
        self.variant = select(self.variants, self.config.object, self.config.split)
        self.model = self._compile()
        self.model.vis.quality.offsamples = 0
        self.data = mujoco.MjData(self.model)
        self._index_model()
        self._bind_views()
        self._randomizer = SceneRandomizer(self.model, object_mat=self._object_mat, object_textures=self._object_textures,
                                           scene_lights=self._scene_lights, camera=self._camera)
        self.action_space = action_space(self.model.nu)
        self.observation_space = observation_space(self.config.image_size, len(self.layout), len(self._hand_joints),
                                                   len(TASK_ORDER))
        self._ego = EgoCamera(self.model, self._camera, self.config.image_size or self.config.render_size,
                              self._geom_label)
        self._threshold = self._configured_threshold()
        self._episode_steps = self.config.episode_steps or task_info(self.name).episode_steps
        self._dr_rng = np.random.default_rng(0)
        self._pos_noise = self._vel_noise = 0.0
        self._elapsed = 0
        self._progress_value = 0.0
        self._touching = False
        self._target = self._ctrl_mid.copy()
        self._absolute = self.config.action_mode == "absolute"
        self._rel_scale = self.config.relative_step * 2.0 * self._ctrl_half
        self._speed_step = None if self.config.max_joint_speed is None else self.config.max_joint_speed * self.control_dt
        self._command = self._target.copy()
        self._goal_scale = 1.0
        self.last_substep_forces: np.ndarray | None = None

    def _bind_views(self) -> None:
        """Views of the MjData rows read every step (its buffers never move): an attribute lookup and
        an index per read were a third of the step's own cost."""
        d, p = self.data, self._part
        self._site_xpos, self._part_xpos = d.site_xpos, d.xpos[p]
        self._part_xquat, self._part_cvel = d.xquat[p], d.cvel[p]
        self._touch_force = d.sensordata[self._touch]
        self._qpos, self._qvel = d.qpos[self._hand_qadr], d.qvel[self._hand_dadr]  # views when the index is a slice
        self._qpos_view = isinstance(self._hand_qadr, slice)
        self._qvel_view = isinstance(self._hand_dadr, slice)
        self._touch_view = isinstance(self._touch, slice)

    # -- model composition -------------------------------------------------------------------------
    def _build_object(self, spec: mujoco.MjSpec, variant: ObjectVariant) -> None:
        """Add the task's procedural object to the scene spec (subclasses)."""
        raise NotImplementedError

    def _compile(self) -> mujoco.MjModel:
        scene = mujoco.MjSpec.from_file(str(asset_path("scenes", self.scene)))
        self._build_object(scene, self.variant)
        add_camera(scene, self.camera_pos, self.camera_target)
        attach_hand(scene, self.palm_pos, self.palm_up)
        c = self.config
        self._substeps = set_options(scene, c.control_hz, c.physics_timestep, c.image_size, c.render_size)
        return scene.compile()

    def _index_model(self) -> None:
        """Look everything up by name once, as index arrays (slices where contiguous) for vector reads."""
        m = self.model
        jt = mujoco.mjtJoint
        hand_prefix = HAND_PREFIX + "robot0:"
        self._hand_joints = [m.joint(i).name for i in range(m.njnt) if m.joint(i).name.startswith(hand_prefix)]
        jid = np.array([m.joint(n).id for n in self._hand_joints])
        if np.any(m.jnt_type[jid] != jt.mjJNT_HINGE):
            raise ValueError("expected hinge joints only in the hand")
        self._hand_qadr = _as_index(m.jnt_qposadr[jid])
        self._hand_dadr = _as_index(m.jnt_dofadr[jid])
        self._hand_range = m.jnt_range[jid].copy()
        self.joint_names = [n[len(hand_prefix):] for n in self._hand_joints]
        act_joint = m.actuator_trnid[:, 0]
        self._act_qadr = m.jnt_qposadr[act_joint]
        if not m.actuator_ctrllimited.all():
            raise ValueError("every hand actuator must be ctrllimited: step() relies on MuJoCo's clamping")
        lo, hi = m.actuator_ctrlrange[:, 0].copy(), m.actuator_ctrlrange[:, 1].copy()
        self._ctrl_lo, self._ctrl_hi = lo, hi
        self._ctrl_mid, self._ctrl_half = (lo + hi) / 2, (hi - lo) / 2
        self.actuator_names = [m.actuator(i).name[len(hand_prefix):] for i in range(m.nu)]
        touch = [m.sensor(f"{HAND_PREFIX}touch/{s.name}") for s in self.layout.sensors]
        self._touch = _as_index(np.array([m.sensor_adr[s.id] for s in touch]))
        self._tips = np.array([m.site(f"{hand_prefix}S_{f}tip").id for f in FINGERTIPS])
        self._part = m.body(self.part_body).id
        part_bodies = np.zeros(m.nbody, bool)  # the part body and its descendants (bodies come after parents)
        part_bodies[self._part] = True
        for b in range(self._part + 1, m.nbody):
            part_bodies[b] = part_bodies[m.body_parentid[b]]
        root, mount = m.body(OBJECT_ROOT).id, m.body(HAND_PREFIX + MOUNT).id
        roots = m.body_rootid[m.geom_bodyid]
        self._geom_label = np.where(roots == mount, SEG_HAND, np.where(roots == root, SEG_OBJECT, SEG_BACKGROUND))
        self._geom_label = self._geom_label.astype(np.uint8)
        hand_geom, part_geom = self._geom_label == SEG_HAND, part_bodies[m.geom_bodyid]
        self._touch_pair = (hand_geom[:, None] & part_geom[None, :]) | (part_geom[:, None] & hand_geom[None, :])
        """``[g1, g2]``: geoms g1 and g2 are a hand geom and a part geom (either order), for :meth:`touching`."""
        self._object_mat = m.material("object").id
        self._object_textures = np.array([i for i in range(m.ntex) if m.texture(i).name.startswith("obj_tex")])
        self._scene_lights = np.arange(m.nlight)
        self._camera = m.camera(CAMERA).id
        self._init_qpos = np.zeros(len(self._hand_joints))
        for i, name in enumerate(self.joint_names):
            self._init_qpos[i] = self.hand_qpos0.get(name, 0.0)
        self._index_task()

    def _index_task(self) -> None:
        """Look up task-specific model elements by name (subclasses)."""

    # -- task hooks --------------------------------------------------------------------------------
    def _reset_object(self, rng: np.random.Generator) -> None:
        """Place the object at reset (default: the articulated joint stays at 0)."""

    def _start_episode(self) -> None:
        """Called after reset settled the scene (free-object tasks record their reference pose)."""

    def _progress(self) -> float:
        """Task progress in the success threshold's units (joint angle, displacement, yaw)."""
        raise NotImplementedError

    def _failed(self) -> bool:
        return False

    def part_speed(self) -> float:
        """How fast the part moves now: its angular speed (rad/s; articulated tasks: its joint's speed, rad/s
        or m/s for a slide). In ``info`` of every step, with ``hand_speed`` (the fastest hand joint, rad/s)."""
        w = self._part_cvel[:3].tolist()
        return math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])

    def _is_success(self, progress: float) -> bool:
        """Called after :meth:`_progress`; ``self._touching`` holds this step's hand-part contact."""
        return progress > self.success_threshold * self._goal_scale

    def _potential(self, progress: float) -> float:
        """What the progress reward pays the change of (default: the progress itself)."""
        return progress

    def _shaping(self) -> float:
        """Further shaped reward of this step (subclasses; called after :meth:`_progress`)."""
        return 0.0

    # -- training curriculum -----------------------------------------------------------------------
    @property
    def goal_scale(self) -> float:
        """The fraction of the task's goal that counts as success (1: the task as specified)."""
        return self._goal_scale

    def set_goal_scale(self, scale: float) -> None:
        """Make success (and the progress reward's target) ``scale`` × the task's goal, for a training
        curriculum (``vtpolicy train-expert --goal-curriculum``). Never part of an env config: evaluation
        always runs the full goal."""
        scale = float(scale)
        if not 0.0 < scale <= 1.0:
            raise ValueError(f"goal scale must be within (0, 1], got {scale}")
        self._goal_scale = scale

    def touching(self) -> bool:
        """Whether any hand geom is in contact with a geom of the part (its body or descendants) now.

        One lookup of the active contacts' geom pairs in a precomputed boolean pair mask (no loop, no
        numpy min/max: see DEVELOPERS.md)."""
        c = self.data.contact
        return bool(np.count_nonzero(self._touch_pair[c.geom1, c.geom2]))

    # -- gymnasium API -----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        # Separate stream for randomisation: drawn always, so switching it never shifts the physics draws.
        self._dr_rng = np.random.default_rng(int(self.np_random.integers(2**63)))
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        noise = self.np_random.uniform(-1.0, 1.0, len(self._hand_joints)) * self.config.reset_noise
        d.qpos[self._hand_qadr] = np.clip(self._init_qpos + noise, self._hand_range[:, 0], self._hand_range[:, 1])
        self._reset_object(self.np_random)
        self._target = np.clip(d.qpos[self._act_qadr], self._ctrl_lo, self._ctrl_hi)
        d.ctrl[:] = self._target
        self._command = self._target.copy()
        mujoco.mj_forward(m, d)
        if self.settle_steps:
            mujoco.mj_step(m, d, nstep=self.settle_steps)
            d.time = 0.0
        self._randomize()
        mujoco.mj_forward(m, d)
        self._elapsed = 0
        self._start_episode()
        self._touching = self.touching()
        self._progress_value = self._progress()
        self.last_substep_forces = None
        return self._observation(), {"is_success": False, "progress": self._progress_value, "touching": self._touching}

    def step(self, action):
        m, d = self.model, self.data
        if self._absolute:
            # No clip here: every actuator is ctrllimited (checked in _index_model), so MuJoCo clamps the
            # target to its range -- the same as clipping the action to [-1, 1]. numpy's AVX-512 min/max
            # kernels slowed the physics that follows by ~8 us each (measured: 4 % of a lever step).
            np.multiply(action, self._ctrl_half, out=self._target)
            self._target += self._ctrl_mid
        else:
            self._target += np.clip(action, -1.0, 1.0) * self._rel_scale
            np.clip(self._target, self._ctrl_lo, self._ctrl_hi, out=self._target)
        if self._speed_step is not None:  # the command moves towards the target at the speed limit
            goal = np.clip(self._target, self._ctrl_lo, self._ctrl_hi)
            self._command += np.clip(goal - self._command, -self._speed_step, self._speed_step)
            if not self._absolute:
                self._target[:] = self._command
            d.ctrl[:] = self._command
        else:
            d.ctrl[:] = self._target
        if self.config.record_substeps:
            forces = np.empty((self._substeps, len(self.layout)), np.float32)
            for i in range(self._substeps):
                mujoco.mj_step(m, d)
                forces[i] = d.sensordata[self._touch]
            self.last_substep_forces = forces
        else:
            mujoco.mj_step(m, d, nstep=self._substeps)
        self._elapsed += 1
        touched = self._touching  # at the start of this step
        self._touching = touching = self.touching()
        prev, progress = self._progress_value, self._progress()
        self._progress_value = progress
        success, failed = self._is_success(progress), self._failed()
        centre = self._part_xpos.tolist()  # five distances: plain floats beat six numpy calls here
        reach = sum(math.dist(tip, centre) for tip in self._site_xpos[self._tips].tolist()) / len(FINGERTIPS)
        reward = -self.reach_weight * reach
        gain = self._potential(progress) - self._potential(prev)
        if touching or touched or gain < 0.0:  # progress pays only under the hand; a loss costs always
            reward += self.progress_weight * gain
        reward += self._shaping()
        if success:
            reward += self.success_bonus
        if failed:
            reward -= self.fail_penalty
        terminated = (success and self.config.terminate_on_success) or failed
        truncated = not terminated and self._elapsed >= self._episode_steps
        qvel = (self._qvel if self._qvel_view else d.qvel[self._hand_dadr]).tolist()  # no numpy max: see above
        info = {"is_success": success, "progress": progress, "touching": touching, "part_speed": self.part_speed(),
                "hand_speed": max(max(qvel), -min(qvel))}
        return self._observation(), reward, terminated, truncated, info

    def _observation(self) -> dict[str, Any]:
        d = self.data
        force = (self._touch_force if self._touch_view else d.sensordata[self._touch]).astype(np.float32)
        qpos = self._qpos if self._qpos_view else d.qpos[self._hand_qadr]
        qvel = self._qvel if self._qvel_view else d.qvel[self._hand_dadr]
        if self._pos_noise:
            qpos = qpos + self._dr_rng.normal(0.0, self._pos_noise, qpos.shape)
        if self._vel_noise:
            qvel = qvel + self._dr_rng.normal(0.0, self._vel_noise, qvel.shape)
        proprio = np.concatenate([qpos, qvel], dtype=np.float32)
        cvel = self._part_cvel
        state = np.concatenate([self._part_xpos, self._part_xquat, cvel[3:], cvel[:3], (self._progress_value,)],
                               dtype=np.float32)
        obs = {}
        if self.config.image_size:
            obs["image"] = self.render_camera()
        obs["tactile"] = (force > self._threshold).view(np.int8)
        obs["tactile_force"] = force
        obs["proprio"] = proprio
        obs["task_id"] = self.task_id
        obs["state"] = state
        return obs

    # -- rendering ---------------------------------------------------------------------------------
    def render_camera(self) -> np.ndarray:
        """The egocentric RGB image (H×W×3 uint8) of the current state."""
        return self._ego.rgb(self.data)

    def render_segmentation(self) -> np.ndarray:
        """Per-pixel labels (H×W uint8): 0 background, 1 hand, 2 object (MuJoCo segmentation rendering)."""
        return self._ego.segmentation(self.data)

    def render(self):
        if self.render_mode == "rgb_array":
            return self.render_camera()
        return None

    def close(self) -> None:
        self._ego.close()

    # -- randomisation -----------------------------------------------------------------------------
    def _configured_threshold(self) -> float:
        t = self.config.tactile_threshold
        return float(self.layout.sim_force_threshold_n if t is None else t)

    def _randomize(self) -> None:
        """This episode's randomisation and lighting (:class:`~vtpolicy.envs.randomization.SceneRandomizer`)."""
        draw = self._randomizer.reset(self.config.randomization, self.config.lighting, self._dr_rng)
        self._pos_noise, self._vel_noise = draw.joint_pos_noise, draw.joint_vel_noise
        t = draw.tactile_threshold
        self._threshold = self._configured_threshold() if t is None else t

    @property
    def tactile_threshold(self) -> float:
        """This episode's binary contact threshold (N)."""
        return self._threshold

    def camera_matrix(self) -> np.ndarray:
        """Pinhole intrinsics K (3×3) of the egocentric camera at the rendered image size."""
        return self._ego.matrix()

    @property
    def substeps(self) -> int:
        return self._substeps

    @property
    def control_dt(self) -> float:
        return self._substeps * self.model.opt.timestep


def _as_index(idx: np.ndarray) -> slice | np.ndarray:
    """A slice when ``idx`` is contiguous (cheaper reads), else the array itself."""
    idx = np.asarray(idx)
    if len(idx) and np.all(np.diff(idx) == 1):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx
