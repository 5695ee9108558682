"""PPO rollout collection and whole training against the same vector env stepping random actions; and
camera PPO (``vt``) against state PPO.

Baseline: stable-baselines3's ``SubprocVecEnv`` of K state envs (the vector env train-expert builds, with
its feature and normalisation wrappers and domain randomisation on) stepping uniform random actions (the
baseline's resets leave PPO's last observation stale: harmless for throughput). Candidates, alternated with the
baseline over an odd number of rounds: PPO's rollout collection (``collect_rollouts``: policy forward,
buffer, normalisation) and whole training (collection + updates, ``learn``). Target: collection ≥ 0.6 ×
the baseline.

Camera PPO (issue 26 item 1): whole training on ``vt`` features (a random-init tiny VT encoder, 64 px, the
envs' workers each rendering and encoding their own observation: train-expert's default on the CPU)
against whole state training in the same rounds: the ratio ``vt / state`` (target ≥ 0.2; 0.064 before the
change). Also per round: the same ``vt`` training with the K envs' observations encoded in one batched
forward in the main process (``--encode-in main``, the only path before the change), and batched
``h_IPL`` of K observations against K forwards of one.

    MUJOCO_GL=egl python benchmarks/ppo_step.py [--task lever] [--envs 4] [--steps 4096] [--vt-steps 1024]
                                                [--rounds 5] [--no-vt]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402


def _random_steps(venv, steps: int) -> float:
    venv.reset()
    n = venv.num_envs
    acts = np.random.default_rng(0).uniform(-1, 1, (steps // n, n, venv.action_space.shape[0])).astype(np.float32)
    t = time.perf_counter()
    for a in acts:
        venv.step(a)
    return len(acts) * n / (time.perf_counter() - t)


def _collect(ppo, steps: int) -> float:
    from stable_baselines3.common.callbacks import BaseCallback

    class Nop(BaseCallback):
        def _on_step(self):
            return True

    cb = Nop()
    cb.init_callback(ppo)
    n = ppo.env.num_envs
    t = time.perf_counter()
    done = 0
    while done < steps:
        ppo.collect_rollouts(ppo.env, cb, ppo.rollout_buffer, n_rollout_steps=ppo.n_steps)
        done += ppo.n_steps * n
    return done / (time.perf_counter() - t)


def _learn(ppo, steps: int) -> float:
    t = time.perf_counter()
    before = ppo.num_timesteps
    ppo.learn(total_timesteps=steps, reset_num_timesteps=False)
    return (ppo.num_timesteps - before) / (time.perf_counter() - t)


def _spread(xs: list[float]) -> str:
    return f"median {statistics.median(xs):.3f} (rounds {min(xs):.3f}–{max(xs):.3f})"


def _tiny_encoder(tmp: str, modalities: str = "VT"):
    """A random-init tiny encoder (64 px, patch 8) saved as a checkpoint; its handle."""
    from vtmae.checkpoint import open_encoder, save_checkpoint
    from vtmae.model import FusionMAE, make_config

    cfg = make_config("tiny", modalities=modalities)
    return open_encoder(save_checkpoint(os.path.join(tmp, f"ckpt_{modalities}"), FusionMAE(cfg), cfg))


def _ppo(venv, hidden: list[int]):
    from stable_baselines3 import PPO

    return PPO("MlpPolicy", venv, n_steps=256, batch_size=256, n_epochs=5, seed=0, device="cpu",
               policy_kwargs={"net_arch": {"pi": hidden, "vf": hidden}, "log_std_init": -1.0})


def encode_ratio(envs: int, rounds: int) -> list[float]:
    """Batched vs per-env h_IPL for a tiny random-init VT encoder; ratios per round (per-env time / batched)."""
    from vtpolicy.features import Features

    with tempfile.TemporaryDirectory() as tmp:
        feats = Features("vt", _tiny_encoder(tmp))
        size = feats.image_size
        rng = np.random.default_rng(0)
        obs = {"image": rng.integers(0, 255, (envs, size, size, 3), np.uint8),
               "tactile": rng.integers(0, 2, (envs, 20)).astype(np.int8),
               "proprio": rng.normal(size=(envs, 48)).astype(np.float32)}
        one = [{k: v[i:i + 1] for k, v in obs.items()} for i in range(envs)]
        feats(obs)
        ratios = []
        for _ in range(rounds):
            t = time.perf_counter()
            for _ in range(20):
                feats(obs)
            batched = time.perf_counter() - t
            t = time.perf_counter()
            for _ in range(20):
                for o in one:
                    feats(o)
            per_env = time.perf_counter() - t
            ratios.append(per_env / batched)
        return ratios


def main(argv: list[str] | None = None) -> None:
    from vtpolicy.experts import vecenv
    from vtpolicy.features import Features

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="lever")
    p.add_argument("--envs", type=int, default=4)
    p.add_argument("--steps", type=int, default=4096, help="environment steps per timed state loop")
    p.add_argument("--vt-steps", type=int, default=1024, help="environment steps per timed vt training loop")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--hidden", default="256,256")
    p.add_argument("--no-vt", action="store_true", help="state PPO only")
    args = p.parse_args(argv)
    if args.rounds < 5 or args.rounds % 2 == 0:
        p.error("--rounds: an odd number >= 5")
    torch.set_num_threads(1)
    hidden = [int(h) for h in args.hidden.split(",")]
    kw = {"image_size": 0, "randomization": {"enabled": True}}
    venv = vecenv.build(args.task, Features("state"), args.envs, kw, seed=0)
    ppo = _ppo(venv, hidden)
    ppo.learn(total_timesteps=256 * args.envs)  # set-up and warm-up
    tmp = tempfile.TemporaryDirectory()
    vt_ppo = {}
    if not args.no_vt:
        feats = Features("vt", _tiny_encoder(tmp.name))
        for where in ("workers", "main"):
            vt_ppo[where] = _ppo(vecenv.build(args.task, feats, args.envs, {**kw, "image_size": feats.image_size},
                                              seed=0, encode_in=where), hidden)
            vt_ppo[where].learn(total_timesteps=256 * args.envs)  # set-up and warm-up
    base, coll, learn, vt, vt1 = [], [], [], [], []
    for r in range(args.rounds):
        base.append(_random_steps(venv, args.steps))
        coll.append(_collect(ppo, args.steps))
        learn.append(_learn(ppo, args.steps))
        line = (f"round {r}: random actions {base[-1]:.0f} steps/s, PPO collection {coll[-1]:.0f}, "
                f"PPO training {learn[-1]:.0f}")
        if vt_ppo:
            vt.append(_learn(vt_ppo["workers"], args.vt_steps))
            vt1.append(_learn(vt_ppo["main"], args.vt_steps))
            line += f", vt training {vt[-1]:.1f} (encoded in the main process: {vt1[-1]:.1f})"
        print(line, flush=True)
    venv.close()
    c = [a / b for a, b in zip(coll, base)]
    w = [a / b for a, b in zip(learn, base)]
    print(f"\n{args.task}, {args.envs} subprocess envs (state obs), MLP {hidden}, torch threads 1 in the main process")
    print(f"PPO collection / random-action stepping: {_spread(c)} (target >= 0.6)")
    print(f"PPO training (collection + updates) / random-action stepping: {_spread(w)}; "
          f"training median {statistics.median(learn):.0f} steps/s")
    if vt_ppo:
        for p_ in vt_ppo.values():
            p_.env.close()
        print(f"vt training (tiny encoder, {feats.image_size} px, encoded in the workers) / state training: "
              f"{_spread([a / b for a, b in zip(vt, learn)])} (target >= 0.2); vt median "
              f"{statistics.median(vt):.1f} steps/s")
        print(f"vt training, encoded in the workers / in the main process (batched): "
              f"{_spread([a / b for a, b in zip(vt, vt1)])}; main-process median {statistics.median(vt1):.1f} steps/s")
        e = encode_ratio(args.envs, args.rounds)
        print(f"vt: batched h_IPL of {args.envs} envs vs per-env forwards (tiny encoder): speed-up {_spread(e)}")
    tmp.cleanup()


if __name__ == "__main__":
    main()
