"""The Shadow Hand, loaded from gymnasium-robotics and given the glove's 20 touch pads.

The pads follow the ``glove20`` layout in ``schemas/`` (the single source of truth for the order): a
model pretrained on glove data is useless if the simulated pads come in another order. Each pad's body
is derived from the layout's finger and segment names, never from body indices:

* ``distal`` / ``middle`` / ``proximal`` -> ``robot0:<finger><segment>`` (the thumb has all three);
* ``knuckle`` -> ``robot0:<finger>knuckle``; in the Shadow model that body has no collision geometry,
  so the pad goes on its first descendant that has some (the proximal phalanx) and covers the base
  part of it, which is where the glove's knuckle pad sits (the proximal pad then covers the rest);
* ``palm`` -> ``robot0:palm``.

A pad is a box site enclosing its part of the segment's collision geometry (all around the link: the
thumb's joint frames differ from the fingers', and this keeps every pad defined the same way).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from vtdata.layout import Layout, load_layout
from vtpolicy.envs.assets import shadow_hand_dir

HAND_PREFIX = "hand/"
"""Prefix of every attached hand element (``hand/robot0:palm``)."""
MOUNT = "robot0:hand mount"
KNUCKLE_FRACTION = 0.3
"""Share of the proximal phalanx (from its base) covered by the knuckle pad."""
PAD_MARGIN = 0.002
"""How far (m) a pad site extends beyond the collision surface, so that surface contacts fall inside."""
TOUCH_PREFIX = "touch/"
SHADOW_JOINT_SPEED = 8.0
"""A real Shadow Hand's joint speed (rad/s), for ``EnvConfig.max_joint_speed``. Basis: Shadow's technical
specification gives "open to clenched" in about 0.2 s, about half a human hand's speed; the flexion joints
span 1.571 rad (``ctrlrange`` of ``A_FFJ2`` in the MuJoCo model), so 1.571 / 0.2 ≈ 7.9 rad/s at the most.
The MuJoCo model itself sets efforts (``forcerange``, kept) but no speeds."""


@dataclass(frozen=True)
class Pad:
    """Where one layout sensor lives on the hand: host body and the site's box in that body's frame."""

    name: str
    body: str
    pos: tuple[float, float, float]
    half_size: tuple[float, float, float]


def load_hand_spec() -> mujoco.MjSpec:
    """The Shadow Hand spec (24 joints, 20 position actuators, tendons, contact pairs), base fixed.

    ``reach.xml`` is the package's smallest complete model of the hand; its floor, target sites and
    light are removed so that only the hand (and its assets) is attached into our scenes.
    """
    spec = mujoco.MjSpec.from_file(str(shadow_hand_dir() / "reach.xml"))
    for geom in list(spec.worldbody.geoms):
        spec.delete(geom)
    for body in list(spec.worldbody.bodies):
        if body.name != MOUNT:
            spec.delete(body)
    for light in list(spec.worldbody.lights):
        spec.delete(light)
    for texture in list(spec.textures):
        if texture.type == mujoco.mjtTexture.mjTEXTURE_SKYBOX:
            spec.delete(texture)
    # Leave sizes and solver options to the scene (avoids attach conflicts; the values are defaults).
    spec.option.iterations = mujoco.MjSpec().option.iterations
    spec.njmax = spec.nconmax = -1
    for attr in ("nuser_jnt", "nuser_site", "nuser_tendon", "nuser_actuator", "nuser_sensor"):
        setattr(spec, attr, -1)
    return spec


def _collision_aabb(body: mujoco.MjsBody) -> tuple[np.ndarray, np.ndarray] | None:
    """Axis-aligned bounds (body frame) of a body's collision geoms, or None when it has none."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    found = False
    for geom in body.geoms:
        if geom.contype == 0 and geom.conaffinity == 0:
            continue
        size = np.asarray(geom.size, dtype=float)
        if geom.type == mujoco.mjtGeom.mjGEOM_BOX:
            half = size
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        elif geom.type in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER):
            r, h = size[0], size[1]
            corners = np.array([[sx * r, sy * r, sz * (h + (r if geom.type == 3 else 0))]
                                for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        elif geom.type == mujoco.mjtGeom.mjGEOM_SPHERE:
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * size[0]
        else:
            raise ValueError(f"pad geometry for {geom.type} on {body.name} is not supported")
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, np.asarray(geom.quat, dtype=float))
        pts = corners @ rot.reshape(3, 3).T + np.asarray(geom.pos)
        lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
        found = True
    return (lo, hi) if found else None


def _host(spec: mujoco.MjSpec, name: str) -> tuple[mujoco.MjsBody, bool]:
    """The body named ``name``, or (when it has no collision geometry) its first descendant that does."""
    body = spec.body(name)
    if body is None:
        raise KeyError(f"the Shadow Hand model has no body {name!r}")
    descended = False
    while _collision_aabb(body) is None:
        children = list(body.bodies)
        if not children:
            raise ValueError(f"body {name!r} and its descendants have no collision geometry")
        body, descended = children[0], True
    return body, descended


def pad_placements(spec: mujoco.MjSpec, layout: Layout) -> list[Pad]:
    """One :class:`Pad` per layout sensor, in layout order (see the module docstring for the rules)."""
    hosts = []
    for s in layout.sensors:
        name = "robot0:palm" if s.segment == "palm" else f"robot0:{s.finger}{s.segment}"
        hosts.append((s.name, *_host(spec, name)))
    shared: dict[str, int] = {}
    for _, body, _ in hosts:
        shared[body.name] = shared.get(body.name, 0) + 1
    pads = []
    for sensor_name, body, descended in hosts:
        lo, hi = _collision_aabb(body)
        if shared[body.name] > 1:  # the knuckle pad takes the base of the phalanx, the other pad the rest
            split = lo[2] + KNUCKLE_FRACTION * (hi[2] - lo[2])
            lo, hi = lo.copy(), hi.copy()
            if descended:
                hi[2] = split
            else:
                lo[2] = split
        lo, hi = lo - PAD_MARGIN, hi + PAD_MARGIN
        pads.append(Pad(sensor_name, body.name, tuple((lo + hi) / 2), tuple((hi - lo) / 2)))
    return pads


def add_touch_sensors(spec: mujoco.MjSpec, layout_id: str = "glove20") -> list[str]:
    """Add one box site and one touch sensor per layout sensor, in layout order; returns sensor names."""
    layout = load_layout(layout_id)
    names = []
    for pad in pad_placements(spec, layout):
        site = spec.body(pad.body).add_site(
            name=f"pad/{pad.name}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=pad.pos, size=pad.half_size,
            rgba=[0.9, 0.3, 0.3, 0.3], group=5,
        )
        sensor = spec.add_sensor(name=f"{TOUCH_PREFIX}{pad.name}", type=mujoco.mjtSensor.mjSENS_TOUCH,
                                 objtype=mujoco.mjtObj.mjOBJ_SITE, objname=site.name)
        names.append(sensor.name)
    return names
