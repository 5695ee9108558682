"""The five tasks: small classes on :class:`~vtpolicy.envs.base.DexTaskEnv`.

Success criteria and episode lengths follow the design table (VTDexManip). Articulated tasks measure
progress on the part's joint (signed: the joint's positive direction is the task's direction); free-object
tasks measure the object's yaw about the world z axis relative to where the episode started.
"""

from __future__ import annotations

import math
from typing import ClassVar

import mujoco
import numpy as np

from vtpolicy.envs.base import OBJECT_PART, OBJECT_ROOT, DexTaskEnv, wrap, yaw_of
from vtpolicy.envs.objects import ObjectVariant as V
from vtpolicy.envs.objects import add_shape


class ArticulatedTask(DexTaskEnv):
    """A part on a joint (``object/joint``) of a fixed fixture; progress = the joint position."""

    part_base_z: ClassVar[float] = 0.0
    """Height in the part's frame on which the procedural shape rests."""

    def _build_object(self, spec: mujoco.MjSpec, variant: V) -> None:
        add_shape(spec.body(OBJECT_PART), variant, base_z=self.part_base_z)

    def _index_task(self) -> None:
        self._joint_qadr = int(self.model.jnt_qposadr[self.model.joint("object/joint").id])

    def _progress(self) -> float:
        return float(self.data.qpos[self._joint_qadr])

    def set_progress(self, value: float) -> None:
        """Put the part at ``value`` along its joint (tests, demonstrations of success)."""
        self.data.qpos[self._joint_qadr] = value
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)


class FreeObjectTask(DexTaskEnv):
    """A free object; progress is derived from its yaw relative to the episode's start."""

    part_body: ClassVar[str] = OBJECT_ROOT
    object_xy: ClassVar[tuple[float, float]] = (0.0, -0.09)
    drop_height: ClassVar[float] = 0.0
    """Height of the object's base above ``support_z`` at reset."""
    support_z: ClassVar[float] = 0.0
    yaw_noise: ClassVar[float] = 0.3
    max_drift: ClassVar[float] = 0.25
    """Failure: the object ends up further than this (m) from where it started."""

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

    def _reset_object(self, rng: np.random.Generator) -> None:
        a = self._joint_qadr
        z = self.support_z + self.drop_height + self._object_height / 2
        self.data.qpos[a:a + 3] = (*self.object_xy, z)
        yaw = rng.uniform(-self.yaw_noise, self.yaw_noise)
        self.data.qpos[a + 3:a + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))

    def _start_episode(self) -> None:
        self._yaw0 = self._yaw_prev = yaw_of(self.data.xquat[self._part])
        self._start_pos = self.data.xpos[self._part].copy()
        self._turned = 0.0

    def _yaw_change(self) -> float:
        return wrap(yaw_of(self.data.xquat[self._part]) - self._yaw0)

    def _failed(self) -> bool:
        d = self.data.xpos[self._part] - self._start_pos
        return bool(d[0] * d[0] + d[1] * d[1] + d[2] * d[2] > self.max_drift * self.max_drift)

    def set_yaw(self, yaw: float) -> None:
        """Turn the object to ``yaw`` (rad) about world z relative to the episode start (tests)."""
        a = self._joint_qadr
        q0 = np.array([math.cos(self._yaw0 / 2), 0, 0, math.sin(self._yaw0 / 2)])
        dq = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
        q = np.zeros(4)
        mujoco.mju_mulQuat(q, dq, q0)
        self.data.qpos[a + 3:a + 7] = q
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)


_PALM_DOWN_GRASP = {"WRJ0": 0.0, "FFJ2": 0.2, "MFJ2": 0.2, "RFJ2": 0.2, "LFJ2": 0.2, "THJ4": 0.6, "THJ3": 0.3}
_CRADLE = {"FFJ2": 0.25, "MFJ2": 0.25, "RFJ2": 0.25, "LFJ2": 0.25, "THJ4": 0.8, "THJ3": 0.4}


class BottleCap(ArticulatedTask):
    """Bottle cap turning: rotate the cap on its hinge by more than 6 rad (500 steps).

    Reward: 1 × Δangle (rad) − 0.1 × mean fingertip distance to the cap (m), +10 on success.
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
    """Faucet screwing: turn the handle on its vertical hinge by more than 6 rad (500 steps).

    Reward: 1 × Δangle (rad) − 0.1 × mean fingertip distance to the handle (m), +10 on success.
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
    """Lever sliding: slide the lever along its rail towards the wrist by more than 0.15 m (250 steps).

    Reward: 10 × Δdisplacement (m) − 0.1 × mean fingertip distance to the lever (m), +10 on success.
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

    Progress is |yaw change| (wrapped to [0, π]); success when it exceeds π − 0.1. Failure (terminal):
    the object drifts more than 0.25 m. Reward: 1 × Δprogress − 0.1 × fingertip distance, +10 / −10.
    """

    name = "tabletop_reorient"
    scene = "tabletop_reorient.xml"
    success_threshold = math.pi - 0.1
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

    def _progress(self) -> float:
        return abs(self._yaw_change())


class InHandReorient(FreeObjectTask):
    """In-hand reorientation: turn the object in the palm-up hand by more than 3 rad of yaw (600 steps).

    Progress is the accumulated (unwrapped) yaw change, in absolute value. Failure (terminal): the object
    falls out of the hand (drifts more than 0.1 m). Reward: 1 × Δprogress − 0.1 × fingertip distance,
    +10 on success, −10 on a drop.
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

    def _start_episode(self) -> None:
        super()._start_episode()
        self._turned = 0.0

    def _progress(self) -> float:
        yaw = yaw_of(self.data.xquat[self._part])
        self._turned += wrap(yaw - self._yaw_prev)
        self._yaw_prev = yaw
        return abs(self._turned)

    def set_yaw(self, yaw: float) -> None:
        super().set_yaw(yaw)


TASK_CLASSES: tuple[type[DexTaskEnv], ...] = (BottleCap, Faucet, Lever, TabletopReorient, InHandReorient)
