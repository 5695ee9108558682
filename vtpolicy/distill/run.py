"""``vtpolicy distill``: online multitask imitation (DAgger) of per-task experts into one student.

A run directory::

    distill_config.json       the DistillConfig of the run
    rounds/round_NNN/         round NNN as a vtdex store (one session per episode); rounds/round_NNN.json its summary
    checkpoints/round_NNN/    the student after training on rounds 0..NNN (policy-run format), latest.json
    metrics.csv, tb/          per round: frames, loss, per-task success of the round's rollouts
    rounds.png                per-task success and loss against the round

Round ``r`` is collected by the student of round ``r - 1`` (round 0: a freshly initialised one) and the
student is then retrained on ``vtdata.open([round_0, ..., round_r])``. A round's store is written under a
temporary name, validated and renamed into place, and its checkpoint written likewise, so after a crash
or kill -9 the same command reuses every finished round and continues with the next.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from safetensors.torch import load_file

import vtdata
from vtdata.jsonio import write_json
from vtdata.store.files import sha256_file
from vtdata.store.validate import validate_store
from vtdata.tasks import task_info
from vtpolicy import policy as policy_io
from vtpolicy.distill.collect import RoundResult, TaskRound, collect_round
from vtpolicy.distill.student import StudentSpec, feature_stats, fit, new_net, policy_config, student_policy
from vtpolicy.features import Features
from vtpolicy.nets import parse_hidden
from vtpolicy.runs import pin_encoder, start_run, write_config

if TYPE_CHECKING:
    from vtmae.checkpoint import EncoderRef

CONFIG, METRICS = "distill_config.json", "metrics.csv"


@dataclass
class DistillConfig:
    experts: list[str]
    out: str
    obs: str = "state"
    encoder: str | None = None
    rounds: int = 5
    steps_per_round: int = 30_000
    """Environment steps per round over all tasks (whole episodes: rounded up per task)."""
    envs: int = 2
    """Environments per task, one process each."""
    beta: list[float] = field(default_factory=lambda: [0.0])
    """Probability that the expert's action runs instead of the student's, per round (the last repeats)."""
    hidden: str = "paper"
    activation: str = "elu"
    train_steps: int = 2000
    """Gradient steps after each round, on the aggregate of all rounds so far."""
    batch_size: int = 256
    lr: float = 1e-3
    seed: int = 0
    workers: int = 2
    """Loader worker processes for training (benchmarks/distill_step.py: the student waits 10 % of its step
    for data with none, 4 % with two)."""
    randomize: bool = True
    env: dict[str, Any] = field(default_factory=dict)
    progress: bool = True
    ray: bool = False
    """Each task's rollouts of a round as a Ray task (a local cluster unless ``ray_address``)."""
    ray_address: str | None = None

    def beta_of(self, round_: int) -> float:
        return float(self.beta[min(round_, len(self.beta) - 1)])

    def env_kwargs(self) -> dict[str, Any]:
        return {"randomization": {"enabled": bool(self.randomize)}, **self.env}


class RunMismatch(ValueError):
    pass


def _round_name(r: int) -> str:
    return f"round_{r:03d}"


def load_experts(runs: list[str]) -> dict[str, policy_io.Policy]:
    experts: dict[str, policy_io.Policy] = {}
    for run in runs:
        p = policy_io.load(run)
        if len(p.tasks) != 1:
            raise ValueError(f"{run}: an expert is trained on one task; this policy has {p.tasks}")
        if p.tasks[0] in experts:
            raise ValueError(f"two experts for task {p.tasks[0]}: {experts[p.tasks[0]].name} and {run}")
        experts[p.tasks[0]] = p
    return experts


def experts_joint_speed(experts: dict[str, policy_io.Policy]) -> float | None:
    """The joint speed limit the experts were trained under (``EnvConfig.max_joint_speed``): the rounds run
    the same hand. Experts trained under different limits cannot label one student's rounds."""
    speeds = {name: (e.config.get("env") or {}).get("max_joint_speed") for name, e in experts.items()}
    if len(set(speeds.values())) > 1:
        raise ValueError("the experts were trained with different --max-joint-speed: "
                         + ", ".join(f"{t} {v if v is not None else 'none'}" for t, v in sorted(speeds.items())))
    return next(iter(speeds.values()), None)


