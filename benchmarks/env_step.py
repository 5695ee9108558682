"""Environment step throughput against raw MuJoCo on the same compiled model, in the same run.

Baselines: ``mujoco.mj_step`` × substeps (physics) and the same plus ``Renderer.render`` of the
egocentric camera (physics + camera). The environment adds action mapping, touch/proprio reads,
reward and the observation dict; targets: ≥ 0.85 × baseline with a 128 px camera, ≥ 0.9 × without.
One process, so the figures are steps/s per core.

    MUJOCO_GL=egl python benchmarks/env_step.py [--tasks bottle_cap ...] [--steps 300] [--size 128]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: it picks its GL backend then

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from vtpolicy.envs import TASKS, make  # noqa: E402


def _actions(n: int, nu: int, seed: int = 0) -> np.ndarray:
    """A smooth random action sequence, so that fingers move and make contact like a policy would."""
    rng = np.random.default_rng(seed)
    return np.clip(np.cumsum(rng.normal(0, 0.1, (n, nu)), axis=0), -1, 1).astype(np.float32)


def _raw(env, actions: np.ndarray, render: bool) -> float:
    """Steps/s of raw MuJoCo: mapped controls, mj_step × substeps (+ render), on env's compiled model."""
    m = env.model
    d = mujoco.MjData(m)
    env.reset(seed=0)
    mujoco.mj_copyData(d, m, env.data)
    ctrl = env._ctrl_mid + actions.astype(np.float64) * env._ctrl_half
    renderer = mujoco.Renderer(m, env.config.image_size, env.config.image_size) if render else None
    cam = m.camera("ego").id
    t = time.perf_counter()
    for c in ctrl:
        d.ctrl[:] = c
        mujoco.mj_step(m, d, nstep=env.substeps)
        if renderer is not None:
            renderer.update_scene(d, camera=cam)
            renderer.render()
    dt = time.perf_counter() - t
    if renderer is not None:
        renderer.close()
    return len(ctrl) / dt


def _env(env, actions: np.ndarray) -> float:
    env.reset(seed=0)
    t = time.perf_counter()
    for a in actions:
        env.step(a)  # episodes are longer than the benchmark, so no reset inside the timed loop
    return len(actions) / (time.perf_counter() - t)


def measure(task: str, steps: int, size: int, repeats: int = 3) -> dict[str, float]:
    """Best of ``repeats`` for each of the four loops (interleaved, so drifts hit all alike)."""
    cam_env, state_env = make(task, image_size=size), make(task, image_size=0)
    cam_env.model.vis.quality.offsamples = 0
    actions = _actions(steps, cam_env.action_space.shape[0])
    best = {"raw_physics": 0.0, "env_no_camera": 0.0, "raw_physics_render": 0.0, "env_camera": 0.0}
    for _ in range(repeats):
        best["raw_physics"] = max(best["raw_physics"], _raw(state_env, actions, render=False))
        best["env_no_camera"] = max(best["env_no_camera"], _env(state_env, actions))
        best["raw_physics_render"] = max(best["raw_physics_render"], _raw(cam_env, actions, render=True))
        best["env_camera"] = max(best["env_camera"], _env(cam_env, actions))
    cam_env.close()
    state_env.close()
    return best


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    print(f"steps/s per core (one process), {args.steps} control steps at 60 Hz, camera {args.size} px")
    head = f"{'task':<18} {'raw phys':>9} {'env':>9} {'ratio':>6} | {'raw+render':>10} {'env+cam':>9} {'ratio':>6}"
    print(head)
    print("-" * len(head))
    worst = [np.inf, np.inf]
    for task in args.tasks:
        r = measure(task, args.steps, args.size, args.repeats)
        a = r["env_no_camera"] / r["raw_physics"]
        b = r["env_camera"] / r["raw_physics_render"]
        worst = [min(worst[0], a), min(worst[1], b)]
        print(f"{task:<18} {r['raw_physics']:>9.0f} {r['env_no_camera']:>9.0f} {a:>6.2f} | "
              f"{r['raw_physics_render']:>10.0f} {r['env_camera']:>9.0f} {b:>6.2f}")
    print(f"worst ratios: no camera {worst[0]:.2f} (target >= 0.90), camera {worst[1]:.2f} (target >= 0.85)")


if __name__ == "__main__":
    main()
