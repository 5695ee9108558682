"""Procedural object variants: shapes and sizes per task, split into training and held-out objects.

Policies are evaluated on objects they never trained on (an earlier implementation evaluated on
training objects only), so every task lists both splits.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import mujoco
import numpy as np

Split = Literal["train", "heldout"]
SPLITS: tuple[Split, ...] = ("train", "heldout")


@dataclass(frozen=True)
class ObjectVariant:
    """One object: a shape from :func:`add_shape` and its size parameters (metres)."""

    name: str
    shape: str
    size: tuple[float, ...]
    split: Split = "train"
    density: float = 400.0


def _geom(body: mujoco.MjsBody, name: str, gtype: mujoco.mjtGeom, size, pos=(0, 0, 0), quat=(1, 0, 0, 0),
          density: float = 400.0) -> None:
    body.add_geom(name=name, type=gtype, size=list(size) + [0.0] * (3 - len(size)), pos=list(pos),
                  quat=list(quat), material="object", contype=1, conaffinity=1, condim=4,
                  friction=[1.0, 0.01, 0.001], density=density)


def add_shape(body: mujoco.MjsBody, variant: ObjectVariant, base_z: float = 0.0) -> float:
    """Add ``variant``'s geoms to ``body`` resting on ``z = base_z``; returns the shape's height.

    Shapes: ``cylinder (r, h)``, ``box (x, y, z)`` (full sizes), ``capsule (r, length)``,
    ``ellipsoid (a, b, c)``, ``knurled (r, h, n_ridges)`` (a cylinder with ridges, a grippy cap),
    ``bar (length, width, height)``, ``cross (length, width, height)`` (two crossed bars),
    ``knob (r, h)`` (a short cylinder under a sphere).
    """
    s, G, d = variant.size, mujoco.mjtGeom, variant.density
    n = "object/geom"
    if variant.shape == "cylinder":
        _geom(body, n, G.mjGEOM_CYLINDER, (s[0], s[1] / 2), (0, 0, base_z + s[1] / 2), density=d)
        return s[1]
    if variant.shape == "box":
        _geom(body, n, G.mjGEOM_BOX, (s[0] / 2, s[1] / 2, s[2] / 2), (0, 0, base_z + s[2] / 2), density=d)
        return s[2]
    if variant.shape == "capsule":  # lying along x
        q = np.zeros(4)
        mujoco.mju_axisAngle2Quat(q, np.array([0.0, 1.0, 0.0]), np.pi / 2)
        _geom(body, n, G.mjGEOM_CAPSULE, (s[0], s[1] / 2), (0, 0, base_z + s[0]), q, density=d)
        return 2 * s[0]
    if variant.shape == "ellipsoid":
        _geom(body, n, G.mjGEOM_ELLIPSOID, s, (0, 0, base_z + s[2]), density=d)
        return 2 * s[2]
    if variant.shape == "knurled":
        r, h, ridges = s[0], s[1], int(s[2])
        _geom(body, n, G.mjGEOM_CYLINDER, (r, h / 2), (0, 0, base_z + h / 2), density=d)
        q = np.zeros(4)
        for i in range(ridges):
            a = 2 * np.pi * i / ridges
            mujoco.mju_axisAngle2Quat(q, np.array([0.0, 0.0, 1.0]), a)
            _geom(body, f"{n}{i}", G.mjGEOM_BOX, (0.003, 0.002, h / 2 * 0.9),
                  (r * np.cos(a), r * np.sin(a), base_z + h / 2), q, density=d)
        return h
    if variant.shape in ("bar", "cross"):
        length, width, height = s
        _geom(body, n, G.mjGEOM_BOX, (length / 2, width / 2, height / 2), (0, 0, base_z + height / 2), density=d)
        if variant.shape == "cross":
            _geom(body, f"{n}1", G.mjGEOM_BOX, (width / 2, length / 2, height / 2),
                  (0, 0, base_z + height / 2), density=d)
        return height
    if variant.shape == "knob":
        r, h = s
        _geom(body, n, G.mjGEOM_CYLINDER, (r * 0.5, h / 2), (0, 0, base_z + h / 2), density=d)
        _geom(body, f"{n}1", G.mjGEOM_SPHERE, (r,), (0, 0, base_z + h + r * 0.6), density=d)
        return h + 1.6 * r
    raise ValueError(f"unknown object shape {variant.shape!r}")


def select(variants: tuple[ObjectVariant, ...], name: str | None, split: Split) -> ObjectVariant:
    """The variant named ``name``, or the first one of ``split`` when ``name`` is None."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if name is None:
        return next(v for v in variants if v.split == split)
    for v in variants:
        if v.name == name:
            return v
    raise KeyError(f"unknown object {name!r}; known: {', '.join(v.name for v in variants)}")
