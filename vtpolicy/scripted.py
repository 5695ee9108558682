"""Scripted hands: open-loop keyframe cycles that perform each task for demonstrations.

They stand in for a trained policy when recording simulated "human demonstrations". They are simple
on purpose (a cycle of hand poses, linearly interpolated), and they do not succeed at every task; the
recorder stores whatever happened, with the success flag.
"""

from __future__ import annotations

import numpy as np

from vtpolicy.envs.base import DexTaskEnv

_CLOSE = {"FFJ2": 1.2, "MFJ2": 1.2, "RFJ2": 1.2, "LFJ2": 1.2, "FFJ1": 1.0, "MFJ1": 1.0, "RFJ1": 1.0, "LFJ1": 1.0,
          "THJ4": 1.0, "THJ3": 1.1, "THJ1": 0.3, "THJ0": -0.5}
_OPEN = {"FFJ2": 0.1, "MFJ2": 0.1, "RFJ2": 0.1, "LFJ2": 0.1, "FFJ1": 0.1, "MFJ1": 0.1, "RFJ1": 0.1, "LFJ1": 0.1,
         "THJ4": 0.3, "THJ3": 0.2}


def _with(base: dict[str, float], **extra: float) -> dict[str, float]:
    out = dict(base)
    out.update(extra)
    return out


# (pose, steps to reach it) cycles per task; joint names without the robot0: prefix.
# Palm down: WRJ0 > 0 pitches the fingertips down, WRJ1 sweeps them sideways (about the vertical).
_UP, _DOWN, _LEFT, _RIGHT = -0.5, 0.45, 0.12, -0.45
_PULL = {"FFJ2": 1.3, "MFJ2": 1.3, "RFJ2": 1.3, "FFJ1": 1.25, "MFJ1": 1.25, "RFJ1": 1.25,
         "LFJ4": 0.65, "LFJ3": 0.15, "LFJ2": 1.5, "LFJ1": 0.95, "WRJ1": 0.0}
_PUSH = {"FFJ2": 0.86, "MFJ2": 0.86, "RFJ2": 0.86, "LFJ2": 0.86, "FFJ1": 0.58, "MFJ1": 0.58, "RFJ1": 0.58,
         "LFJ1": 0.58, "THJ4": -0.42, "THJ3": 0.81, "WRJ0": 0.43}
_SWEEP = [
    (_with(_OPEN, WRJ1=_RIGHT, WRJ0=_UP), 15),
    (_with(_OPEN, WRJ1=_RIGHT, WRJ0=_DOWN, FFJ2=0.4, MFJ2=0.4, RFJ2=0.4, LFJ2=0.4), 10),
    (_with(_OPEN, WRJ1=_LEFT, WRJ0=_DOWN, FFJ2=0.4, MFJ2=0.4, RFJ2=0.4, LFJ2=0.4), 25),
    (_with(_OPEN, WRJ1=_LEFT, WRJ0=_UP), 10),
]
CYCLES: dict[str, list[tuple[dict[str, float], int]]] = {
    # Bottle cap: close the hand around the cap, twist the wrist right to left, open, twist back.
    "bottle_cap": [
        (_with(_OPEN, WRJ1=_RIGHT), 15),
        (_with(_CLOSE, WRJ1=_RIGHT), 12),
        (_with(_CLOSE, WRJ1=_LEFT), 25),
        (_with(_OPEN, WRJ1=_LEFT), 10),
    ],
    # Faucet: fingertips pitched down onto the handle, swept right to left (+ about the hinge), lifted back.
    "faucet": _SWEEP,
    # Lever: reach beyond the knob, curl the fingers to drag it towards the wrist; the little finger cups
    # (LFJ4) and curls under the palm to push the knob the last centimetres past the knuckles.
    "lever": [
        (_with(_OPEN, WRJ0=-0.6), 5),
        (_with(_OPEN, WRJ0=0.37), 5),
        (_with(_OPEN, **_PULL, WRJ0=0.2), 20),
        (_with(_OPEN, **_PULL, WRJ0=0.1), 6),
        (_with(_OPEN, **_PULL, WRJ0=-0.6), 4),
    ],
    # Tabletop: fingers half curled, thumb tucked across, press on the object and sweep it sideways
    # (right to left), lift, return; the object spins on the table (seed-dependent, about 2 of 5).
    "tabletop_reorient": [
        (_with(_OPEN, WRJ1=-0.39, WRJ0=-0.46), 15),
        (_with(_OPEN, **_PUSH, WRJ1=-0.39), 6),
        (_with(_OPEN, **_PUSH, WRJ1=0.08), 35),
        (_with(_OPEN, WRJ1=0.08, WRJ0=-0.46), 6),
    ],
    # In-hand (palm up): alternate thumb/finger pushes on the cradled object (does not succeed yet).
    "inhand_reorient": [
        ({"THJ4": 1.0, "THJ3": 0.6, "FFJ2": 0.6, "MFJ2": 0.3, "RFJ2": 0.3, "LFJ2": 0.6, "FFJ3": 0.3}, 15),
        ({"THJ4": 0.2, "THJ3": 0.3, "FFJ2": 0.3, "MFJ2": 0.6, "RFJ2": 0.6, "LFJ2": 0.3, "FFJ3": -0.3}, 15),
    ],
}


class ScriptedHand:
    """Absolute actions for ``env`` that cycle through its task's keyframes (see :data:`CYCLES`)."""

    def __init__(self, env: DexTaskEnv):
        if env.config.action_mode != "absolute":
            raise ValueError("the scripted hand drives absolute actions")
        self.env = env
        names = env.actuator_names  # "A_FFJ3" ...
        base = {n: env.hand_qpos0.get(n[2:], 0.0) for n in names}
        self._poses, self._steps = [], []
        for pose, steps in CYCLES[env.name]:
            target = np.array([pose.get(n[2:], base[n]) for n in names])
            target = np.clip(target, env._ctrl_lo, env._ctrl_hi)
            self._poses.append((target - env._ctrl_mid) / env._ctrl_half)
            self._steps.append(steps)
        self._t = 0

    def reset(self) -> None:
        self._t = 0

    def __call__(self, obs: dict | None = None) -> np.ndarray:
        period = sum(self._steps)
        t = self._t % period
        self._t += 1
        for i, steps in enumerate(self._steps):
            if t < steps:
                prev = self._poses[i - 1]
                return (prev + (self._poses[i] - prev) * (t + 1) / steps).astype(np.float32)
            t -= steps
        return self._poses[-1].astype(np.float32)
