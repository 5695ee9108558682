"""The five tasks: small classes on :class:`~vtpolicy.envs.base.DexTaskEnv`.

Success criteria and episode lengths follow the design table (VTDexManip; 600 steps for every task).
Articulated tasks measure progress on the part's joint (signed: the joint's positive direction is the
task's direction); the joints resist like real parts (damping and friction loss in the scene files: a
released cap, handle or lever stops within a few degrees or millimetres, so turning takes sustained
contact). Free-object tasks measure the object's rotation about the world vertical relative to where the
episode started, by a swing-twist decomposition (:func:`twist_tilt`), so that a tumble is not a turn.
"""

from __future__ import annotations

import math
from typing import ClassVar

import mujoco
import numpy as np

from vtpolicy.envs.base import OBJECT_PART, OBJECT_ROOT, DexTaskEnv
from vtpolicy.envs.objects import ObjectVariant as V
from vtpolicy.envs.objects import add_shape


class ArticulatedTask(DexTaskEnv):
    """A part on a joint (``object/joint``) of a fixed fixture; progress = the joint position."""

    part_base_z: ClassVar[float] = 0.0
    """Height in the part's frame on which the procedural shape rests."""

    def _build_object(self, spec: mujoco.MjSpec, variant: V) -> None:
        add_shape(spec.body(OBJECT_PART), variant, base_z=self.part_base_z)

    def _index_task(self) -> None:
        joint = self.model.joint("object/joint").id
        self._joint_qadr = int(self.model.jnt_qposadr[joint])
        self._joint_dadr = int(self.model.jnt_dofadr[joint])

    def _progress(self) -> float:
        return float(self.data.qpos[self._joint_qadr])

    def part_speed(self) -> float:
        return abs(float(self.data.qvel[self._joint_dadr]))

    def set_progress(self, value: float) -> None:
        """Put the part at ``value`` along its joint (tests, demonstrations of success)."""
        self.data.qpos[self._joint_qadr] = value
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)


def wrap(angle: float) -> float:
    """An angle wrapped into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def twist_tilt(q, q0_conj) -> tuple[float, float]:
    """Swing-twist decomposition of the rotation from the start pose to ``q`` (both unit (w, x, y, z)).

    ``q_rel = q ⊗ q0⁻¹`` (world frame) is split as ``swing ⊗ twist`` with the twist about world z: the
    twist angle is ``2 atan2(z_rel, w_rel)`` (wrapped to [-π, π)); the swing is the tilt, the angle
    between the object's start "up" axis, rotated by ``q_rel``, and world z (``cos tilt = 1 − 2(x² + y²)``).
    Returns (twist, cos tilt); plain floats (a handful of multiplications, no numpy call).
    """
    w, x, y, z = q
    a, b, c, d = q0_conj
    rw = w * a - x * b - y * c - z * d
    rx = w * b + x * a + y * d - z * c
    ry = w * c - x * d + y * a + z * b
    rz = w * d + x * c - y * b + z * a
    return wrap(2.0 * math.atan2(rz, rw)), 1.0 - 2.0 * (rx * rx + ry * ry)


class FreeObjectTask(DexTaskEnv):
    """A free object; progress is derived from its twist (rotation about world z) since the episode start.

    The object's rotation relative to its pose at the start of the episode (after settling) is split by
    :func:`twist_tilt` into a twist about the world vertical and a tilt (the swing). The object is
    *upright* while the tilt is below ``max_tilt``; a tumble tilts it, so it is never taken for a turn.
    """

    part_body: ClassVar[str] = OBJECT_ROOT
    object_xy: ClassVar[tuple[float, float]] = (0.0, -0.09)
    drop_height: ClassVar[float] = 0.0
    """Height of the object's base above ``support_z`` at reset."""
    support_z: ClassVar[float] = 0.0
    yaw_noise: ClassVar[float] = 0.3
    max_drift: ClassVar[float] = 0.25
    """Failure: the object ends up further than this (m) from where it started."""
    max_tilt: ClassVar[float] = 0.5
    """Upright: tilt from the start pose below this (rad); success requires it."""

    def _build_object(self, spec: mujoco.MjSpec, variant: V) -> None:
        body = spec.worldbody.add_body(name=OBJECT_ROOT)
        body.add_freejoint(name="object/joint")
        self._object_height = add_shape(body, variant, base_z=-0.5 * self._height_of(variant))

    @staticmethod
    def _height_of(variant: V) -> float:
        probe = mujoco.MjSpec()
        return add_shape(probe.worldbody.add_body(), variant)

    def _index_task(self) -> None:
        self._joint_qadr = int(self.model.jnt_qposadr[self.model.joint("object/joint").id])
        self._cos_max_tilt = math.cos(self.max_tilt)

    def _reset_object(self, rng: np.random.Generator) -> None:
        a = self._joint_qadr
        z = self.support_z + self.drop_height + self._object_height / 2
        self.data.qpos[a:a + 3] = (*self.object_xy, z)
        yaw = rng.uniform(-self.yaw_noise, self.yaw_noise)
        self.data.qpos[a + 3:a + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))

    def _start_episode(self) -> None:
        w, x, y, z = self.data.xquat[self._part].tolist()
        self._q0 = (w, x, y, z)
        self._q0_conj = (w, -x, -y, -z)
        self._start_pos = self.data.xpos[self._part].copy()
        self._twist = self._twist_prev = 0.0
        self._cos_tilt = 1.0
        self._tilt_prev = 0.0
        self._turned = 0.0

    def _measure(self) -> None:
        """This step's twist and tilt (call once per step, from :meth:`_progress`)."""
        self._twist, self._cos_tilt = twist_tilt(self._part_xquat.tolist(), self._q0_conj)

    @property
    def tilt(self) -> float:
        """The object's tilt from its start pose (rad), as of the last step."""
        return math.acos(max(-1.0, min(1.0, self._cos_tilt)))

    @property
    def upright(self) -> bool:
        return self._cos_tilt > self._cos_max_tilt

    def _shaping(self) -> float:
        if not self.tilt_weight:
            return 0.0
        tilt = self.tilt
        change, self._tilt_prev = tilt - self._tilt_prev, tilt
        return -self.tilt_weight * change

    def _failed(self) -> bool:
        d = self.data.xpos[self._part] - self._start_pos
        return bool(d[0] * d[0] + d[1] * d[1] + d[2] * d[2] > self.max_drift * self.max_drift)

    def set_yaw(self, yaw: float) -> None:
        """Turn the object to ``yaw`` (rad) about world z relative to the episode start (tests)."""
        a = self._joint_qadr
        dq = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
        q = np.zeros(4)
        mujoco.mju_mulQuat(q, dq, np.array(self._q0))
        self.data.qpos[a + 3:a + 7] = q
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)


