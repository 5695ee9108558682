"""Hand and object motion over a session: cycles of approach, close, turn or slide, open, retract."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vtdata.synth.scene import _FINGERS, Pose, Style, _rot, finger_flex

JOINT_NAMES = tuple(
    ["WRJ2", "WRJ1"]
    + [f"{f}J{j}" for f in ("FF", "MF", "RF") for j in (4, 3, 2, 1)]
    + [f"LFJ{j}" for j in (5, 4, 3, 2, 1)]
    + [f"THJ{j}" for j in (5, 4, 3, 2, 1)]
)  # 24, named like the Shadow Hand's


def _smooth(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * (3 - 2 * u)


@dataclass(frozen=True)
class _Phase:
    t0: float
    t1: float
    start: Pose
    end: Pose
    pivot: bool  # rotate the hand about the object (a turn) instead of interpolating the palm


class Timeline:
    """Piecewise-smooth poses for ``seconds`` of activity, drawn from ``rng`` for one ``motion``."""

    def __init__(self, style: Style, motion: str, seconds: float, rng: np.random.Generator):
        self.style, self.motion = style, motion
        w, h, s = style.width, style.height, style.scale
        obj = np.array([rng.uniform(0.38, 0.62) * w, rng.uniform(0.28, 0.42) * h])
        psi = rng.uniform(-np.pi, np.pi)
        self.phases: list[_Phase] = []
        t = 0.0
        rest = self._rest_pose(obj, psi, rng)
        while t < seconds:
            theta = rng.uniform(-0.35, 0.35)
            reach = style.object_size * s + rng.uniform(-0.3, 0.55) * style.object_size * s
            grasp_local = np.array([rng.uniform(-12, 8) * s, -(52 * s + reach)])  # object in palm frame
            palm = obj - _rot(theta) @ grasp_local
            bend = np.array([1.0 if _FINGERS[f][0][0] * s < grasp_local[0] else -1.0 for f in _FINGERS])
            flex = rng.uniform(0.35, 0.9)
            pre = Pose(palm, theta, 0.05, obj, psi, bend)
            closed = Pose(palm, theta, flex, obj, psi, bend)
            if motion == "slide":
                dx = rng.uniform(0.08, 0.22) * w * (1 if obj[0] < w / 2 else -1)
                moved = Pose(palm + [dx, 0], theta, flex, obj + [dx, 0], psi, bend)
            else:
                dpsi = rng.uniform(0.8, 2.4) * rng.choice([-1, 1])
                moved = Pose(obj + _rot(dpsi) @ (palm - obj), theta + dpsi, flex, obj, psi + dpsi, bend)
            opened = Pose(moved.palm, moved.theta, 0.05, moved.obj, moved.psi, bend)
            retract = self._rest_pose(moved.obj, moved.psi, rng, bend)
            for dur, a, b, pivot in [
                (rng.uniform(0.7, 1.5), Pose(rest.palm, rest.theta, 0.05, obj, psi, bend), pre, False),
                (rng.uniform(0.35, 0.8), pre, closed, False),
                (rng.uniform(0.9, 2.0), closed, moved, motion != "slide"),
                (rng.uniform(0.3, 0.6), moved, opened, False),
                (rng.uniform(0.6, 1.1), opened, retract, False),
                (rng.uniform(0.1, 0.6), retract, retract, False),
            ]:
                self.phases.append(_Phase(t, t + dur, a, b, pivot))
                t += dur
            obj, psi, rest = moved.obj, moved.psi, retract
        self._ends = np.array([p.t1 for p in self.phases])

    def _rest_pose(self, obj: np.ndarray, psi: float, rng: np.random.Generator, bend=None) -> Pose:
        w, h = self.style.width, self.style.height
        palm = np.array([obj[0] + rng.uniform(-0.15, 0.15) * w, h * rng.uniform(0.95, 1.2)])
        return Pose(palm, rng.uniform(-0.3, 0.3), 0.05, obj, psi, np.ones(5) if bend is None else bend)

    def pose(self, t: float) -> Pose:
        i = min(int(np.searchsorted(self._ends, t, side="right")), len(self.phases) - 1)
        ph = self.phases[i]
        u = _smooth((t - ph.t0) / max(ph.t1 - ph.t0, 1e-9))
        a, b = ph.start, ph.end
        flex = a.flex + u * (b.flex - a.flex)
        if ph.pivot:
            dpsi = u * (b.psi - a.psi)
            palm = a.obj + _rot(dpsi) @ (a.palm - a.obj)
            return Pose(palm, a.theta + dpsi, flex, a.obj, a.psi + dpsi, a.bend)
        return Pose(a.palm + u * (b.palm - a.palm), a.theta + u * (b.theta - a.theta), flex,
                    a.obj + u * (b.obj - a.obj), a.psi + u * (b.psi - a.psi), b.bend)


def joint_positions(pose: Pose) -> np.ndarray:
    """24 joint angles (rad) consistent with the drawn pose (wrist from the hand angle, fingers from flexion)."""
    q = np.zeros(len(JOINT_NAMES))
    q[0], q[1] = 0.0, pose.theta
    flex = dict(zip(_FINGERS, finger_flex(pose)))
    k = 2
    for finger in ("ff", "mf", "rf"):
        q[k : k + 4] = [0.0, *(flex[finger] * np.array([0.85, 1.2, 0.95]))]
        k += 4
    q[k : k + 5] = [0.0, 0.0, *(flex["lf"] * np.array([0.85, 1.2, 0.95]))]
    k += 5
    th = flex["th"]
    q[k : k + 5] = [0.0, 0.6 * th, 0.0, 0.5 * th, 0.8 * th]
    return q
