"""``vtpolicy train-expert``: argument parsing and the exit code; the work is in ``vtpolicy.experts.train``."""

from __future__ import annotations

import argparse
import sys

HELP = """\
Train a per-task PPO expert (stable-baselines3) and write it in the policy-run format that `vtpolicy eval`,
`vtpolicy distill` and `vtpolicy.load` read (safetensors + JSON; nothing pickled is ever loaded from it).

observation types (--obs):
  state   proprioception (48) + privileged object state (14): the paper's state-expert baseline
  vt      [h_IPL of a frozen vtmae fusion encoder; proprioception]   (needs --encoder, a VT model)
  v, t    the same with an image-only (V) or tactile-only (T) encoder (needs --encoder)
  For vt|v|t the camera images and tactile of all --envs environments go through the encoder in one
  batched forward per step.

outputs in --out: metrics.csv, tb/ (TensorBoard), learning_curve.png, checkpoints/step_*/ (a loadable
policy each, plus what --resume needs) and latest.json.

multitask RL (--task all): one policy on every task, the one-hot task id appended to its input; --envs is
the total (a multiple of 5: env i runs task i mod 5); metrics.csv adds a success column per task.
IL + RL (--init POLICY): PPO's actor starts from a trained policy with the same inputs, tasks and network
(e.g. a `vtpolicy distill --beta 1` student: pass --task all --hidden paper --activation elu); its
observation normalisation is kept and frozen. Start its exploration low (--log-std-init -2) so the first
rollouts act like the policy; the critic starts untrained.

resume: after a crash or kill -9, run the same command with --resume; training continues from the last
checkpoint (--checkpoint-every steps). Not bit-exact: the subprocess environments' random state cannot be
restored, and fresh random streams are derived from the step, so a resumed run differs from an
uninterrupted one after the checkpoint. --steps may be raised on resume to train longer; the other options
come from the run's expert_config.json (its encoder checkpoint was pinned when the run was created).
--overwrite replaces only an expert run (a folder with expert_config.json), never other files.
"""


def _speed(text: str) -> float:
    """``--max-joint-speed``: a positive number (rad/s) or ``shadow``."""
    from vtpolicy.envs.hand import SHADOW_JOINT_SPEED

    if text == "shadow":
        return SHADOW_JOINT_SPEED
    try:
        value = float(text)
    except ValueError:
        value = 0.0
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a positive speed in rad/s or 'shadow'")
    return value


