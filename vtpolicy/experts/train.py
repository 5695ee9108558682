"""``vtpolicy train-expert``: a per-task PPO expert (stable-baselines3) on state or h_IPL features.

``--task all`` trains one multitask PPO policy on every task with the one-hot task id appended (the
distillation issue's pure-RL baseline); ``--init POLICY`` starts PPO's actor from a trained policy of the
same network and inputs (a behaviour-cloned student: the IL + RL baseline) and keeps that policy's
observation normalisation (frozen), so the first rollouts act as the policy did.

Set-up lives here (config, environments, the PPO object, resume); the per-step bookkeeping (metrics,
checkpoints, the learning curve, progress) lives in :mod:`vtpolicy.experts.monitor`. A run directory::

    expert_config.json        the ExpertConfig of the run
    metrics.csv               one row per rollout: steps, episodes, success rate and return (last 100 episodes)
    tb/                       TensorBoard events (PPO's losses and the rows above)
    learning_curve.png        success rate and return against environment steps
    checkpoints/step_*/       policy.json + policy.safetensors + provenance.json (what load/eval read) and
                              resume/ (PPO's weights and Adam state, normalisation statistics as safetensors,
                              progress as JSON: :mod:`vtpolicy.experts.resume`; nothing pickled)
    latest.json               names the newest complete checkpoint
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from vtdata.store.files import sha256_file
from vtdata.tasks import task_names
from vtpolicy import policy as policy_io
from vtpolicy.features import Features
from vtpolicy.nets import ACTIVATIONS, MLP, parse_hidden
from vtpolicy.runs import pin_encoder, start_run, write_config

if TYPE_CHECKING:
    from vtmae.checkpoint import EncoderRef

CONFIG = "expert_config.json"
ALL = "all"
FROZEN = 1e12
"""Sample count given to the initial policy's normalisation statistics: updates no longer move them."""


@dataclass
class ExpertConfig:
    task: str
    """A task name, or ``all`` (multitask: every task, env ``i`` runs task ``i mod 5``)."""
    out: str
    obs: str = "state"
    encoder: str | None = None
    steps: int = 1_000_000
    envs: int = 4
    seed: int = 0
    hidden: str = "small"
    activation: str = "tanh"
    n_steps: int = 256
    """Rollout length per env between PPO updates."""
    batch_size: int = 256
    n_epochs: int = 5
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    log_std_init: float = -1.0
    """Initial log standard deviation of the Gaussian actions (actions live in [-1, 1])."""
    randomize: bool = True
    """Domain randomisation on during training (colours, textures, lights, camera, joint noise, threshold)."""
    env: dict[str, Any] = field(default_factory=dict)
    """Further EnvConfig options (e.g. episode_steps for quick tests)."""
    checkpoint_every: int = 50_000
    keep: int = 2
    device: str = "cpu"
    threads: int = 1
    """torch threads of the main process (the MLP is small; more threads contend with the env workers)."""
    encode_in: str = "auto"
    """Where ``vt|v|t`` features are computed: ``workers`` (each env's worker encodes its observation: the
    CPU's choice), ``main`` (one batched forward in the main process: an accelerator's), ``auto``: workers
    on the CPU, main otherwise (:mod:`vtpolicy.experts.vecenv`)."""

    def encode_place(self) -> str:
        if self.encode_in == "auto":
            return "workers" if self.device == "cpu" else "main"
        return self.encode_in
    progress: bool = True
    subprocess: bool = True
    init: str | None = None
    """A policy (run or directory) whose actor PPO starts from (the IL + RL baseline); pinned at creation."""
    goal_curriculum: float | None = None
    """Start success at this fraction of the task's goal, raised by ``curriculum_step`` whenever
    ``curriculum_promote`` of the last ``curriculum_window`` training episodes at the current fraction succeed
    (:mod:`vtpolicy.experts.curriculum`); None: the full goal throughout."""
    curriculum_step: float = 0.1
    curriculum_promote: float = 0.5
    curriculum_window: int = 100

    def curriculum(self):
        from vtpolicy.experts.curriculum import GoalCurriculum

        if self.goal_curriculum is None:
            return None
        return GoalCurriculum(self.goal_curriculum, self.curriculum_step, self.curriculum_promote,
                              self.curriculum_window)

    @property
    def tasks(self) -> list[str]:
        return task_names() if self.task == ALL else [self.task]

    @property
    def multitask(self) -> bool:
        return self.task == ALL

    def env_kwargs(self, image_size: int) -> dict[str, Any]:
        kw = {"image_size": image_size, "randomization": {"enabled": bool(self.randomize)}}
        kw.update(self.env)
        return kw