def prepare(cfg: DistillConfig, overwrite: bool) -> tuple[DistillConfig, EncoderRef | None]:
    """Create the run directory, or check that an existing run is the same run (then it is resumed); the
    run's config and its encoder's handle."""
    out = Path(cfg.out)
    encoder = pin_encoder(cfg.encoder)
    cfg = dataclasses.replace(cfg, encoder=encoder.path if encoder else cfg.encoder,
                              experts=[str(policy_io.resolve(e).resolve()) for e in cfg.experts])
    if (out / CONFIG).is_file() and not overwrite:
        saved = json.loads((out / CONFIG).read_text(encoding="utf-8"))
        mine = dataclasses.asdict(cfg)
        keep = ("out", "progress", "rounds", "workers", "ray", "ray_address")  # what may change between a run and its continuation
        diff = sorted(k for k in mine if k not in keep and saved.get(k) != mine[k])
        if diff:
            raise RunMismatch(f"{out} holds a distill run with other settings ({', '.join(diff)}); "
                              "use another --out, or --overwrite to start over")
        return cfg, encoder
    start_run(out, CONFIG, "distill", overwrite, RunMismatch, f"{out} is not empty and holds no distill run ({CONFIG})")
    write_config(out, CONFIG, cfg)
    return cfg, encoder


def finished_round(out: Path, r: int) -> bool:
    return (out / "checkpoints" / _round_name(r) / policy_io.POLICY_JSON).is_file()


