"""What a training run reports and keeps: metrics rows, TensorBoard scalars, checkpoints, the curve, progress.

A stable-baselines3 callback. Checkpoints are written to a temporary directory, renamed into place, then
``latest.json`` is replaced: a kill -9 at any moment leaves the previous checkpoint loadable and resumable.
On resume, ``metrics.csv`` is cut back to the checkpoint's step so that no row is written twice.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import sys
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from vtdata.jsonio import write_json
from vtpolicy import policy as policy_io

METRICS = "metrics.csv"
COLUMNS = ("step", "episodes", "success_rate", "return_mean", "length_mean", "steps_per_s", "wall_s")
WINDOW = 100
"""Success rate and return are over the last WINDOW finished training episodes (per task: of that task)."""


def columns(tasks: list[str] | None, curriculum: bool = False) -> tuple[str, ...]:
    """metrics.csv's columns: multitask runs add ``success_<task>`` per task, a goal curriculum ``goal_scale``
    (the success rate is then at that fraction of the goal)."""
    return COLUMNS + tuple(f"success_{t}" for t in dict.fromkeys(tasks or [])) + (("goal_scale",) if curriculum else ())


def read_metrics(path: str | Path) -> dict[str, np.ndarray]:
    """metrics.csv as columns of floats."""
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        names = reader.fieldnames or COLUMNS
    return {c: np.array([float(r[c]) if r[c] not in ("", "nan") else np.nan for r in rows]) for c in names}


def plot_curve(metrics_csv: str | Path, out_png: str | Path, title: str = "") -> None:
    from vtpolicy.figures import pyplot, save_figure

    plt = pyplot()
    m = read_metrics(metrics_csv)
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    per_task = [c for c in m if c.startswith("success_") and c != "success_rate"]
    a.plot(m["step"], m["success_rate"], color="tab:green", label="all" if per_task else "success")
    for c in per_task:
        a.plot(m["step"], m[c], lw=0.9, label=c.removeprefix("success_"))
    if "goal_scale" in m:
        a.plot(m["step"], m["goal_scale"], color="0.4", ls="--", lw=0.9, label="goal scale (curriculum)")
    if per_task or "goal_scale" in m:
        a.legend(fontsize=7)
    a.set(xlabel="environment steps", ylabel=f"success rate (last {WINDOW} episodes)", ylim=(-0.02, 1.02))
    b.plot(m["step"], m["return_mean"], color="tab:blue")
    b.set(xlabel="environment steps", ylabel="episode return")
    for ax in (a, b):
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, out_png)


class ExpertMonitor(BaseCallback):
    def __init__(self, run: Path, cfg, export: Callable[[Path], None], start_dir: Path | None = None,
                 env_tasks: list[str] | None = None, curriculum=None):
        super().__init__()
        self.run, self.cfg, self.export = Path(run), cfg, export
        self.env_tasks = env_tasks
        self.curriculum = curriculum
        self.columns = columns(env_tasks, curriculum is not None)
        self.returns: deque[float] = deque(maxlen=WINDOW)
        self.lengths: deque[float] = deque(maxlen=WINDOW)
        self.successes: deque[float] = deque(maxlen=WINDOW)
        self.task_successes = {t: deque(maxlen=WINDOW) for t in dict.fromkeys(env_tasks or [])}
        self.episodes = 0
        self.wall0 = 0.0
        self.last_ckpt = 0
        self._bar = None
        self._last_line = 0.0
        self._t_rollout = time.perf_counter()
        self._steps_rollout = 0
        if start_dir is not None:
            state = json.loads((start_dir / "resume" / "state.json").read_text(encoding="utf-8"))
            self.episodes, self.wall0 = state["episodes"], state["wall_s"]
            self.returns.extend(state["returns"])
            self.lengths.extend(state["lengths"])
            self.successes.extend(state["successes"])
            for t, values in state.get("task_successes", {}).items():
                self.task_successes.setdefault(t, deque(maxlen=WINDOW)).extend(values)
            if curriculum is not None and "curriculum" in state:
                curriculum.load(state["curriculum"])
            self._cut_metrics(state["step"])
        self._t0 = time.perf_counter()

    # -- bookkeeping ---------------------------------------------------------------------------------
    def _cut_metrics(self, step: int) -> None:
        """Keep the rows up to the checkpoint's step (rewritten under a temporary name, then replaced)."""
        path = self.run / METRICS
        if not path.is_file():
            return
        with open(path, newline="", encoding="utf-8") as fh:
            rows = [r for r in csv.DictReader(fh) if int(float(r["step"])) <= step]
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=self.columns)
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, path)

    def _write_rows(self, rows: list[dict]) -> None:
        path = self.run / METRICS
        new = not path.is_file() or path.stat().st_size == 0
        with open(path, "w" if new else "a", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=self.columns)
            if new:
                w.writeheader()
            w.writerows(rows)

    def wall(self) -> float:
        return self.wall0 + time.perf_counter() - self._t0

    def _on_training_start(self) -> None:
        if self.curriculum is not None:
            self.training_env.env_method("set_goal_scale", self.curriculum.scale)
        self.last_ckpt = self.num_timesteps
        self._steps_rollout = self.num_timesteps
        if self.cfg.progress and sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=self.cfg.steps, initial=self.num_timesteps, unit="step", desc=self.cfg.task,
                             dynamic_ncols=True)

    def _on_rollout_start(self) -> None:
        # Checkpoints are taken here, after the previous rollout's PPO update (on_rollout_end comes before it)
        if self.num_timesteps - self.last_ckpt >= self.cfg.checkpoint_every:
            self.checkpoint()

    def _on_step(self) -> bool:
        for i, (info, done) in enumerate(zip(self.locals["infos"], self.locals["dones"])):
            if done and "episode" in info:
                self.episodes += 1
                self.returns.append(float(info["episode"]["r"]))
                self.lengths.append(float(info["episode"]["l"]))
                self.successes.append(float(bool(info.get("is_success", False))))
                if self.curriculum is not None:
                    self.curriculum.record(self.successes[-1])
                if self.env_tasks:
                    self.task_successes[self.env_tasks[i]].append(self.successes[-1])
        if self._bar is not None:
            self._bar.update(self.training_env.num_envs)
        return True

    def _on_rollout_end(self) -> None:
        now = time.perf_counter()
        rate = (self.num_timesteps - self._steps_rollout) / max(now - self._t_rollout, 1e-9)
        self._t_rollout, self._steps_rollout = now, self.num_timesteps
        row = {"step": self.num_timesteps, "episodes": self.episodes,
               "success_rate": _mean(self.successes), "return_mean": _mean(self.returns),
               "length_mean": _mean(self.lengths), "steps_per_s": round(rate, 1), "wall_s": round(self.wall(), 1)}
        row.update({f"success_{t}": _mean(v) for t, v in self.task_successes.items()})
        if self.curriculum is not None:
            row["goal_scale"] = self.curriculum.scale
            self.logger.record("expert/goal_scale", self.curriculum.scale)
            if self.curriculum.update():
                self.training_env.env_method("set_goal_scale", self.curriculum.scale)
                if self.cfg.progress:
                    print(f"{self.cfg.task}: step {self.num_timesteps}: goal scale raised to {self.curriculum.scale:g}",
                          flush=True)
        self._write_rows([row])
        for k in ("success_rate", "return_mean", "length_mean", *(f"success_{t}" for t in self.task_successes)):
            if not np.isnan(row[k]):
                self.logger.record(f"expert/{k}", row[k])
        if self._bar is not None:
            self._bar.set_postfix(success=f"{row['success_rate']:.2f}", ret=f"{row['return_mean']:.1f}")
        elif self.cfg.progress and now - self._last_line > 30:
            self._last_line = now
            print(f"{self.cfg.task}: step {self.num_timesteps}/{self.cfg.steps}  success {row['success_rate']:.2f}  "
                  f"return {row['return_mean']:.1f}  {rate:.0f} steps/s", flush=True)

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.close()

    # -- checkpoints ---------------------------------------------------------------------------------
    def checkpoint(self) -> Path:
        step = self.model.num_timesteps
        path = self.run / "checkpoints" / f"step_{step:09d}"
        tmp = path.with_name(path.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        self.export(tmp)  # writes tmp/ (policy.json, policy.safetensors, provenance.json) atomically
        (tmp / "resume").mkdir()
        from vtpolicy.experts import resume
        from vtpolicy.experts.vecenv import save_norm

        resume.save(self.model, tmp / "resume")
        save_norm(self.model.get_env(), tmp / "resume" / "norm.safetensors")
        state = {"step": step, "episodes": self.episodes, "wall_s": self.wall(), "returns": list(self.returns),
                 "lengths": list(self.lengths), "successes": list(self.successes),
                 "task_successes": {t: list(v) for t, v in self.task_successes.items()}}
        if self.curriculum is not None:
            state["curriculum"] = self.curriculum.state()
        write_json(tmp / "resume" / "state.json", state, indent=None, strict=False)  # in the temporary folder
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
        policy_io.mark_latest(self.run, path)
        self.last_ckpt = step
        self._prune(path)
        if (self.run / METRICS).is_file():
            plot_curve(self.run / METRICS, self.run / "learning_curve.png",
                       f"{self.cfg.task} · {self.cfg.obs} expert · seed {self.cfg.seed}")
        return path

    def _prune(self, keep_path: Path) -> None:
        ckpts = sorted(p for p in (self.run / "checkpoints").glob("step_*") if not p.name.endswith(".tmp"))
        for p in ckpts[:-max(self.cfg.keep, 1)]:
            if p != keep_path:
                shutil.rmtree(p, ignore_errors=True)


def _mean(values) -> float:
    return float(np.mean(values)) if len(values) else float("nan")
