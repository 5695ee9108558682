"""One DAgger round: the student acts in every task, each task's expert labels the states it visits, and
the round is written as its own store through ``vtdata.Writer`` (one session per episode).

With probability ``beta`` (per environment and step) the expert's action is executed instead of the
student's; the frames record both (``action``: the student's, ``expert_action``: the label) and which one
ran is in the session's ``options``. Each expert reads its own observation type from the same step: a
state expert the privileged state, a ``vt`` expert ``h_IPL`` -- computed once when student and expert
share the encoder. Episodes of a task run in lock-step in ``envs`` worker processes; each episode's
reset seed and its stream of beta draws come from (seed, round, task, episode), whatever ``envs`` is.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vtdata.store.record import SessionRecord
from vtdata.store.shard import Frame, npy_bytes
from vtdata.store.writer import Writer
from vtdata.tasks import task_info
from vtpolicy.envs import make_vec


def episode_seed(seed: int, round_: int, task: str, episode: int) -> int:
    return int(np.random.SeedSequence([seed, round_, task_info(task).id, episode]).generate_state(1)[0])


@dataclass
class TaskRound:
    task: str
    episodes: int = 0
    successes: int = 0
    frames: int = 0
    expert_steps: int = 0

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes if self.episodes else 0.0


@dataclass
class RoundResult:
    round: int
    beta: float
    tasks: dict[str, TaskRound] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"round": self.round, "beta": self.beta,
                "tasks": {t: dict(r.__dict__, success_rate=r.success_rate) for t, r in self.tasks.items()}}


def shared_features(student, expert) -> bool:
    """Whether the expert's features of an observation are the student's (same type and encoder)."""
    a, b = student.features, expert.features
    same_encoder = (a.encoder is None and b.encoder is None) or (
        a.encoder is not None and b.encoder is not None and a.encoder.sha256 == b.encoder.sha256)
    return a.obs_type == b.obs_type and same_encoder


def collect_round(student, experts: dict, store: Path, round_: int, beta: float, episodes: int, envs: int,
                  seed: int, env_kwargs: dict, jpeg_quality: int = 90,
                  progress: Callable[[int], None] | None = None, ray: bool = False,
                  ray_address: str | None = None) -> RoundResult:
    """Run ``episodes`` episodes per expert task and write them to the store at ``store`` (a folder or
    a URL). ``ray``: each task's episodes run as a Ray task (its own ``envs`` environments) on the
    cluster at ``ray_address`` (or a local one); the driver writes the same store as without."""
    image_size = max(student.image_size, *(e.image_size for e in experts.values()))
    sizes = {p.image_size for p in [student, *experts.values()] if p.image_size}
    if len(sizes) > 1:
        raise ValueError(f"the student and experts need cameras of different sizes ({sorted(sizes)} px); "
                         "use encoders of one image size")
    result = RoundResult(round_, beta)
    tasks = sorted(experts, key=lambda t: task_info(t).id)
    args = (episodes, min(envs, episodes), seed, round_, beta, jpeg_quality, image_size, env_kwargs)
    with Writer(store, created_by="vtpolicy distill", image_size=(image_size, image_size) if image_size else None) as w:
        if ray or ray_address:
            from vtpolicy.distill.cluster import task_episodes_ray

            per_task = task_episodes_ray(task_episodes, student, experts, tasks, args, progress, ray_address)
        else:
            per_task = (task_episodes(student, experts[t], t, *args, progress=progress) for t in tasks)
        for task, eps in zip(tasks, per_task):
            result.tasks[task] = tr = TaskRound(task)
            for ep in eps:
                w.add_session(ep.session, ep.frames)
                tr.episodes += 1
                tr.successes += int(ep.success)
                tr.frames += len(ep.frames)
                tr.expert_steps += ep.expert_steps
    return result


def task_episodes(student, expert, task: str, episodes: int, n: int, seed: int, round_: int, beta: float,
                  jpeg_quality: int, image_size: int, env_kwargs: dict, progress=None) -> list[_Episode]:
    """The round's ``episodes`` episodes of ``task`` in ``n`` vector environments, in episode order."""
    venv = make_vec(task, n, split="train", image_size=image_size, **env_kwargs)
    out: list[_Episode] = []
    try:
        dt_ns = int(round(1e9 / venv.get_attr("config")[0].control_hz))
        for start in range(0, episodes, n):
            ids = list(range(start, min(start + n, episodes)))
            out += _run_chunk(student, expert, venv, task, ids, n, seed, round_, beta, jpeg_quality, dt_ns, progress)
    finally:
        venv.close()
    return out


@dataclass
class _Episode:
    session: SessionRecord  # its span, success, image size and options are set when the episode ends
    frames: list[Frame]
    success: bool = False
    expert_steps: int = 0


