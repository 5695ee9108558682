"""Scripted hands: open-loop keyframe cycles that perform each task for demonstrations.

They stand in for a trained policy when recording simulated "human demonstrations". They are simple
on purpose (a cycle of hand poses, linearly interpolated, open loop): they succeed on seeds 0-4 of each
task's default object (see docs/tasks/README.md for other seeds and objects), not everywhere; the
recorder stores whatever happened, with the success flag.
"""

from __future__ import annotations

import numpy as np

from vtpolicy.envs.base import DexTaskEnv

# (pose, steps to reach it) cycles per task; joint names without the robot0: prefix (actuator targets, rad).
# Palm down: WRJ0 > 0 pitches the fingertips down, WRJ1 sweeps them sideways (about the vertical).
# Every cycle below was found by search (random search / an evolution strategy, then hill climbing on seeds
# 0-4 of the task's default object, with the targets rounded as written here) against the resisting parts
# and the tumble-proof success tests of vtpolicy.envs.tasks; they are open loop and tuned to that object.
CYCLES: dict[str, list[tuple[dict[str, float], int]]] = {
    # Bottle cap (the hinge resists: friction loss 0.06 N m): curl the fingers and thumb round the cap, twist
    # the wrist right to left, then open the hand fast so that the pads swipe across the cap's side; about
    # 1 rad a 21-step cycle. Found by hill climbing from the earlier grasp-and-twist cycle.
    "bottle_cap": [
        ({"WRJ1": -0.48, "WRJ0": -0.11, "FFJ3": 0.04, "FFJ2": 0.91, "FFJ1": 0.18, "MFJ3": 0.01, "MFJ2": 0.09,
         "MFJ1": 0.17, "RFJ3": -0.03, "RFJ2": 0.99, "RFJ1": 0.2, "LFJ4": 0.05, "LFJ3": -0.06, "LFJ2": 0.11,
         "LFJ1": 0.08, "THJ4": 0.53, "THJ3": 0.21, "THJ2": -0.05, "THJ1": -0.2, "THJ0": 0.0}, 4),
        ({"WRJ1": -0.46, "WRJ0": -0.07, "FFJ3": -0.01, "FFJ2": 1.24, "FFJ1": 1.53, "MFJ3": 0.01, "MFJ2": 1.19,
         "MFJ1": 1.09, "RFJ3": 0.0, "RFJ2": 1.19, "RFJ1": 1.42, "LFJ4": 0.0, "LFJ3": -0.02, "LFJ2": 1.21,
         "LFJ1": 1.0, "THJ4": 1.04, "THJ3": 0.67, "THJ2": 0.01, "THJ1": 0.32, "THJ0": -0.52}, 8),
        ({"WRJ1": 0.09, "WRJ0": -0.07, "FFJ3": -0.26, "FFJ2": 1.47, "FFJ1": 0.98, "MFJ3": 0.01, "MFJ2": 0.73,
         "MFJ1": 1.42, "RFJ3": 0.23, "RFJ2": 1.51, "RFJ1": 1.02, "LFJ4": 0.0, "LFJ3": -0.1, "LFJ2": 1.57,
         "LFJ1": 1.26, "THJ4": 0.61, "THJ3": 1.06, "THJ2": -0.1, "THJ1": 0.18, "THJ0": -0.71}, 5),
        ({"WRJ1": 0.14, "WRJ0": -0.28, "FFJ3": -0.09, "FFJ2": 0.0, "FFJ1": 0.04, "MFJ3": -0.16, "MFJ2": 0.02,
         "MFJ1": 0.19, "RFJ3": -0.01, "RFJ2": 0.0, "RFJ1": 0.48, "LFJ4": 0.29, "LFJ3": -0.08, "LFJ2": 0.0,
         "LFJ1": 0.76, "THJ4": 1.03, "THJ3": 0.43, "THJ2": 0.06, "THJ1": -0.13, "THJ0": -0.36}, 4),
    ],
    # Faucet (friction loss 0.05 N m): fingertips pitched down onto the handle, a fast sweep right to left
    # pushes a spoke round (about 1.5 rad a 35-step cycle), lifted back. Hill-climbed from the earlier sweep.
    "faucet": [
        ({"WRJ1": -0.42, "WRJ0": -0.46, "FFJ3": -0.11, "FFJ2": 0.0, "FFJ1": 0.0, "MFJ3": 0.1, "MFJ2": 0.13,
         "MFJ1": 0.07, "RFJ3": -0.07, "RFJ2": 1.09, "RFJ1": 0.31, "LFJ4": 0.33, "LFJ3": 0.19, "LFJ2": 0.01,
         "LFJ1": 0.0, "THJ4": 0.33, "THJ3": 0.65, "THJ2": -0.04, "THJ1": -0.05, "THJ0": 0.0}, 9),
        ({"WRJ1": -0.47, "WRJ0": 0.21, "FFJ3": -0.05, "FFJ2": 0.28, "FFJ1": 0.05, "MFJ3": -0.09, "MFJ2": 0.04,
         "MFJ1": 0.27, "RFJ3": -0.29, "RFJ2": 0.84, "RFJ1": 0.0, "LFJ4": 0.1, "LFJ3": 0.13, "LFJ2": 0.51,
         "LFJ1": 0.25, "THJ4": 0.98, "THJ3": 0.92, "THJ2": -0.04, "THJ1": -0.3, "THJ0": -0.01}, 3),
        ({"WRJ1": 0.14, "WRJ0": 0.44, "FFJ3": 0.11, "FFJ2": 0.42, "FFJ1": 0.09, "MFJ3": -0.14, "MFJ2": 0.54,
         "MFJ1": 0.28, "RFJ3": 0.19, "RFJ2": 0.85, "RFJ1": 0.33, "LFJ4": 0.02, "LFJ3": -0.01, "LFJ2": 0.52,
         "LFJ1": 0.29, "THJ4": -0.05, "THJ3": 0.26, "THJ2": 0.17, "THJ1": -0.02, "THJ0": 0.0}, 7),
        ({"WRJ1": 0.14, "WRJ0": -0.7, "FFJ3": -0.05, "FFJ2": 0.04, "FFJ1": 0.0, "MFJ3": 0.04, "MFJ2": 0.04,
         "MFJ1": 0.41, "RFJ3": 0.34, "RFJ2": 0.16, "RFJ1": 0.28, "LFJ4": 0.08, "LFJ3": -0.05, "LFJ2": 0.38,
         "LFJ1": 0.38, "THJ4": 0.75, "THJ3": 0.52, "THJ2": 0.12, "THJ1": 0.3, "THJ0": -0.26}, 16),
    ],
    # Lever (friction loss 0.5 N): reach beyond the knob, curl the fingers to drag it towards the wrist, the
    # little finger cups (LFJ4) and pushes it on; two pulls. Hill-climbed from the earlier pull.
    "lever": [
        ({"WRJ1": 0.03, "WRJ0": -0.63, "FFJ3": -0.05, "FFJ2": 0.29, "FFJ1": 0.0, "MFJ3": 0.11, "MFJ2": 0.17,
         "MFJ1": 0.29, "RFJ3": -0.03, "RFJ2": 0.0, "RFJ1": 0.23, "LFJ4": 0.07, "LFJ3": -0.03, "LFJ2": 0.01,
         "LFJ1": 0.0, "THJ4": 0.54, "THJ3": 0.2, "THJ2": -0.02, "THJ1": -0.05, "THJ0": -0.31}, 2),
        ({"WRJ1": -0.03, "WRJ0": 0.22, "FFJ3": -0.27, "FFJ2": 0.16, "FFJ1": 0.28, "MFJ3": -0.08, "MFJ2": 0.0,
         "MFJ1": 0.28, "RFJ3": -0.15, "RFJ2": 0.0, "RFJ1": 0.3, "LFJ4": 0.1, "LFJ3": -0.1, "LFJ2": 0.22,
         "LFJ1": 0.04, "THJ4": 0.46, "THJ3": 0.0, "THJ2": -0.15, "THJ1": 0.17, "THJ0": 0.0}, 3),
        ({"WRJ1": -0.03, "WRJ0": 0.23, "FFJ3": 0.03, "FFJ2": 1.22, "FFJ1": 1.15, "MFJ3": -0.05, "MFJ2": 1.19,
         "MFJ1": 1.26, "RFJ3": -0.24, "RFJ2": 1.38, "RFJ1": 1.27, "LFJ4": 0.68, "LFJ3": 0.1, "LFJ2": 1.53,
         "LFJ1": 0.94, "THJ4": 0.31, "THJ3": 0.17, "THJ2": 0.01, "THJ1": 0.06, "THJ0": 0.0}, 13),
        ({"WRJ1": 0.12, "WRJ0": 0.24, "FFJ3": -0.09, "FFJ2": 1.53, "FFJ1": 0.61, "MFJ3": 0.24, "MFJ2": 1.25,
         "MFJ1": 1.54, "RFJ3": -0.34, "RFJ2": 1.55, "RFJ1": 1.54, "LFJ4": 0.69, "LFJ3": 0.1, "LFJ2": 1.4,
         "LFJ1": 1.04, "THJ4": 0.37, "THJ3": 0.49, "THJ2": 0.1, "THJ1": -0.13, "THJ0": -0.17}, 17),
        ({"WRJ1": 0.0, "WRJ0": -0.49, "FFJ3": -0.07, "FFJ2": 1.49, "FFJ1": 1.25, "MFJ3": -0.35, "MFJ2": 1.37,
         "MFJ1": 0.98, "RFJ3": 0.22, "RFJ2": 1.05, "RFJ1": 1.55, "LFJ4": 0.59, "LFJ3": 0.19, "LFJ2": 1.52,
         "LFJ1": 0.95, "THJ4": 0.27, "THJ3": 0.35, "THJ2": -0.06, "THJ1": -0.42, "THJ0": -0.19}, 2),
    ],
    # Tabletop (success: yaw pi +- 0.1, upright, on the table, turning slower than 1 rad/s): found by an
    # evolution strategy from random cycles, then hill climbing; the fingertips strike the object's end so
    # that it spins half a turn on the table and stops there (the earlier cycle "succeeded" by tumbling it).
    "tabletop_reorient": [
        ({"WRJ1": 0.14, "WRJ0": 0.49, "FFJ3": -0.35, "FFJ2": 0.72, "FFJ1": 0.0, "MFJ3": -0.35, "MFJ2": 1.57,
         "MFJ1": 1.03, "RFJ3": 0.1, "RFJ2": 0.0, "RFJ1": 1.2, "LFJ4": 0.0, "LFJ3": -0.19, "LFJ2": 0.7, "LFJ1": 0.0,
         "THJ4": -1.05, "THJ3": 0.02, "THJ2": 0.21, "THJ1": -0.52, "THJ0": -0.77}, 21),
        ({"WRJ1": 0.14, "WRJ0": 0.03, "FFJ3": 0.35, "FFJ2": 1.08, "FFJ1": 0.79, "MFJ3": -0.32, "MFJ2": 0.0,
         "MFJ1": 0.0, "RFJ3": -0.35, "RFJ2": 0.81, "RFJ1": 0.63, "LFJ4": 0.0, "LFJ3": -0.35, "LFJ2": 1.08,
         "LFJ1": 1.52, "THJ4": -1.05, "THJ3": 0.0, "THJ2": -0.15, "THJ1": -0.3, "THJ0": -0.7}, 18),
        ({"WRJ1": 0.1, "WRJ0": -0.34, "FFJ3": 0.22, "FFJ2": 0.0, "FFJ1": 0.25, "MFJ3": 0.3, "MFJ2": 0.43,
         "MFJ1": 0.01, "RFJ3": -0.32, "RFJ2": 1.34, "RFJ1": 1.57, "LFJ4": 0.02, "LFJ3": 0.27, "LFJ2": 0.9,
         "LFJ1": 0.08, "THJ4": 1.05, "THJ3": 0.32, "THJ2": 0.18, "THJ1": 0.52, "THJ0": -1.04}, 13),
        ({"WRJ1": -0.49, "WRJ0": -0.7, "FFJ3": 0.35, "FFJ2": 1.03, "FFJ1": 0.56, "MFJ3": -0.35, "MFJ2": 0.0,
         "MFJ1": 1.57, "RFJ3": 0.35, "RFJ2": 0.34, "RFJ1": 0.0, "LFJ4": 0.0, "LFJ3": 0.35, "LFJ2": 1.57,
         "LFJ1": 0.41, "THJ4": -1.05, "THJ3": 0.0, "THJ2": 0.05, "THJ1": -0.33, "THJ0": 0.0}, 19),
        ({"WRJ1": 0.14, "WRJ0": -0.7, "FFJ3": 0.35, "FFJ2": 1.57, "FFJ1": 1.57, "MFJ3": -0.35, "MFJ2": 0.48,
         "MFJ1": 0.74, "RFJ3": 0.35, "RFJ2": 1.57, "RFJ1": 1.57, "LFJ4": 0.78, "LFJ3": 0.28, "LFJ2": 0.21,
         "LFJ1": 0.0, "THJ4": 1.05, "THJ3": 1.22, "THJ2": -0.21, "THJ1": -0.52, "THJ0": 0.0}, 37),
    ],
    # In-hand (palm up; success: net twist about the vertical > 3 rad, upright, on the hand): an evolution
    # strategy from the earlier cycle, then hill climbing; the wrist rocks and the fingers and thumb flick
    # the object round in the cupped hand, tilting it by up to about 1 rad between upright moments (the
    # earlier cycle tumbled it, and an upright-only count was a ratchet that rocking exploited).
    "inhand_reorient": [
        ({"WRJ1": 0.04, "WRJ0": -0.46, "FFJ3": 0.35, "FFJ2": 1.37, "FFJ1": 0.12, "MFJ3": -0.24, "MFJ2": 0.0,
         "MFJ1": 0.18, "RFJ3": -0.21, "RFJ2": 1.38, "RFJ1": 0.0, "LFJ4": 0.26, "LFJ3": -0.2, "LFJ2": 0.08,
         "LFJ1": 0.55, "THJ4": 1.04, "THJ3": 0.85, "THJ2": -0.18, "THJ1": -0.47, "THJ0": -1.08}, 2),
        ({"WRJ1": -0.45, "WRJ0": -0.49, "FFJ3": 0.13, "FFJ2": 0.55, "FFJ1": 0.0, "MFJ3": 0.35, "MFJ2": 0.53,
         "MFJ1": 0.05, "RFJ3": 0.28, "RFJ2": 0.0, "RFJ1": 0.43, "LFJ4": 0.66, "LFJ3": 0.33, "LFJ2": 1.3,
         "LFJ1": 0.0, "THJ4": 1.05, "THJ3": 0.38, "THJ2": -0.2, "THJ1": -0.33, "THJ0": -0.02}, 8),
        ({"WRJ1": -0.4, "WRJ0": -0.67, "FFJ3": 0.05, "FFJ2": 0.91, "FFJ1": 0.55, "MFJ3": -0.28, "MFJ2": 0.49,
         "MFJ1": 0.15, "RFJ3": 0.35, "RFJ2": 0.96, "RFJ1": 1.57, "LFJ4": 0.35, "LFJ3": 0.14, "LFJ2": 0.19,
         "LFJ1": 0.92, "THJ4": 0.84, "THJ3": 0.54, "THJ2": 0.04, "THJ1": -0.01, "THJ0": 0.0}, 5),
        ({"WRJ1": 0.14, "WRJ0": -0.11, "FFJ3": 0.3, "FFJ2": 1.49, "FFJ1": 0.02, "MFJ3": -0.03, "MFJ2": 1.56,
         "MFJ1": 0.57, "RFJ3": -0.34, "RFJ2": 0.0, "RFJ1": 0.61, "LFJ4": 0.22, "LFJ3": -0.35, "LFJ2": 0.55,
         "LFJ1": 0.0, "THJ4": -0.03, "THJ3": 0.03, "THJ2": -0.09, "THJ1": -0.14, "THJ0": -1.57}, 7),
    ]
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


class PerturbedHand(ScriptedHand):
    """The scripted hand with its keyframes, timing and every action perturbed, so that contacts vary
    from episode to episode (for pretraining corpora; it succeeds less often than the plain one).

    ``scale`` in normalised action units: each keyframe target moves by N(0, scale) per actuator, each
    segment's duration by a factor in [1 - scale, 1 + scale], and every action by N(0, scale / 2)."""

    def __init__(self, env: DexTaskEnv, rng: np.random.Generator, scale: float):
        super().__init__(env)
        if not 0.0 <= scale <= 1.0:
            raise ValueError(f"perturbation scale must be within [0, 1], got {scale}")
        self._rng, self._scale = rng, scale
        self._poses = [np.clip(p + rng.normal(0, scale, p.shape), -1, 1) for p in self._poses]
        self._steps = [max(1, int(round(n * rng.uniform(1 - scale, 1 + scale)))) for n in self._steps]

    def __call__(self, obs: dict | None = None) -> np.ndarray:
        a = super().__call__(obs)
        return np.clip(a + self._rng.normal(0, self._scale / 2, a.shape), -1, 1).astype(np.float32)