_PALM_DOWN_GRASP = {"WRJ0": 0.0, "FFJ2": 0.2, "MFJ2": 0.2, "RFJ2": 0.2, "LFJ2": 0.2, "THJ4": 0.6, "THJ3": 0.3}
_CRADLE = {"FFJ2": 0.25, "MFJ2": 0.25, "RFJ2": 0.25, "LFJ2": 0.25, "THJ4": 0.8, "THJ3": 0.4}


class BottleCap(ArticulatedTask):
    """Bottle cap turning: rotate the cap on its hinge by more than 6 rad (600 steps).

    The hinge has damping and friction loss (``bottle_cap.xml``): a flicked cap stops within a few
    tenths of a radian, so 6 rad take many re-grasps. Success: hinge angle > 6 rad.
    Reward per step: ``1 × Δangle`` (rad; a gain counts only when a hand geom touches the cap at the
    start or the end of the step, a loss always) ``− 0.1 × mean fingertip distance to the cap`` (m)
    ``+ 10`` on success.
    """

    name = "bottle_cap"
    scene = "bottle_cap.xml"
    success_threshold = 6.0
    palm_pos = (0.0, -0.03, 0.19)
    camera_pos = (0.14, 0.16, 0.42)
    camera_target = (0.0, -0.1, 0.1)
    hand_qpos0 = _PALM_DOWN_GRASP
    variants = (
        V("cap_r22", "cylinder", (0.022, 0.02)),
        V("cap_r28", "cylinder", (0.028, 0.022)),
        V("cap_knurl_r25", "knurled", (0.025, 0.02, 12)),
        V("cap_r32", "cylinder", (0.032, 0.018)),
        V("cap_knurl_r30", "knurled", (0.03, 0.024, 16), "heldout"),
        V("cap_r19_tall", "cylinder", (0.019, 0.026), "heldout"),
    )


