"""Record simulated demonstrations as glove-like recordings (``vtpolicy demos``).

Each episode becomes one recording, written through ``vtdata.recording`` exactly like a glove session:
egocentric JPEG frames at 30 Hz, tactile at 200 Hz as glove volts (the contact force in newtons
through the layout's calibration law, so that ``vtdata ingest`` with its default profile treats them
like glove data), hand joints at 60 Hz, per-frame hand/object segmentation masks, and the hand's commanded
actions: one ``sensor_msgs/JointState`` per control step on the profile's ``actions`` topic (``/hand/action``;
names: the actuators, position: the 20 values the policy sent, normalised to each actuator's control range
as the env's action space), stamped at the step's start -- the time of the observation the action was
chosen from. ``vtdata ingest`` stores the action in force at each frame (the latest at or before it) in
the frames' ``action`` column, so a demo store feeds behaviour cloning like a DAgger round's.

The session info names the environment's contact threshold (``tactile_threshold_n``, newtons);
``vtdata ingest`` binarises such a session at that force (raw volts above the law at the threshold,
unless ``--threshold`` is given), so the store's binary tactile is the environment's ``force >
env.tactile_threshold`` -- not the glove's default normalised-volts threshold (about 0.26 N).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vtdata.jsonio import write_json
from vtdata.recording import open_recording
from vtpolicy.envs import make, objects
from vtpolicy.envs.objects import Split
from vtpolicy.scripted import PerturbedHand, ScriptedHand

CAMERA_HZ = 30
TACTILE_HZ = 200
PERTURB_STREAM = 0x5C1E
START_NS = 1_700_000_000 * 10**9
"""Recordings start at a fixed epoch, so that the same seed writes the same bytes."""


@dataclass
class EpisodeSummary:
    path: str
    task: str
    object: str
    seed: int
    steps: int
    success: bool
    progress: float
    frames: int
    tactile_samples: int

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def record_episode(task: str, out: str | Path, seed: int = 0, fmt: str = "mcap", object: str | None = None,
                   split: Split = "train", size: int = 224, episode_steps: int | None = None,
                   policy: Callable[[dict], np.ndarray] | None = None, jpeg_quality: int = 90,
                   tactile_threshold: float | None = None, randomize: bool = False,
                   perturb: float = 0.0) -> EpisodeSummary:
    """Run one episode (scripted hand unless ``policy`` is given) and write it to ``out`` (a file path).

    ``tactile_threshold`` (N) is the environment's contact threshold (None: the layout's 0.01 N); it is
    written to the session info, and ingest binarises at it. ``randomize`` switches the environment's
    domain randomisation on (colours, textures, lights, camera jitter, joint noise, threshold);
    ``perturb`` > 0 drives a :class:`~vtpolicy.scripted.PerturbedHand` of that scale (seeded by ``seed``)."""
    env = make(task, image_size=0, render_size=size, record_substeps=True, object=object, split=split,
               episode_steps=episode_steps, tactile_threshold=tactile_threshold, randomization=randomize)
    layout = env.layout
    if policy is not None:
        act = policy
    elif perturb > 0:
        act = PerturbedHand(env, np.random.default_rng([seed, PERTURB_STREAM]), perturb)
    else:
        act = ScriptedHand(env)
    obs, _ = env.reset(seed=seed)
    step_ns = int(round(env.control_dt * 1e9))
    sub_ns = step_ns / env.substeps
    tactile_ns = 10**9 // TACTILE_HZ
    camera_every = max(1, round(env.config.control_hz / CAMERA_HZ))
    frames = samples = 0
    next_tactile = 0
    with open_recording(out, fmt=fmt) as rec:
        rec.session_info({"kind": "sim", "task": task, "object": env.variant.name, "split": env.variant.split,
                          "layout": layout.id, "seed": seed, "control_hz": env.config.control_hz,
                          "tactile_threshold_n": env.tactile_threshold, "world": "sim",
                          **({"randomized": True} if randomize else {}), **({"perturb": perturb} if perturb else {})},
                         START_NS)
        rec.camera_info(START_NS, size, size, env.camera_matrix().ravel())

        def write_frame(t_ns: int) -> None:
            nonlocal frames
            rgb = env.render_camera()
            ok, jpeg = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            if not ok:
                raise RuntimeError("JPEG encoding failed")
            rec.image(START_NS + t_ns, jpeg.tobytes())
            rec.segmentation(START_NS + t_ns, env.render_segmentation())
            frames += 1

        write_frame(0)
        rec.joints(START_NS, env.joint_names, env.data.qpos[env._hand_qadr], env.data.qvel[env._hand_dadr])
        step = 0
        info = {"is_success": False, "progress": 0.0}
        while True:
            action = act(obs)
            rec.actions(START_NS + step * step_ns, env.actuator_names, action)
            obs, _, terminated, truncated, info = env.step(action)
            t0, step = step * step_ns, step + 1
            forces = env.last_substep_forces  # (substeps, 20) newtons
            # 200 Hz tactile: each tick takes the latest physics substep at or before it (sample and hold).
            while next_tactile < step * step_ns:
                k = min(int((next_tactile - t0) // sub_ns), env.substeps - 1)
                rec.tactile(START_NS + next_tactile, layout.calibration.volts(forces[max(k, 0)]).astype(np.float32))
                next_tactile += tactile_ns
                samples += 1
            t_ns = step * step_ns
            rec.joints(START_NS + t_ns, env.joint_names, env.data.qpos[env._hand_qadr], env.data.qvel[env._hand_dadr])
            if step % camera_every == 0:
                write_frame(t_ns)
            if terminated or truncated:
                break
    env.close()
    return EpisodeSummary(str(rec.path), task, env.variant.name, seed, step, bool(info["is_success"]),
                          float(info["progress"]), frames, samples)


def record(task: str, episodes: int, out: str | Path, fmt: str = "mcap", seed: int = 0, split: Split = "train",
           size: int = 224, episode_steps: int | None = None, randomize: bool = False, perturb: float = 0.0,
           workers: int = 1, progress: bool = False) -> list[EpisodeSummary]:
    """``episodes`` recordings into folder ``out``, cycling through the split's objects; seeds seed, seed+1, ...

    With ``workers`` > 1 the episodes are recorded in that many processes (each renders on its own EGL
    context; started with forkserver so that none is inherited). The recordings do not depend on it."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = objects(task, split)
    jobs = [dict(task=task, out=out / f"{task}_{names[i % len(names)]}_seed{seed + i}", seed=seed + i, fmt=fmt,
                 object=names[i % len(names)], split=split, size=size, episode_steps=episode_steps,
                 randomize=randomize, perturb=perturb) for i in range(episodes)]
    summaries = _run_jobs(jobs, workers, f"demos {task}", progress)
    write_json(out / f"{task}_summary.json", [s.as_dict() for s in summaries], strict=False)
    return summaries


def _one(job: dict) -> EpisodeSummary:
    return record_episode(**job)


def _run_jobs(jobs: list[dict], workers: int, desc: str, progress: bool) -> list[EpisodeSummary]:
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc=desc, unit="episode", disable=not progress)
    try:
        if workers <= 1:
            done = []
            for job in jobs:
                done.append(_one(job))
                bar.update(1)
            return done
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("forkserver")) as pool:
            futures = [pool.submit(_one, job) for job in jobs]
            for f in futures:
                f.add_done_callback(lambda _: bar.update(1))
            return [f.result() for f in futures]  # in job order, whatever order they finish in
    finally:
        bar.close()