def distill(cfg: DistillConfig, overwrite: bool = False, command: list[str] | None = None, log=print) -> Path:
    """Run (or continue) the rounds; returns the final student's policy directory."""
    cfg, encoder = prepare(cfg, overwrite)
    out = Path(cfg.out)
    torch.set_num_threads(1)
    experts = load_experts(cfg.experts)
    if (speed := experts_joint_speed(experts)) is not None and "max_joint_speed" not in cfg.env:
        cfg = dataclasses.replace(cfg, env={**cfg.env, "max_joint_speed": speed})  # the hand the experts move
    tasks = sorted(experts, key=lambda t: task_info(t).id)
    features = Features(cfg.obs, encoder)
    spec = StudentSpec(cfg.obs, parse_hidden(cfg.hidden), cfg.activation)
    out_dim = next(iter(experts.values())).config["net"]["out_dim"]
    per_task = max(1, -(-cfg.steps_per_round // len(tasks)))  # steps per task, whole episodes
    episode_steps = int(cfg.env.get("episode_steps") or 600)
    episodes = max(1, -(-per_task // episode_steps))
    (out / "rounds").mkdir(exist_ok=True)
    (out / "checkpoints").mkdir(exist_ok=True)
    last = None
    for r in range(cfg.rounds):
        if finished_round(out, r):
            last = out / "checkpoints" / _round_name(r)
            continue
        t0 = time.monotonic()
        net, mean, var = _student_state(last, features, spec, out_dim, cfg.seed)
        training = {"algorithm": "DAgger (online multitask imitation)", "round": r, "rounds": cfg.rounds,
                    "seed": cfg.seed, "beta": cfg.beta, "train_steps": cfg.train_steps, "batch_size": cfg.batch_size,
                    "lr": cfg.lr, "steps_per_round": cfg.steps_per_round, "experts": cfg.experts}
        config = policy_config(features, spec, tasks, out_dim, cfg.env_kwargs(), training)
        student = student_policy(config, net, mean, var, features)
        result = _round_store(out, r, student, experts, cfg, episodes, log)
        stores = [out / "rounds" / _round_name(k) for k in range(r + 1)]
        ds = vtdata.open(stores)
        mean, var = feature_stats(ds, cfg.obs)
        fitted = fit(net, ds, cfg.obs, mean, var, cfg.train_steps, cfg.batch_size, cfg.lr, seed=cfg.seed * 1000 + r,
                     workers=cfg.workers, progress=_bar(cfg, cfg.train_steps, f"round {r}: train", "step"))
        frames = len(ds)
        ds.close()
        prov = policy_io.provenance(command, stores=[_store_entry(s) for s in stores])
        ckpt = out / "checkpoints" / _round_name(r)
        policy_io.save_policy(ckpt, config, net, mean, var, prov)
        policy_io.mark_latest(out, ckpt)
        last = ckpt
        _log_round(out, r, result, fitted, frames, time.monotonic() - t0)
        rates = ", ".join(f"{t} {x.success_rate:.2f}" for t, x in result.tasks.items())
        log(f"round {r}: {frames} frames in the aggregate, loss {fitted.loss_first:.4f} -> {fitted.loss_last:.4f}; "
            f"rollout success {rates}")
    if last is None:
        raise ValueError("--rounds must be at least 1")
    _plot(out)
    return last


def _student_state(last: Path | None, features: Features, spec: StudentSpec, out_dim: int, seed: int):
    net = new_net(features, spec, out_dim, seed)
    dim = net.net[0].in_features  # features + task one-hot
    if last is None:
        return net, np.zeros(dim, np.float32), np.ones(dim, np.float32)
    tensors = load_file(str(last / policy_io.WEIGHTS))
    mean, var = tensors.pop("obs_norm.mean").numpy(), tensors.pop("obs_norm.var").numpy()
    net.load_state_dict(tensors, strict=True)
    return net, mean, var


def _round_store(out: Path, r: int, student, experts, cfg: DistillConfig, episodes: int, log) -> RoundResult:
    """The round's store: reused when complete and valid, otherwise (re)collected under a temporary name."""
    final = out / "rounds" / _round_name(r)
    summary = final.with_suffix(".json")
    if final.is_dir() and summary.is_file():
        problems = validate_store(final, check_images=False)
        if not problems:
            doc = json.loads(summary.read_text(encoding="utf-8"))
            res = RoundResult(doc["round"], doc["beta"])
            for t, d in doc["tasks"].items():
                res.tasks[t] = TaskRound(t, d["episodes"], d["successes"], d["frames"], d["expert_steps"])
            log(f"round {r}: reusing {final} (written before)")
            return res
        log(f"round {r}: {final} is not a valid store ({problems[0]}); collecting it again")
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.rmtree(final, ignore_errors=True)
    total = episodes * len(experts) * int(cfg.env.get("episode_steps") or 600)
    bar = _bar(cfg, total, f"round {r}: collect", "frame")
    result = collect_round(student, experts, tmp, r, cfg.beta_of(r), episodes, cfg.envs, cfg.seed, cfg.env_kwargs(),
                           progress=bar, ray=cfg.ray, ray_address=cfg.ray_address)
    problems = validate_store(tmp)
    if problems:
        raise RuntimeError(f"round {r}: the store written to {tmp} does not validate: {problems[0]}")
    tmp.rename(final)
    write_json(summary, result.as_dict())
    return result


def _store_entry(store: Path) -> dict:
    from vtdata.store.manifest import MANIFEST

    return {"store": str(store), "manifest_sha256": sha256_file(store / MANIFEST)}


def _bar(cfg: DistillConfig, total: int, desc: str, unit: str):
    """A progress callback (``n`` more done): a tqdm bar on a terminal, a line every 30 s otherwise."""
    if not cfg.progress:
        return None
    if sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=total, desc=desc, unit=unit, leave=False)

        def update(n: int) -> None:
            bar.update(n)
            if bar.n >= total:
                bar.close()
        return update
    state = {"n": 0, "t": time.monotonic()}

    def line(n: int) -> None:
        state["n"] += n
        if time.monotonic() - state["t"] > 30:
            state["t"] = time.monotonic()
            print(f"{desc}: {state['n']}/{total} {unit}s", file=sys.stderr, flush=True)
    return line


# -- metrics ------------------------------------------------------------------------------------------------
def _log_round(out: Path, r: int, result: RoundResult, fitted, frames: int, wall_s: float) -> None:
    row = {"round": r, "beta": result.beta, "frames": frames, "train_steps": fitted.steps,
           "loss_first": round(fitted.loss_first, 6), "loss_last": round(fitted.loss_last, 6),
           "success_mean": round(float(np.mean([t.success_rate for t in result.tasks.values()])), 4),
           **{f"success_{t}": round(x.success_rate, 4) for t, x in result.tasks.items()}, "wall_s": round(wall_s, 1)}
    path = out / METRICS
    rows = []
    if path.is_file():
        with open(path, newline="", encoding="utf-8") as fh:
            rows = [x for x in csv.DictReader(fh) if int(x["round"]) < r]  # a round redone replaces its row
    rows.append(row)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(row))
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)
    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(str(out / "tb")) as tb:
        for k, v in row.items():
            if k != "round":
                tb.add_scalar(k.replace("success_", "success/"), float(v), r)


def read_metrics(out: str | Path) -> list[dict]:
    with open(Path(out) / METRICS, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _plot(out: Path) -> None:
    from vtpolicy.figures import pyplot, save_figure

    rows = read_metrics(out)
    if not rows:
        return
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    x = [int(r["round"]) for r in rows]
    for k in rows[0]:
        if k.startswith("success_") and k != "success_mean":
            a.plot(x, [float(r[k]) for r in rows], marker="o", label=k[len("success_"):])
    a.plot(x, [float(r["success_mean"]) for r in rows], color="k", lw=2, label="mean")
    a.set(xlabel="round (rollouts of the previous round's student)", ylabel="rollout success", ylim=(-0.02, 1.02))
    a.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))  # lines at 1.0 overlap: keep them visible
    b.plot(x, [float(r["loss_last"]) for r in rows], marker="o")
    b.set(xlabel="round", ylabel="MSE to the experts (end of training)", yscale="log")
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.set_xticks(x)
    fig.tight_layout()
    save_figure(fig, out / "rounds.png")
