"""Re-render the task pictures of docs/tasks: the egocentric camera at 224 px, seed 0, the first training
object, 20 steps into the scripted hand's cycle.

    MUJOCO_GL=egl python docs/tasks/render.py
"""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402

from vtpolicy.envs import TASKS, make  # noqa: E402
from vtpolicy.scripted import ScriptedHand  # noqa: E402

HERE = Path(__file__).resolve().parent

if __name__ == "__main__":
    for task in TASKS:
        env = make(task, image_size=224)
        hand = ScriptedHand(env)
        obs, _ = env.reset(seed=0)
        for _ in range(20):
            obs, *_ = env.step(hand(obs))
        cv2.imwrite(str(HERE / f"{task}.png"), obs["image"][:, :, ::-1])
        env.close()
        print(HERE / f"{task}.png")
