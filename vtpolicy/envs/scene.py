"""Composing a task's MuJoCo scene: the egocentric camera, the Shadow Hand at its mount pose, the timing.

A task's scene file and procedural object come first (``DexTaskEnv._compile``); the functions here add
what every task shares, in this order: the camera (:func:`add_camera`), the hand with its touch pads
(:func:`attach_hand`) and the physics and offscreen options (:func:`set_options`).
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np

from vtpolicy.envs.hand import HAND_PREFIX, MOUNT, add_touch_sensors, load_hand_spec

CAMERA = "ego"
_Q_PALM_UP = (0.0, 0.0, -0.70710678, 0.70710678)  # the package's mount orientation: euler (pi/2, 0, pi)


def quat_mul(a, b) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


def _quat_to_mat(q) -> np.ndarray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(q, float))
    return out.reshape(3, 3)


def look_at(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Quaternion of a MuJoCo camera (looking along its -z, y up) at ``pos`` looking at ``target``."""
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, up)
    x /= np.linalg.norm(x)
    y = np.cross(-f, x)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.column_stack([x, y, -f]).ravel())
    return q


@functools.cache
def _palm_in_mount() -> np.ndarray:
    """Centre of the palm's collision box in the mount frame (read from the model, not hard-coded)."""
    model = load_hand_spec().compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    mount = model.body(MOUNT).id
    palm = model.geom("robot0:C_palm0").id
    return data.xmat[mount].reshape(3, 3).T @ (data.geom_xpos[palm] - data.xpos[mount])


def add_camera(scene: mujoco.MjSpec, pos, target) -> None:
    """The egocentric camera (named :data:`CAMERA`) at ``pos`` looking at ``target``."""
    scene.worldbody.add_camera(name=CAMERA, pos=list(pos), quat=list(look_at(pos, target)), fovy=55)


def attach_hand(scene: mujoco.MjSpec, palm_pos, palm_up: bool) -> None:
    """The Shadow Hand with the glove's touch pads, its palm centre at ``palm_pos`` (palm up or down)."""
    hand = load_hand_spec()
    add_touch_sensors(hand, "glove20")
    mount = hand.body(MOUNT)
    frame_q = np.array([1.0, 0, 0, 0]) if palm_up else np.array([0.0, 0, 1.0, 0])  # pi about y
    q_total = quat_mul(frame_q, _Q_PALM_UP)
    frame_pos = np.asarray(palm_pos) - _quat_to_mat(q_total) @ _palm_in_mount()
    mount.pos = [0.0, 0.0, 0.0]
    frame = scene.worldbody.add_frame(pos=list(frame_pos), quat=list(frame_q))
    scene.attach(hand, frame=frame, prefix=HAND_PREFIX)


def set_options(scene: mujoco.MjSpec, control_hz: float, physics_timestep: float, image_size: int,
                render_size: int) -> int:
    """Set the physics step (an integer number of substeps per control step, at most ``physics_timestep``
    nominally) and an offscreen buffer of the images' size; returns the substeps.

    The buffer is exactly the rendered size (the env's one renderer): a 64 px render into a 640x480 buffer
    gives the same pixels and costs ~15 % more with Mesa's llvmpipe (measured; issue 26 item 1)."""
    control_dt = 1.0 / control_hz
    substeps = max(1, round(control_dt / physics_timestep))
    scene.option.timestep = control_dt / substeps
    scene.option.iterations = 20
    size = image_size or render_size  # the one renderer's size (DexTaskEnv._ego)
    scene.visual.global_.offwidth = scene.visual.global_.offheight = max(1, size)
    return substeps
