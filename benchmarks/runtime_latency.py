"""``vtpolicy.Runtime`` per-step latency on this CPU: a 15 Hz step from raw messages to joint targets.

One step is what a robot node does between two 15 Hz commands: ``image()`` of a new 640x480 JPEG webcam
frame (decode at reduced DCT scale, centre crop, resize to the encoder's side, RGB), ``tactile()`` x 13
(the glove's 200 Hz samples since the last step: binarised and window-maxed at the step), ``joints()`` (24
joints, published in another order: reordered by name) and ``step()`` (observation, encoder forward, the
unified student's 1024-1024-512 ELU MLP with the one-hot task, clip). Encoders: the ``tiny`` preset (64 px,
8 px patches) and ViT-S (``vits``: 224 px, 16 px patches), random weights saved as real checkpoints; the
policy is a random student loaded through ``vtpolicy.load`` as a deployment would.

Per measurement: p50 and p99 of ``--steps`` steps after 20 warm-up steps, with torch's default threads
and with 1; rounds alternate encoders and thread counts (tiny, vits, tiny, vits, ...) and the table gives
the median and range of the rounds' p50 / p99. Budget: 66.7 ms a step at 15 Hz; target: p99 <= 33 ms with
the tiny encoder on 2 cores. p99 of 200 steps is the second-worst step: ``--steps 1000`` for a firmer one.

    python benchmarks/runtime_latency.py [--steps 200] [--rounds 5] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

PERIOD_NS, TACTILE_PER_STEP, WARMUP, FRAMES = 66_666_667, 13, 20, 16
T0 = 1_700_000_000 * 10**9
HIDDEN, BUDGET_MS, TARGET_MS = (1024, 1024, 512), 1000 / 15, 33.0
JOINTS = [f"joint_{i:02d}" for i in range(24)]  # the policy's order; the messages name them reversed


def make_policy(root: Path, preset: str) -> Path:
    """A random VT encoder of ``preset`` (a checkpoint + ``latest.json``) and a random unified student on
    it (every task, one-hot task input, 1024-1024-512 ELU): the policy directory."""
    from vtdata.tasks import task_names
    from vtmae.checkpoint import mark_latest, open_encoder, save_checkpoint
    from vtmae.model import FusionMAE, make_config
    from vtpolicy import policy as policy_io
    from vtpolicy.nets import MLP

    cfg = make_config(preset)
    torch.manual_seed(0)
    run = root / f"mae_{preset}"
    mark_latest(run, save_checkpoint(run / "checkpoints" / "step_00000001", FusionMAE(cfg), cfg))
    ref = open_encoder(run)
    tasks = list(task_names())
    dim = ref.embed_dim + 48
    net = MLP(dim + len(tasks), HIDDEN, 20, "elu")
    config = {"format": "vtpolicy-policy", "schema_version": 1, "kind": "student",
              "obs": {"type": "vt", "image_size": cfg.image_size, "features": ["h_ipl", "proprio", "task_one_hot"],
                      "dim": dim + len(tasks), "encoder": ref.as_dict()},
              "net": {"in_dim": dim + len(tasks), "hidden": list(HIDDEN), "out_dim": 20, "activation": "elu"},
              "normalization": {"obs": True, "clip": 10.0, "epsilon": 1e-8},
              "action": {"mode": "absolute", "low": -1.0, "high": 1.0},
              "tasks": tasks, "task_ids": list(range(len(tasks))), "task_input": "one_hot"}
    n = dim + len(tasks)
    return policy_io.save_policy(root / f"student_{preset}", config, net, np.zeros(n), np.ones(n), {"bench": True})


def webcam_frames(n: int) -> list[bytes]:
    """``n`` different 640x480 JPEGs (quality 90) of a smooth scene with sensor noise, ~webcam-sized."""
    import cv2

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    out = []
    for k in range(n):
        img = np.stack([128 + 80 * np.sin((xx + 9 * k) / 70), 128 + 80 * np.cos((yy - 5 * k) / 50),
                        128 + 60 * np.sin((xx + yy) / 90)], axis=-1)
        cv2.circle(img, (200 + 10 * k, 240), 80, (40, 90, 200), -1)
        img = np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
        out.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
    return out


class Bench:
    """A runtime of one policy and its clock: each :meth:`steps` call continues where the last stopped."""

    def __init__(self, policy_dir: Path, frames: list[bytes]):
        from vtdata.layout import load_layout
        from vtpolicy.runtime import Runtime

        self.rt = Runtime(policy_dir, "lever", JOINTS)
        self.frames, self.k = frames, 0
        rng = np.random.default_rng(1)
        law = load_layout("glove20").calibration
        self.volts = law.volts(rng.uniform(0, 0.05, (64, 20)).astype(np.float32)).astype(np.float32)
        self.names = JOINTS[::-1]
        self.pos, self.vel = rng.uniform(-1, 1, (2, 64, 24))

    def steps(self, n: int) -> dict[str, list[float]]:
        """Times (s) of ``n`` steps: the whole step and its image() and step() parts."""
        rt, per = self.rt, {"total": [], "image": [], "step": []}
        for _ in range(n):
            k = self.k = self.k + 1
            now = T0 + k * PERIOD_NS
            t0 = time.perf_counter()
            rt.image(now - 10_000_000, self.frames[k % len(self.frames)])
            t1 = time.perf_counter()
            for j in range(TACTILE_PER_STEP):
                rt.tactile(now - (TACTILE_PER_STEP - 1 - j) * 5_000_000, self.volts[(k + j) % len(self.volts)])
            rt.joints(now - 2_000_000, self.names, self.pos[k % 64], self.vel[k % 64])
            t2 = time.perf_counter()
            cmd = rt.step(now)
            t3 = time.perf_counter()
            if cmd.held:
                raise RuntimeError(f"step {k} held: {cmd.why}")
            per["total"].append(t3 - t0)
            per["image"].append(t1 - t0)
            per["step"].append(t3 - t2)
        return per


def measure(bench: Bench, steps: int, threads: int) -> dict[str, float]:
    torch.set_num_threads(threads)
    bench.steps(WARMUP)
    per = {k: 1e3 * np.asarray(v) for k, v in bench.steps(steps).items()}
    return {"p50": float(np.percentile(per["total"], 50)), "p99": float(np.percentile(per["total"], 99)),
            "image_p50": float(np.percentile(per["image"], 50)), "step_p50": float(np.percentile(per["step"], 50))}


def span(xs: list[float]) -> str:
    return f"{statistics.median(xs):.1f} ({min(xs):.1f}–{max(xs):.1f})"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=200, help="timed steps per measurement (default 200)")
    p.add_argument("--rounds", type=int, default=5, help="alternated rounds, odd and >= 5 (default 5)")
    p.add_argument("--json", type=Path, help="write the numbers (every round's) to this file")
    args = p.parse_args(argv)
    if args.rounds < 5 or args.rounds % 2 == 0:
        p.error("--rounds: an odd number >= 5 (the median of the rounds is one of them)")
    default_threads = torch.get_num_threads()
    settings = sorted({default_threads, 1}, reverse=True)
    presets = ("tiny", "vits")
    with tempfile.TemporaryDirectory() as tmp:
        frames = webcam_frames(FRAMES)
        benches = {pr: Bench(make_policy(Path(tmp), pr), frames) for pr in presets}
        sizes = {pr: benches[pr].rt.policy.image_size for pr in presets}
        rounds: dict[str, list[dict]] = {f"{pr}/{t}": [] for t in settings for pr in presets}
        for _ in range(args.rounds):
            for t in settings:
                for pr in presets:  # tiny, vits, tiny, vits, ...
                    rounds[f"{pr}/{t}"].append(measure(benches[pr], args.steps, t))
    torch.set_num_threads(default_threads)
    kb = statistics.median(len(f) for f in frames) / 1024
    print(f"vtpolicy.Runtime step on {os.cpu_count()} CPUs (torch default {default_threads} threads): 640x480 JPEG "
          f"(~{kb:.0f} KB) + {TACTILE_PER_STEP} tactile + joints + step, {args.steps} steps x {args.rounds} rounds; "
          "median (min–max) of the rounds\n")
    print("| encoder | image px | threads | p50 ms | p99 ms | image() p50 ms | step() p50 ms | p99 / 66.7 ms |")
    print("|---|---|---|---|---|---|---|---|")
    summary = {}
    for key, rs in rounds.items():
        pr, t = key.split("/")
        p50, p99 = [r["p50"] for r in rs], [r["p99"] for r in rs]
        summary[key] = {"encoder": pr, "image_size": sizes[pr], "threads": int(t), "rounds": rs,
                        "p50_ms": statistics.median(p50), "p99_ms": statistics.median(p99)}
        print(f"| {pr} | {sizes[pr]} | {t} | {span(p50)} | {span(p99)} | {span([r['image_p50'] for r in rs])} | "
              f"{span([r['step_p50'] for r in rs])} | {100 * statistics.median(p99) / BUDGET_MS:.0f} % |")
    tiny = summary[f"tiny/{default_threads}"]["p99_ms"]
    verdict = "meets" if tiny <= TARGET_MS else "misses"
    print(f"\ntiny encoder, {default_threads} threads: p99 {tiny:.1f} ms {verdict} the target <= {TARGET_MS:.0f} ms "
          f"(15 Hz allows {BUDGET_MS:.1f} ms)")
    if args.json:
        doc = {"cpus": os.cpu_count(), "default_threads": default_threads, "steps": args.steps, "rounds": args.rounds,
               "warmup": WARMUP, "tactile_per_step": TACTILE_PER_STEP, "frame": "640x480 jpeg q90",
               "budget_ms": BUDGET_MS, "target_p99_ms": TARGET_MS, "results": summary}
        args.json.write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