class RunExists(FileExistsError):
    pass


def prepare_run(cfg: ExpertConfig, resume: bool, overwrite: bool, steps_given: bool = True) -> ExpertConfig:
    """Check the run directory: a run there is refused unless resumed or overwritten.

    On resume the run's own config is used (its encoder checkpoint, resolved when the run was created),
    with this call's ``out`` (the run may have moved) and, when given, ``steps`` (to train longer)."""
    return _prepare_run(cfg, resume, overwrite, steps_given)[0]


def _prepare_run(cfg: ExpertConfig, resume: bool, overwrite: bool, steps_given: bool,
                 encoder: EncoderRef | None = None) -> tuple[ExpertConfig, EncoderRef | None]:
    """:func:`prepare_run`, with the handle of a new run's encoder (``encoder``: opened already; None on
    resume, whose encoder is the saved config's)."""
    out = Path(cfg.out)
    if resume:
        if not (out / CONFIG).is_file():
            raise FileNotFoundError(f"{out}: nothing to resume ({CONFIG} missing)")
        saved = ExpertConfig(**json.loads((out / CONFIG).read_text(encoding="utf-8")))
        saved.out, saved.progress = str(out), cfg.progress
        if steps_given:
            saved.steps = cfg.steps
        return saved, None
    start_run(out, CONFIG, "expert", overwrite, RunExists,
              f"{out} already holds a run: pass --resume to continue it or --overwrite to replace it")
    encoder = encoder or pin_encoder(cfg.encoder)
    cfg = dataclasses.replace(cfg, encoder=encoder.path if encoder else cfg.encoder,
                              init=str(policy_io.resolve(cfg.init).resolve()) if cfg.init else None)
    write_config(out, CONFIG, cfg)
    return cfg, encoder


def _linears(seq) -> list[nn.Linear]:
    return [m for m in seq if isinstance(m, nn.Linear)]


def actor(ppo, cfg: ExpertConfig, in_dim: int, out_dim: int) -> MLP:
    """PPO's deterministic actor (policy MLP + action head) as our own :class:`MLP`."""
    mlp = MLP(in_dim, parse_hidden(cfg.hidden), out_dim, cfg.activation)
    for d, s in zip(_linears(mlp.net), _linears(ppo.policy.mlp_extractor.policy_net), strict=True):
        d.load_state_dict(s.state_dict())
    mlp.head.load_state_dict(ppo.policy.action_net.state_dict())
    return mlp


def load_init(cfg: ExpertConfig, features: Features):
    """The policy ``--init`` names, checked against this run's inputs and tasks (loaded without unpickling)."""
    init = policy_io.load(cfg.init)
    c = init.config
    if c["obs"]["type"] != cfg.obs or (c["obs"]["encoder"] or {}).get("sha256") != (
            features.encoder.sha256 if features.encoder else None):
        raise ValueError(f"--init {cfg.init}: its inputs ({c['obs']['type']}, encoder "
                         f"{(c['obs']['encoder'] or {}).get('path')}) differ from this run's ({cfg.obs}, {cfg.encoder})")
    if c["tasks"] != cfg.tasks or c["task_input"] != ("one_hot" if cfg.multitask else "none"):
        raise ValueError(f"--init {cfg.init}: trained on {', '.join(c['tasks'])} (task input {c['task_input']}); "
                         f"this run is {cfg.task}")
    if tuple(c["net"]["hidden"]) != parse_hidden(cfg.hidden) or c["net"]["activation"] != cfg.activation:
        raise ValueError(f"--init {cfg.init}: network {c['net']['hidden']} {c['net']['activation']} differs from "
                         f"--hidden {cfg.hidden} --activation {cfg.activation}")
    return init


