"""Episodes of any policy on the tasks: seeded, in vector environments, one code path for every kind.

A policy is anything with ``act(batch_of_observations) -> actions``, ``reset(mask)``, ``image_size`` and
``name`` (a loaded run from ``vtpolicy.load``, the scripted hand, a user's own). Episodes of one task and
object run in lock-step in ``envs`` worker processes; each episode's initial state, object and
randomisation come from its reset seed, derived from (evaluation seed, task, split, episode index), so
the same command gives the same episodes whatever ``envs`` is.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vtpolicy.envs import TASKS, make_vec, objects
from vtpolicy.envs.objects import SPLITS


@dataclass(frozen=True)
class Job:
    task: str
    split: str
    object: str
    seed: int
    """The evaluation seed (one of --seeds)."""
    episode: int
    """Index of the episode within (task, split, seed)."""
    lighting: tuple[tuple[str, float], ...] = ()

    @property
    def reset_seed(self) -> int:
        key = [self.seed, TASKS.index(self.task), SPLITS.index(self.split), self.episode]
        return int(np.random.SeedSequence(key).generate_state(1)[0])


@dataclass
class Episode:
    job: Job
    policy: str
    success: bool
    steps: int
    ret: float
    video: str | None = None
    peak_part_speed: float = float("nan")
    """The fastest the part moved in the episode (rad/s; the lever m/s), at control steps."""
    peak_hand_speed: float = float("nan")
    """The fastest any hand joint moved in the episode (rad/s), at control steps."""

    def row(self) -> dict[str, Any]:
        light = dict(self.job.lighting)
        return {"policy": self.policy, "task": self.job.task, "split": self.job.split, "object": self.job.object,
                "seed": self.job.seed, "episode": self.job.episode, "reset_seed": self.job.reset_seed,
                "success": int(self.success), "steps": self.steps, "return": round(self.ret, 4),
                "azimuth": light.get("azimuth"), "elevation": light.get("elevation"),
                "intensity": light.get("intensity"), "video": self.video,
                "peak_part_speed": round(self.peak_part_speed, 4), "peak_hand_speed": round(self.peak_hand_speed, 4)}


def plan(tasks: list[str], splits: list[str], seeds: list[int], episodes: int,
         lighting: dict[str, float] | None = None) -> list[Job]:
    """Jobs: for each task, split and seed, ``episodes`` episodes cycling through the split's objects."""
    light = tuple(sorted((lighting or {}).items()))
    jobs = []
    for task in tasks:
        for split in splits:
            names = objects(task, split)
            for seed in seeds:
                jobs += [Job(task, split, names[k % len(names)], seed, k, light) for k in range(episodes)]
    return jobs


@dataclass
class RolloutOptions:
    envs: int = 2
    episode_steps: int | None = None
    randomize: bool = False
    video_dir: Path | None = None
    video_per_group: int = 0
    """Record the first N episodes of each (task, split) as MP4 (under video_dir)."""
    env: dict[str, Any] = field(default_factory=dict)


def run(policy, jobs: list[Job], opts: RolloutOptions, progress=None) -> list[Episode]:
    """Run every job; results in the order of ``jobs``."""
    groups: dict[tuple, list[int]] = defaultdict(list)
    for i, job in enumerate(jobs):
        groups[(job.task, job.object, job.lighting)].append(i)
    results: list[Episode | None] = [None] * len(jobs)
    videos_left: dict[tuple[str, str], int] = defaultdict(lambda: opts.video_per_group)
    for (task, obj, light), idx in groups.items():
        n = min(opts.envs, len(idx))
        kwargs = {"image_size": policy.image_size, "randomization": {"enabled": opts.randomize}, **opts.env}
        action = (getattr(policy, "config", None) or {}).get("action", {})
        trained_env = (getattr(policy, "config", None) or {}).get("env") or {}
        if trained_env.get("max_joint_speed") is not None:  # the hand the policy learned to move
            kwargs["max_joint_speed"] = trained_env["max_joint_speed"]
        if action.get("mode", "absolute") != "absolute":
            kwargs["action_mode"] = action["mode"]
            kwargs.update({k: v for k, v in (policy.config.get("env") or {}).items() if k == "relative_step"})
        if light:
            kwargs["lighting"] = dict(light)
        if opts.episode_steps:
            kwargs["episode_steps"] = opts.episode_steps
        envs = make_vec(task, n, object=obj, split=jobs[idx[0]].split, **kwargs)
        try:
            for start in range(0, len(idx), n):
                chunk = idx[start:start + n]
                split = jobs[chunk[0]].split
                record = opts.video_dir is not None and videos_left[(task, split)] > 0
                if record:
                    videos_left[(task, split)] -= 1
                eps = _chunk(policy, envs, [jobs[i] for i in chunk], n, record)
                for i, ep in zip(chunk, eps):
                    results[i] = ep
                if record:
                    _write_video(opts.video_dir, eps[0], envs.metadata.get("render_fps", 60))
                if progress is not None:
                    progress(len(chunk))
        finally:
            envs.close()
    return results  # type: ignore[return-value]


def _chunk(policy, envs, jobs: list[Job], n: int, record: bool) -> list[Episode]:
    seeds = [j.reset_seed for j in jobs] + [jobs[-1].reset_seed] * (n - len(jobs))  # padding: ignored
    obs, _ = envs.reset(seed=seeds)
    policy.reset(np.ones(n, bool))
    live = np.zeros(n, bool)
    live[:len(jobs)] = True
    ret, steps, success = np.zeros(n), np.zeros(n, int), np.zeros(n, bool)
    part, hand = np.zeros(n), np.zeros(n)
    frames: list[np.ndarray] = []
    while live.any():
        if record and live[0]:
            frames.append(envs.call("render_camera")[0])
        obs, reward, terminated, truncated, info = envs.step(policy.act(obs))
        ret[live] += reward[live]
        steps[live] += 1
        if "part_speed" in info:  # a policy's own env may not report speeds
            np.maximum(part, np.where(live, info["part_speed"], 0.0), out=part)
            np.maximum(hand, np.where(live, info["hand_speed"], 0.0), out=hand)
        done = (terminated | truncated) & live
        if done.any():
            success[done] = np.asarray(info["is_success"], bool)[done]
            live &= ~done
    eps = [Episode(j, policy.name, bool(success[k]), int(steps[k]), float(ret[k]), None, float(part[k]), float(hand[k]))
           for k, j in enumerate(jobs)]
    if record:
        eps[0].video = frames  # type: ignore[assignment]  # replaced by the file name in _write_video
    return eps


def _write_video(out: Path, ep: Episode, fps: float) -> None:
    import hashlib

    from vtdata.names import path_name, safe_name
    from vtmae.figures import write_video

    frames = ep.video
    j = ep.job
    out.mkdir(parents=True, exist_ok=True)
    tag = hashlib.sha256(ep.policy.encode()).hexdigest()[:8]  # policy names may be long paths: short + unique
    name = (f"{safe_name(Path(ep.policy).name, 40)}-{tag}_{path_name(j.task)}_{j.split}_{path_name(j.object, 40)}"
            f"_seed{j.seed}_ep{j.episode}.mp4")
    path = write_video(out / name, list(frames), fps)  # type: ignore[arg-type]
    ep.video = path.name