def register(sub) -> None:
    from vtpolicy.envs import TASKS
    from vtpolicy.envs.hand import SHADOW_JOINT_SPEED
    from vtpolicy.features import OBS_TYPES
    from vtpolicy.nets import ACTIVATIONS, PRESETS

    p = sub.add_parser("train-expert", help="train a per-task PPO expert (state or h_IPL observations)",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, choices=[*TASKS, "all"],
                   help="the task, or all: one multitask policy with the one-hot task id")
    p.add_argument("--obs", default="state", choices=OBS_TYPES, help="observation type (default: state)")
    p.add_argument("--encoder", metavar="MAE_RUN", help="vtmae run or checkpoint (for --obs vt|v|t)")
    p.add_argument("--steps", type=int, default=None,
                   help="environment steps in total (default: 1e6; on --resume: the run's own)")
    p.add_argument("--envs", type=int, default=4, help="parallel environments, one process each (default: 4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, metavar="RUN", help="run directory")
    p.add_argument("--hidden", default="small",
                   help=f"MLP hidden sizes: a preset ({', '.join(f'{k}={list(v)}' for k, v in PRESETS.items())}) "
                        "or comma-separated (default: small)")
    p.add_argument("--activation", default="tanh", choices=list(ACTIVATIONS),
                   help="hidden activation (the paper's preset uses elu; default: tanh)")
    p.add_argument("--n-steps", type=int, default=256, help="rollout length per env per PPO update (default: 256)")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--epochs", type=int, default=5, help="PPO epochs per update (default: 5)")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--ent-coef", type=float, default=0.0)
    p.add_argument("--log-std-init", type=float, default=-1.0,
                   help="initial log std of the Gaussian actions (default: -1; with --init try -2)")
    p.add_argument("--init", metavar="POLICY", help="start the actor from this policy run or directory (IL + RL)")
    p.add_argument("--no-randomize", action="store_true", help="switch domain randomisation off")
    p.add_argument("--episode-steps", type=int, default=None, help="episode length (default: the task's, 600)")
    p.add_argument("--max-joint-speed", type=_speed, default=None, metavar="RAD_S",
                   help="move every joint target no faster than this (rad/s; 'shadow': a real Shadow Hand's, "
                        f"{SHADOW_JOINT_SPEED:g}); recorded with the policy and applied when it is evaluated "
                        "(default: no limit, targets jump to the action)")
    p.add_argument("--goal-curriculum", type=float, default=None, metavar="FRACTION",
                   help="start success at this fraction of the task's goal (e.g. 0.25: a quarter turn of the "
                        "tabletop's half turn) and raise it by --curriculum-step each time --curriculum-promote "
                        "of the last 100 training episodes succeed at it; metrics.csv gets a goal_scale column "
                        "and its success rate is at that scale; evaluation always runs the full goal")
    p.add_argument("--curriculum-step", type=float, default=0.1, metavar="FRACTION", help="(default: 0.1)")
    p.add_argument("--curriculum-promote", type=float, default=0.5, metavar="RATE", help="(default: 0.5)")
    p.add_argument("--checkpoint-every", type=int, default=50_000, metavar="STEPS")
    p.add_argument("--device", default="cpu")
    p.add_argument("--encode-in", default="auto", choices=["auto", "workers", "main"],
                   help="where --obs vt|v|t features are computed: each env's worker process encodes its own "
                        "observation (the CPU's choice: rendering and encoding overlap across the cores), or "
                        "one batched forward in the main process (an accelerator's); auto: workers with "
                        "--device cpu, else main (same features either way, to float rounding)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar or progress lines")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    g.add_argument("--overwrite", action="store_true", help="replace a run already in --out")
    p.set_defaults(func=run)


def run(args) -> int:
    from vtpolicy.experts.train import ExpertConfig, RunExists, train_expert
    from vtpolicy.nets import parse_hidden
    from vtpolicy.policy import PolicyError

    if args.obs != "state" and not args.encoder:
        print(f"vtpolicy train-expert: --obs {args.obs} needs --encoder MAE_RUN (a vtmae run or checkpoint)",
              file=sys.stderr)
        return 2
    steps_given = args.steps is not None
    if not steps_given:
        args.steps = 1_000_000
    for name in ("steps", "envs", "n_steps", "batch_size", "epochs", "checkpoint_every"):
        if getattr(args, name) <= 0:
            print(f"vtpolicy train-expert: --{name.replace('_', '-')} must be positive", file=sys.stderr)
            return 2
    try:
        parse_hidden(args.hidden)
    except ValueError as e:
        print(f"vtpolicy train-expert: --hidden: {e}", file=sys.stderr)
        return 2
    env = {"episode_steps": args.episode_steps} if args.episode_steps else {}
    if args.max_joint_speed is not None:
        env["max_joint_speed"] = args.max_joint_speed
    cfg = ExpertConfig(task=args.task, out=args.out, obs=args.obs, encoder=args.encoder, steps=args.steps,
                       envs=args.envs, seed=args.seed, hidden=args.hidden, activation=args.activation,
                       n_steps=args.n_steps, batch_size=args.batch_size, n_epochs=args.epochs, lr=args.lr,
                       ent_coef=args.ent_coef, log_std_init=args.log_std_init, init=args.init, randomize=not args.no_randomize, env=env,
                       goal_curriculum=args.goal_curriculum, curriculum_step=args.curriculum_step,
                       curriculum_promote=args.curriculum_promote,
                       checkpoint_every=args.checkpoint_every, device=args.device, encode_in=args.encode_in,
                       progress=not args.no_progress)
    try:
        final = train_expert(cfg, resume=args.resume, overwrite=args.overwrite, command=["vtpolicy", *sys.argv[1:]],
                             steps_given=steps_given)
    except (RunExists, FileNotFoundError, PolicyError, ValueError) as e:
        print(f"vtpolicy train-expert: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vtpolicy train-expert: interrupted; the last checkpoint in {args.out} can be resumed (--resume)",
              file=sys.stderr)
        return 130
    print(f"{args.task}: policy written to {final}")
    return 0