def start_from(ppo, venv, init) -> None:
    """Copy the initial policy's MLP into PPO's actor and its normalisation into the env (then frozen)."""
    with torch.no_grad():
        for d, s in zip(_linears(ppo.policy.mlp_extractor.policy_net), _linears(init.net.net), strict=True):
            d.load_state_dict(s.state_dict())
        ppo.policy.action_net.load_state_dict(init.net.head.state_dict())
    std = init._std.astype(np.float64)
    venv.obs_rms.mean = init._mean.astype(np.float64)
    venv.obs_rms.var = std * std - float(init.config["normalization"]["epsilon"])
    venv.obs_rms.count = FROZEN


def policy_config(cfg: ExpertConfig, features: Features, env_kwargs: dict, norm) -> dict:
    out_dim = int(norm.action_space.shape[0])
    low, high = float(norm.action_space.low.min()), float(norm.action_space.high.max())
    extra = len(task_names()) if cfg.multitask else 0
    return {
        "format": "vtpolicy-policy", "schema_version": 1, "kind": "multitask" if cfg.multitask else "expert",
        "obs": {"type": cfg.obs, "image_size": features.image_size,
                "features": [*features.blocks, *(["task_one_hot"] if extra else [])],
                "dim": features.dim + extra, "encoder": features.encoder.as_dict() if features.encoder else None},
        "net": {"in_dim": features.dim + extra, "hidden": list(parse_hidden(cfg.hidden)), "out_dim": out_dim,
                "activation": cfg.activation},
        "normalization": {"obs": True, "clip": float(norm.clip_obs), "epsilon": float(norm.epsilon)},
        "action": {"mode": env_kwargs.get("action_mode", "absolute"), "low": low, "high": high},
        "tasks": cfg.tasks, "task_ids": [task_names().index(t) for t in cfg.tasks],
        "task_input": "one_hot" if extra else "none", "env": env_kwargs,
        "training": {"algorithm": "PPO (stable-baselines3)", "steps": cfg.steps, "seed": cfg.seed,
                     "envs": cfg.envs, "n_steps": cfg.n_steps, "batch_size": cfg.batch_size,
                     "n_epochs": cfg.n_epochs, "lr": cfg.lr, "gamma": cfg.gamma, "gae_lambda": cfg.gae_lambda,
                     "clip_range": cfg.clip_range, "ent_coef": cfg.ent_coef, "log_std_init": cfg.log_std_init,
                     "init": cfg.init, **({"goal_curriculum": {"start": cfg.goal_curriculum, "step": cfg.curriculum_step,
                                                                "promote": cfg.curriculum_promote,
                                                                "window": cfg.curriculum_window}}
                                          if cfg.goal_curriculum is not None else {})},
    }


def encoder_stores(ref) -> list[dict]:
    """The stores an encoder was pretrained on, with their manifests' sha256 (when still reachable)."""
    if ref is None:
        return []
    run = Path(ref.path).parent.parent  # checkpoints/step_X -> the run
    try:
        data = json.loads((run / "train_config.json").read_text(encoding="utf-8")).get("data", [])
    except (OSError, ValueError):
        return []
    from vtdata.store.manifest import MANIFEST

    data = [data] if isinstance(data, str) else data  # runs before multi-store --data kept one path
    out = []
    for store in data:
        manifest = Path(store) / MANIFEST
        out.append({"store": str(store), "manifest_sha256": sha256_file(manifest) if manifest.is_file() else None})
    return out


def _features(cfg: ExpertConfig, encoder: EncoderRef | None = None) -> Features:
    """The run's features; ``encoder``: the handle of ``cfg.encoder`` when it is open already."""
    return Features(cfg.obs, encoder or pin_encoder(cfg.encoder), cfg.device)


def make_ppo(cfg: ExpertConfig, venv):
    """A fresh PPO of the run's network and hyper-parameters (a resumed run loads its state into it)."""
    from stable_baselines3 import PPO

    policy_kwargs = {"net_arch": {"pi": list(parse_hidden(cfg.hidden)), "vf": list(parse_hidden(cfg.hidden))},
                     "activation_fn": ACTIVATIONS[cfg.activation], "log_std_init": cfg.log_std_init}
    return PPO("MlpPolicy", venv, n_steps=cfg.n_steps, batch_size=cfg.batch_size, n_epochs=cfg.n_epochs,
               learning_rate=cfg.lr, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range,
               ent_coef=cfg.ent_coef, policy_kwargs=policy_kwargs, seed=cfg.seed, device=cfg.device, verbose=0)


