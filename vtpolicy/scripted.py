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
    # Tabletop: lift, press the half-curled fingers and tucked thumb onto the object, sweep it right to left
    # so it spins on the table, lift, return; found by hill climbing from a hand-made sweep (seeds 0-4 all
    # succeed, in about 75 steps; 10 of seeds 5-29).
    "tabletop_reorient": [
        ({"WRJ1": -0.41, "WRJ0": -0.48, "FFJ2": 0.35, "FFJ1": 0.23, "MFJ2": 0.1, "MFJ1": 0.13, "RFJ2": 0.03,
          "RFJ1": 0.13, "LFJ2": 0.29, "LFJ1": 0.16, "THJ4": 0.17, "THJ3": 0.21, "THJ2": 0.0, "THJ1": -0.23,
          "THJ0": -0.04}, 12),
        ({"WRJ1": -0.33, "WRJ0": 0.49, "FFJ2": 0.77, "FFJ1": 0.6, "MFJ2": 0.97, "MFJ1": 0.67, "RFJ2": 0.66,
          "RFJ1": 0.52, "LFJ2": 0.9, "LFJ1": 0.5, "THJ4": -0.22, "THJ3": 0.9, "THJ2": -0.03, "THJ1": -0.23,
          "THJ0": 0.0}, 9),
        ({"WRJ1": 0.14, "WRJ0": 0.34, "FFJ2": 0.93, "FFJ1": 0.58, "MFJ2": 0.91, "MFJ1": 0.45, "RFJ2": 0.72,
          "RFJ1": 0.59, "LFJ2": 0.71, "LFJ1": 0.49, "THJ4": -0.31, "THJ3": 0.81, "THJ2": -0.03, "THJ1": -0.02,
          "THJ0": -0.25}, 34),
        ({"WRJ1": 0.05, "WRJ0": -0.48, "FFJ2": 0.22, "FFJ1": 0.33, "MFJ2": 0.04, "MFJ1": 0.17, "RFJ2": 0.04,
          "RFJ1": 0.07, "LFJ2": 0.0, "LFJ1": 0.0, "THJ4": 0.46, "THJ3": 0.32, "THJ2": -0.08, "THJ1": 0.14,
          "THJ0": -0.37}, 4),
    ],
    # In-hand (palm up): found by random search and hill climbing; the wrist rocks (WRJ1, WRJ0) while the
    # fingers curl in turn and the thumb sweeps across the palm, spinning the object about the palm normal
    # (seeds 0-4 all succeed, in 100-430 steps; it is open loop and on other seeds drops the object now and then).
    "inhand_reorient": [
        ({"WRJ1": 0.06, "WRJ0": -0.39, "FFJ3": 0.29, "FFJ2": 1.0, "FFJ1": 0.65, "MFJ3": -0.14, "MFJ2": 0.62,
          "MFJ1": 0.38, "RFJ3": -0.31, "RFJ2": 1.01, "LFJ4": 0.32, "LFJ3": -0.35, "LFJ2": 0.12, "THJ4": 0.88,
          "THJ3": 0.71, "THJ2": -0.13, "THJ1": -0.08, "THJ0": -0.5}, 26),
        ({"WRJ1": 0.02, "WRJ0": -0.4, "FFJ3": 0.34, "FFJ2": 0.5, "FFJ1": 0.14, "MFJ3": 0.06, "MFJ2": 0.77,
          "MFJ1": 0.12, "RFJ3": 0.3, "RFJ2": 0.05, "LFJ4": 0.16, "LFJ3": 0.3, "LFJ2": 0.41, "THJ4": 0.91,
          "THJ3": 1.02, "THJ2": -0.14, "THJ1": -0.48, "THJ0": 0.0}, 34),
        ({"WRJ1": -0.23, "WRJ0": -0.7, "FFJ3": 0.13, "FFJ2": 0.55, "FFJ1": 0.03, "MFJ3": 0.0, "MFJ2": 0.07,
          "MFJ1": 0.3, "RFJ3": 0.31, "RFJ2": 0.03, "LFJ4": 0.24, "LFJ3": -0.17, "LFJ2": 0.12, "THJ4": 0.99,
          "THJ3": 0.27, "THJ2": 0.21, "THJ1": 0.02, "THJ0": -0.02}, 5),
        ({"WRJ1": 0.14, "WRJ0": -0.25, "FFJ3": -0.31, "FFJ2": 0.47, "FFJ1": 0.28, "MFJ3": -0.24, "MFJ2": 0.93,
          "MFJ1": 0.9, "RFJ3": -0.27, "RFJ2": 0.04, "LFJ4": 0.0, "LFJ3": -0.09, "LFJ2": 0.55, "THJ4": 0.26,
          "THJ3": 0.0, "THJ2": 0.0, "THJ1": 0.5, "THJ0": -0.44}, 13),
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