class Faucet(ArticulatedTask):
    """Faucet screwing: turn the handle on its vertical hinge by more than 6 rad (600 steps).

    The hinge has damping and friction loss (``faucet.xml``): a pushed handle stops when let go.
    Success: hinge angle > 6 rad.
    Reward per step: ``1 × Δangle`` (rad; a gain counts only when a hand geom touches the handle at the
    start or the end of the step, a loss always) ``− 0.1 × mean fingertip distance to the handle`` (m)
    ``+ 10`` on success.
    """

    name = "faucet"
    scene = "faucet.xml"
    success_threshold = 6.0
    part_base_z = 0.006
    palm_pos = (0.0, -0.03, 0.17)
    camera_pos = (0.14, 0.16, 0.4)
    camera_target = (0.0, -0.1, 0.08)
    hand_qpos0 = _PALM_DOWN_GRASP
    variants = (
        V("cross_90", "cross", (0.09, 0.014, 0.012)),
        V("bar_100", "bar", (0.1, 0.016, 0.012)),
        V("cross_70", "cross", (0.07, 0.012, 0.014)),
        V("bar_80_wide", "bar", (0.08, 0.02, 0.01), "heldout"),
        V("knob_20", "knob", (0.02, 0.02), "heldout"),
    )


class Lever(ArticulatedTask):
    """Lever sliding: slide the lever along its rail towards the wrist by more than 0.15 m (600 steps).

    The slide has damping and friction loss (``lever.xml``): it must be pushed, a tap moves it a few
    millimetres. Success: displacement > 0.15 m.
    Reward per step: ``10 × Δdisplacement`` (m; a gain counts only when a hand geom touches the lever at
    the start or the end of the step, a loss always) ``− 0.1 × mean fingertip distance to the lever``
    (m) ``+ 10`` on success.
    """

    name = "lever"
    scene = "lever.xml"
    success_threshold = 0.15
    part_base_z = 0.008
    progress_weight = 10.0
    palm_pos = (0.0, -0.02, 0.12)
    camera_pos = (0.15, 0.14, 0.36)
    camera_target = (0.0, -0.08, 0.02)
    hand_qpos0 = _PALM_DOWN_GRASP
    variants = (
        V("knob_12", "knob", (0.012, 0.03)),
        V("stick_10", "cylinder", (0.008, 0.045)),
        V("paddle", "box", (0.05, 0.01, 0.03)),
        V("knob_16", "knob", (0.016, 0.025), "heldout"),
        V("block", "box", (0.03, 0.02, 0.035), "heldout"),
    )


class TabletopReorient(FreeObjectTask):
    """Tabletop reorientation: turn the object on the table by π about vertical, within 0.1 rad (600 steps).

    Progress is |twist| (the rotation about world z since the start, wrapped to [0, π]; see
    :func:`twist_tilt`). Success: progress > π − 0.1 with the object at that pose on the table -- upright
    (tilt from its start pose < ``max_tilt``: a tumble that swings the yaw round is no success), in
    contact with the table (not tossed through the pose in the air) and turning slower than
    ``max_spin`` (not spun through it). Failure (terminal):
    the object drifts more than 0.25 m. Reward per step: ``1 × Δprogress`` (rad; a gain counts only when
    a hand geom touches the object at the start or the end of the step, a loss always) ``− 1 × Δtilt``
    (rad; the upright term, potential-based: an episode's sum is minus its final tilt) ``− 0.1 × mean
    fingertip distance`` (m) ``+ 10`` on success ``− 10`` on failure. Under a goal curriculum (training
    only, :meth:`set_goal_scale`) the goal is ``scale × π`` within the same 0.1 rad, and the progress
    reward pays the approach to it (``−|goal − |twist||``), so turning past it costs.
    """

    name = "tabletop_reorient"
    scene = "tabletop_reorient.xml"
    tolerance: ClassVar[float] = 0.1
    """Success: |twist| within this (rad) of the goal (π at the full goal)."""
    success_threshold = math.pi - tolerance
    palm_pos = (0.0, -0.0, 0.13)
    camera_pos = (0.14, 0.15, 0.38)
    camera_target = (0.0, -0.1, 0.02)
    hand_qpos0 = _PALM_DOWN_GRASP
    object_xy = (0.0, -0.09)
    drop_height = 0.001
    settle_steps = 60
    variants = (
        V("box_60x40", "box", (0.06, 0.04, 0.04)),
        V("cube_50", "box", (0.05, 0.05, 0.05)),
        V("ellipsoid_40", "ellipsoid", (0.04, 0.025, 0.025)),
        V("capsule_60", "capsule", (0.015, 0.06)),
        V("box_70x30", "box", (0.07, 0.03, 0.035), "heldout"),
        V("ellipsoid_35", "ellipsoid", (0.035, 0.02, 0.03), "heldout"),
    )

    max_spin: ClassVar[float] = 1.0
    """Success: the object's angular speed (rad/s) is below this (it is at the goal pose, not passing it)."""
    tilt_weight = 1.0

    @property
    def goal(self) -> float:
        return math.pi * self._goal_scale

    def _potential(self, progress: float) -> float:
        return -abs(self.goal - progress)  # at the full goal: progress − π (progress never exceeds π)

    def _index_task(self) -> None:
        super()._index_task()
        m = self.model
        obj = np.zeros(m.ngeom, bool)
        obj[m.body_geomadr[self._part]:m.body_geomadr[self._part] + m.body_geomnum[self._part]] = True
        table = np.zeros(m.ngeom, bool)
        table[m.geom("table").id] = True
        self._support_pair = (obj[:, None] & table[None, :]) | (table[:, None] & obj[None, :])

    def on_table(self) -> bool:
        """Whether the object is in contact with the table now."""
        c = self.data.contact
        return bool(np.count_nonzero(self._support_pair[c.geom1, c.geom2]))

    def _progress(self) -> float:
        self._measure()
        return abs(self._twist)

    def _is_success(self, progress: float) -> bool:
        if not (abs(self.goal - progress) < self.tolerance and self.upright):
            return False  # the cheap tests first: the rest runs only near the goal
        w = self._part_cvel[:3]
        return float(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]) < self.max_spin * self.max_spin and self.on_table()