def _run_chunk(student, expert, venv, task: str, ids: list[int], n: int, seed: int, round_: int, beta: float,
               jpeg_quality: int, dt_ns: int, progress) -> list[_Episode]:
    seeds = [episode_seed(seed, round_, task, i) for i in ids]
    obs, _ = venv.reset(seed=seeds + [seeds[-1]] * (n - len(ids)))  # padding envs: run, never recorded
    live = np.zeros(n, bool)
    live[:len(ids)] = True
    objects = venv.get_attr("variant")
    eps = [_Episode(_session_record(task, objects[k].name, seeds[k], round_, seed, i, beta), []) for k, i in enumerate(ids)]
    draws = [np.random.default_rng([s, 1]) for s in seeds]  # beta's coin of each episode, step by step
    share = shared_features(student, expert)
    enc = student.features.encoder  # features [h_IPL; proprio]: h_IPL is stored with each frame
    task_id = task_info(task).id
    step = 0
    while live.any():
        feats = student.features(obs)
        h_ipl = feats[:, :enc.embed_dim] if enc is not None else None
        a_student = student.act(obs, feats)
        a_expert = expert.act(obs, feats if share else None)
        use_expert = np.zeros(n, bool)
        use_expert[:len(ids)] = [d.random() < beta for d in draws]
        action = np.where(use_expert[:, None], a_expert, a_student).astype(np.float32)
        rows = []
        for k in np.flatnonzero(live):
            rows.append((k, _frame(obs, k, step, dt_ns, task_id, round_, a_student[k], a_expert[k],
                                   None if h_ipl is None else h_ipl[k], jpeg_quality)))
            eps[k].expert_steps += int(use_expert[k])
        obs, reward, terminated, truncated, info = venv.step(action)
        done = (terminated | truncated) & live
        for k, frame in rows:
            frame.row.update(reward=float(reward[k]), is_last=bool(done[k]), is_terminal=bool(terminated[k]))
            eps[k].frames.append(frame)
        success = np.asarray(info.get("is_success", np.zeros(n, bool)), bool)
        for k in np.flatnonzero(done):
            eps[k].success = bool(success[k])
        live &= ~done
        step += 1
        if progress is not None:
            progress(len(rows))
    for ep in eps:
        end = (len(ep.frames) - 1) * dt_ns
        ep.session.end_ns, ep.session.duration_s, ep.session.success = end, end / 1e9, ep.success
        ep.session.image_height = ep.session.image_width = _side(ep.frames)
        ep.session.options = json.dumps({"beta": beta, "expert_steps": ep.expert_steps}, sort_keys=True)
    return eps


def _side(frames: list[Frame]) -> int:
    jpg = frames[0].members.get("jpg") if frames else None
    if not jpg:
        return 0
    from vtdata.images import jpeg_size

    return jpeg_size(jpg)[0]


def _session_record(task: str, obj: str, reset_seed: int, round_: int, seed: int, episode: int,
                    beta: float) -> SessionRecord:
    """An episode's session as it starts (its end is not known yet: no span, image size or options)."""
    sid = hashlib.sha256(f"dagger/{seed}/{round_}/{task}/{episode}/{reset_seed}".encode()).hexdigest()[:16]
    return SessionRecord.written(session_id=sid, kind="dagger", source_path=f"round {round_}", task=task,
                                 task_id=task_info(task).id, object=obj, layout="glove20", round=round_, seed=reset_seed,
                                 end_ns=0, duration_s=0.0, image_height=0, image_width=0, options="{}")


def _frame(obs: dict, k: int, step: int, dt_ns: int, task_id: int, round_: int, a_student: np.ndarray,
           a_expert: np.ndarray, h_ipl: np.ndarray | None, jpeg_quality: int) -> Frame:
    tactile = np.asarray(obs["tactile"][k], np.uint8)
    row = {"timestamp_ns": step * dt_ns, "task_id": task_id, "tactile": tactile.tolist(),
           "tactile_raw": np.asarray(obs["tactile_force"][k], np.float32).tolist(),
           "proprio": np.asarray(obs["proprio"][k], np.float32).tolist(),
           "state": np.asarray(obs["state"][k], np.float32).tolist(),
           "action": a_student.tolist(), "expert_action": a_expert.tolist(), "episode_step": step,
           "is_first": step == 0, "round": round_}
    if h_ipl is not None:
        row["h_ipl"] = np.asarray(h_ipl, np.float32).tolist()
    if "image" in obs:
        ok, jpg = cv2.imencode(".jpg", np.ascontiguousarray(obs["image"][k][:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        members = {"jpg": jpg.tobytes()}
    else:
        members = {"tactile.npy": npy_bytes(tactile)}
    return Frame(row, members)