def train_expert(cfg: ExpertConfig, resume: bool = False, overwrite: bool = False,
                 command: list[str] | None = None, steps_given: bool = True) -> Path:
    """Train (or resume) an expert; returns the directory of its final policy."""
    from stable_baselines3.common.logger import configure

    from vtpolicy.envs import TASKS
    from vtpolicy.experts import monitor, vecenv
    from vtpolicy.experts import resume as resume_state

    if cfg.task not in (*TASKS, ALL):
        raise ValueError(f"unknown task {cfg.task!r}; tasks: {', '.join(TASKS)} or {ALL}")
    if cfg.multitask and cfg.envs % len(cfg.tasks):
        raise ValueError(f"--task all: --envs {cfg.envs} must be a multiple of {len(cfg.tasks)} (as many envs per task)")
    encoder = None
    if cfg.init and not resume:  # a policy that does not fit fails before the run directory is made
        encoder = pin_encoder(cfg.encoder)
        load_init(cfg, _features(cfg, encoder))
    cfg.curriculum()  # bad curriculum values fail before the run directory is made
    cfg, encoder = _prepare_run(cfg, resume, overwrite, steps_given, encoder)
    out = Path(cfg.out)
    torch.manual_seed(cfg.seed)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    np.random.seed(cfg.seed)
    features = _features(cfg, encoder)
    env_kwargs = cfg.env_kwargs(features.image_size)
    venv = vecenv.build(cfg.tasks if cfg.multitask else cfg.task, features, cfg.envs, env_kwargs, cfg.seed,
                        cfg.subprocess, cfg.gamma, encode_in=cfg.encode_place())
    start = None
    try:
        ppo = make_ppo(cfg, venv)
        if resume and (out / policy_io.LATEST).is_file():
            start = policy_io.resolve(out)
            trained = json.loads((start / policy_io.POLICY_JSON).read_text(encoding="utf-8"))["obs"]["encoder"]
            if (trained or {}).get("sha256") != (features.encoder.sha256 if features.encoder else None):
                raise ValueError(f"{out}: the encoder's weights differ from those the run was trained with")
            resume_state.load(ppo, start / "resume")  # tensors and JSON only: never stable-baselines3's zip
            vecenv.load_norm(venv, start / "resume" / "norm.safetensors")
            # fresh random streams derived from the step, so a resumed run does not replay its first episodes
            # and action noise
            ppo.set_random_seed(int(np.random.SeedSequence([cfg.seed, ppo.num_timesteps]).generate_state(1)[0]))
        else:
            if resume:  # killed before its first checkpoint: start again, without the old rows
                shutil.rmtree(out / "tb", ignore_errors=True)
                (out / monitor.METRICS).unlink(missing_ok=True)
            if cfg.init:
                start_from(ppo, venv, load_init(cfg, features))
        ppo.set_logger(configure(str(out / "tb"), ["tensorboard"]))
        prov = policy_io.provenance(command, encoder_stores(features.encoder))
        out_dim = int(venv.action_space.shape[0])
        pconfig = policy_config(cfg, features, env_kwargs, venv)

        def export(path: Path) -> None:
            net = actor(ppo, cfg, pconfig["net"]["in_dim"], out_dim)
            policy_io.save_policy(path, pconfig, net, venv.obs_rms.mean, venv.obs_rms.var, prov)

        remaining = cfg.steps - ppo.num_timesteps
        if start is not None and remaining <= 0:
            return start  # already trained this far
        cb = monitor.ExpertMonitor(out, cfg, export, start_dir=start,
                                   env_tasks=vecenv.env_tasks(cfg.tasks, cfg.envs) if cfg.multitask else None,
                                   curriculum=cfg.curriculum())
        ppo.learn(total_timesteps=remaining, callback=cb, reset_num_timesteps=False, progress_bar=False)
        cb.checkpoint()  # after learn: includes the last rollout's update
        return policy_io.resolve(out)
    finally:
        venv.close()