class InHandReorient(FreeObjectTask):
    """In-hand reorientation: turn the object in the palm-up hand by more than 3 rad of yaw (600 steps).

    Progress is |accumulated twist|: each step adds the wrapped change of the twist about world z (see
    :func:`twist_tilt`), the net rotation about the vertical (turning it back takes progress back). The
    twist is well defined while the tilt from the start pose is below ``track_tilt`` (π/2); once the
    object tips past it (a tumble onto another face), nothing more counts in the episode. Counting only
    while upright would be a ratchet: rocking the object, turning it one way upright and back while
    tilted, added up without it turning at all. Success: progress > 3 rad, upright now (tilt <
    ``max_tilt``, 0.5 rad), and resting on the hand (a hand geom touches it). Failure (terminal): the object
    falls out of the hand (drifts more than 0.1 m). Reward per step: ``1 × Δprogress`` (rad; a gain
    counts only when a hand geom touches the object at the start or the end of the step, a loss always)
    ``− 0.1 × mean fingertip distance`` (m) ``+ 10`` on success ``− 10`` on a drop.
    """

    name = "inhand_reorient"
    scene = "inhand_reorient.xml"
    success_threshold = 3.0
    palm_up = True
    palm_pos = (0.0, 0.0, 0.3)
    camera_pos = (0.1, 0.2, 0.52)
    camera_target = (0.0, -0.05, 0.31)
    hand_qpos0 = _CRADLE
    object_xy = (0.0, -0.03)
    support_z = 0.3 + 0.0111
    drop_height = 0.005
    settle_steps = 150
    max_drift = 0.1
    variants = (
        V("cube_50", "box", (0.05, 0.05, 0.05)),
        V("box_55x40", "box", (0.055, 0.04, 0.04)),
        V("ellipsoid_30", "ellipsoid", (0.03, 0.022, 0.022)),
        V("cube_45", "box", (0.045, 0.045, 0.045), "heldout"),
        V("capsule_50", "capsule", (0.018, 0.05), "heldout"),
    )

    track_tilt: ClassVar[float] = math.pi / 2
    """A tilt past this (rad) is a tumble: the twist stops counting for the rest of the episode."""

    def _start_episode(self) -> None:
        super()._start_episode()
        self._tumbled = False

    def _progress(self) -> float:
        self._measure()
        if not self._tumbled:
            if self._cos_tilt > math.cos(self.track_tilt):
                self._turned += wrap(self._twist - self._twist_prev)
            else:
                self._tumbled = True
        self._twist_prev = self._twist
        return abs(self._turned)

    def _is_success(self, progress: float) -> bool:
        return progress > self.success_threshold * self._goal_scale and self.upright and self._touching


TASK_CLASSES: tuple[type[DexTaskEnv], ...] = (BottleCap, Faucet, Lever, TabletopReorient, InHandReorient)
