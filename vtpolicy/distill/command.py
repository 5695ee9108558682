"""``vtpolicy distill``: argument parsing and the exit code; the work is in ``vtpolicy.distill.run``."""

from __future__ import annotations

import argparse
import sys

HELP = """\
Distil per-task experts into one unified student by online multitask imitation (DAgger).

Each round the student acts in every expert's task (--envs environments per task); with probability
beta the expert's action is executed instead. Every visited state is labelled by that task's expert
(each with its own observation type: a state expert reads the privileged state of the same step, a vt
expert the same h_IPL). The round is written as a vtdex store (one session per episode: task, object,
seed, round, success; frames with tactile, proprioception, task id, the student's and the expert's
action, h_IPL for camera students and the egocentric JPEG when a camera is used), and the student is
retrained on all rounds so far, read through vtdata.open([...]).torch(...) with tasks balanced in every
batch. The student is an MLP on [s; one-hot task id] (default 1024-1024-512, ELU) written in the
policy-run format after every round, so `vtpolicy eval` and `vtpolicy.load` take it unchanged.

  --obs state   s = [proprioception; privileged object state] (the comparison arm; no camera)
  --obs vt      s = [h_IPL; proprioception] of a frozen vtmae fusion encoder (--encoder); v, t likewise

outputs in --out: rounds/round_NNN/ (a store each: opens in Jupyter, `vtdata info`, `vtmae attention`),
checkpoints/round_NNN/ + latest.json, metrics.csv, tb/ (TensorBoard), rounds.png.

resume: after a crash or kill -9 run the same command again: finished rounds (store and checkpoint) are
reused and the run continues with the next round. --rounds may be raised to go on; the other settings
must match the run's distill_config.json (or pass --overwrite to start over).

offline imitation (behaviour cloning) at the same label budget: --beta 1 (the experts act in every round).
"""


def register(sub) -> None:
    from vtpolicy.features import OBS_TYPES
    from vtpolicy.nets import ACTIVATIONS, PRESETS

    p = sub.add_parser("distill", help="distil experts into one student by online multitask imitation (DAgger)",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--experts", nargs="+", required=True, metavar="RUN", help="expert runs or policy directories, one per task")
    p.add_argument("--obs", default="state", choices=OBS_TYPES, help="the student's observation type (default: state)")
    p.add_argument("--encoder", metavar="MAE_RUN", help="vtmae run or checkpoint (for --obs vt|v|t)")
    p.add_argument("--rounds", type=int, default=5, help="DAgger rounds (default: 5)")
    p.add_argument("--steps-per-round", type=int, default=30_000, metavar="N",
                   help="environment steps per round over all tasks, as whole episodes (default: 30000)")
    p.add_argument("--envs", type=int, default=2, help="environments per task, one process each (default: 2)")
    p.add_argument("--beta", default="0", help="probability the expert's action runs, per round: one value or a "
                   "comma list (the last repeats), e.g. 1,0.5,0 (default: 0, the paper's setting)")
    p.add_argument("--hidden", default="paper",
                   help=f"student hidden sizes: a preset ({', '.join(f'{k}={list(v)}' for k, v in PRESETS.items())}) "
                        "or comma-separated (default: paper)")
    p.add_argument("--activation", default="elu", choices=list(ACTIVATIONS), help="(default: elu)")
    p.add_argument("--train-steps", type=int, default=2000, help="gradient steps after each round (default: 2000)")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default: 1e-3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="loader worker processes for training (default: 2)")
    p.add_argument("--no-randomize", action="store_true", help="switch domain randomisation off")
    p.add_argument("--episode-steps", type=int, default=None, help="episode length (default: the task's, 600)")
    p.add_argument("--out", required=True, metavar="RUN", help="run directory")
    p.add_argument("--overwrite", action="store_true", help="replace a distill run already in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bars or progress lines")
    p.add_argument("--ray", action="store_true",
                   help="each task's rollouts of a round as a Ray task (a local cluster unless --ray-address); the "
                        "rounds' stores are the same as without --ray")
    p.add_argument("--ray-address", default=None, metavar="ADDRESS",
                   help="the Ray cluster to use (implies --ray): host:port of its head, or 'auto'")
    p.set_defaults(func=run)


def parse_beta(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"--beta {text!r}: expected numbers in [0, 1], comma-separated") from None
    if not values or any(not 0.0 <= v <= 1.0 for v in values):
        raise ValueError(f"--beta {text!r}: expected numbers in [0, 1], comma-separated")
    return values


def run(args) -> int:
    from vtpolicy.distill.run import DistillConfig, RunMismatch, distill
    from vtpolicy.nets import parse_hidden
    from vtpolicy.policy import PolicyError

    def fail(msg: str) -> int:
        print(f"vtpolicy distill: {msg}", file=sys.stderr)
        return 2

    if args.obs != "state" and not args.encoder:
        return fail(f"--obs {args.obs} needs --encoder MAE_RUN (a vtmae run or checkpoint)")
    for name in ("rounds", "steps_per_round", "envs", "train_steps", "batch_size"):
        if getattr(args, name) <= 0:
            return fail(f"--{name.replace('_', '-')} must be positive")
    try:
        beta = parse_beta(args.beta)
        parse_hidden(args.hidden)
    except ValueError as e:
        return fail(str(e))
    env = {"episode_steps": args.episode_steps} if args.episode_steps else {}
    cfg = DistillConfig(experts=list(args.experts), out=args.out, obs=args.obs, encoder=args.encoder,
                        rounds=args.rounds, steps_per_round=args.steps_per_round, envs=args.envs, beta=beta,
                        hidden=args.hidden, activation=args.activation, train_steps=args.train_steps,
                        batch_size=args.batch_size, lr=args.lr, seed=args.seed, workers=args.workers,
                        randomize=not args.no_randomize, env=env, progress=not args.no_progress, ray=args.ray,
                        ray_address=args.ray_address)
    try:
        final = distill(cfg, overwrite=args.overwrite, command=["vtpolicy", *sys.argv[1:]])
    except (RunMismatch, FileNotFoundError, PolicyError, ValueError) as e:
        return fail(str(e))
    except KeyboardInterrupt:
        print(f"vtpolicy distill: interrupted; run the same command to continue {args.out} from its last round",
              file=sys.stderr)
        return 130
    print(f"student written to {final}")
    return 0
