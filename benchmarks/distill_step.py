"""The student's training on a DAgger aggregate, and the policy's step latency.

1. h_IPL as a frames column vs as a ``.npy`` shard member: loader samples/s reading (h_IPL, proprio,
   task_id, expert_action) from the same store, alternated over rounds; the column is what rounds write.
2. Time the student's training waits for data, as a share of its step time, reading the aggregate (five
   round stores) through ``vtdata.open(...).torch(..., balance="task_id")``: target ≤ 10 %.
3. Policy step latency for one observation: encode (tiny and ViT-S encoders at their image sizes) + the
   1024-1024-512 MLP, median of many calls on this CPU (the paper deploys at 15 Hz: 67 ms a step).

    python benchmarks/distill_step.py [--frames 60000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import hashlib
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import vtdata
from vtdata.store.record import SessionRecord
from vtdata.store.shard import Frame, npy_bytes
from vtdata.store.writer import Writer

EMBED, PROPRIO, ACT, TASKS = 192, 48, 20, 5
SESSION = {"kind": "dagger", "source_path": "bench", "layout": "glove20", "end_ns": 1, "duration_s": 1.0,
           "image_height": 0, "image_width": 0, "options": "{}", "world": None}  # SessionRecord.written's other fields


def make_rounds(root: Path, frames: int, rounds: int, episode: int = 600) -> list[Path]:
    """``rounds`` stores of ``frames / rounds`` frames each: 600-frame episodes cycling the five tasks,
    h_IPL both as the ``h_ipl`` column and as an ``hm.npy`` member."""
    rng = np.random.default_rng(0)
    out = []
    per_round = frames // rounds
    for r in range(rounds):
        store = root / f"round_{r:03d}"
        with Writer(store, created_by="bench") as w:
            for e in range(per_round // episode):
                sid = hashlib.sha256(f"{r}/{e}".encode()).hexdigest()[:16]
                task = e % TASKS

                def gen(task=task, r=r):
                    for i in range(episode):
                        h = rng.standard_normal(EMBED).astype(np.float32)
                        tac = (rng.random(20) > 0.8).astype(np.uint8)
                        row = {"timestamp_ns": i, "task_id": task, "tactile": tac.tolist(), "tactile_raw": [0.0] * 20,
                               "proprio": rng.standard_normal(PROPRIO).astype(np.float32).tolist(),
                               "h_ipl": h.tolist(), "expert_action": rng.uniform(-1, 1, ACT).astype(np.float32).tolist(),
                               "round": r}
                        yield Frame(row, {"tactile.npy": npy_bytes(tac), "hm.npy": npy_bytes(h)})
                w.add_session(SessionRecord.written(**SESSION, session_id=sid, task_id=task, round=r), gen())
        out.append(store)
    return out


def loader_rate(ds, fields, batches: int, workers: int) -> float:
    loader = ds.torch("train", fields=fields, batch_size=256, num_workers=workers, seed=0, epoch_length=256 * batches)
    it = iter(loader)
    next(it)  # start-up (workers, first shard) is not the rate
    t0 = time.perf_counter()
    n = sum(1 for _ in it)
    return n * 256 / (time.perf_counter() - t0)


def training_wait(ds, steps: int, workers: int) -> tuple[float, float]:
    """(share of step time waiting for the next batch, step ms) of the real student training loop."""
    from vtpolicy.nets import MLP

    torch.manual_seed(0)
    net = MLP(EMBED + PROPRIO + TASKS, (1024, 1024, 512), ACT, "elu")
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    loader = ds.torch("train", fields=("h_ipl", "proprio", "task_id", "expert_action"), batch_size=256,
                      num_workers=workers, seed=0, balance="task_id", shuffle_buffer=1024,
                      epoch_length=256 * (steps + 10) * max(workers, 1))
    eye = torch.eye(TASKS)
    it = iter(loader)
    for _ in range(5):  # warm-up
        next(it)
    wait = compute = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        b = next(it)
        t1 = time.perf_counter()
        x = torch.cat([b["h_ipl"], b["proprio"], eye[b["task_id"].long()]], dim=1)
        loss = torch.nn.functional.mse_loss(net(x), b["expert_action"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        t2 = time.perf_counter()
        wait, compute = wait + (t1 - t0), compute + (t2 - t1)
    return wait / (wait + compute), 1000 * (wait + compute) / steps


def step_latency(preset: str, calls: int) -> float:
    """Median ms of one observation through encode + student MLP (``Policy.act``'s path, batch 1)."""
    from vtmae.model import FusionMAE, make_config
    from vtpolicy.nets import MLP

    torch.manual_seed(0)
    cfg = make_config(preset)
    model = FusionMAE(cfg).eval()
    net = MLP(cfg.embed_dim + PROPRIO + TASKS, (1024, 1024, 512), ACT, "elu").eval()
    img = torch.randn(1, 3, cfg.image_size, cfg.image_size)
    tac = (torch.rand(1, cfg.num_tactile) > 0.8).float()
    extra = torch.zeros(1, PROPRIO + TASKS)
    times = []
    with torch.inference_mode():
        for i in range(calls + 5):
            t0 = time.perf_counter()
            h = model.encode(img, tac)
            net(torch.cat([h, extra], dim=1))
            if i >= 5:
                times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=60_000)
    p.add_argument("--rounds", type=int, default=5, help="alternated measurement rounds (odd, >= 5)")
    p.add_argument("--steps", type=int, default=60, help="training steps per measurement")
    p.add_argument("--calls", type=int, default=50, help="policy steps per latency measurement")
    args = p.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        stores = make_rounds(Path(tmp), args.frames, 5)
        print(f"aggregate: {args.frames} frames in 5 round stores, written in {time.perf_counter() - t0:.1f} s")
        ds = vtdata.open(stores)
        col, mem = [], []
        for _ in range(args.rounds):
            col.append(loader_rate(ds, ("h_ipl", "proprio", "task_id", "expert_action"), 40, 0))
            mem.append(loader_rate(ds, ("hm", "proprio", "task_id", "expert_action"), 40, 0))
        ratio = [c / m for c, m in zip(col, mem)]
        print(f"h_IPL column vs member: median {statistics.median(ratio):.2f}x (rounds {min(ratio):.2f}-{max(ratio):.2f}); "
              f"column {statistics.median(col):.0f} samples/s, member {statistics.median(mem):.0f} samples/s (1 process)")
        for workers in (0, 2):
            shares, ms = [], []
            for _ in range(args.rounds):
                s, m = training_wait(ds, args.steps, workers)
                shares.append(s)
                ms.append(m)
            print(f"training wait, {workers} loader workers: median {100 * statistics.median(shares):.1f} % of step time "
                  f"(rounds {100 * min(shares):.1f}-{100 * max(shares):.1f} %), step {statistics.median(ms):.1f} ms "
                  "(target <= 10 %)")
        ds.close()
    for preset in ("tiny", "vits"):
        lat = [step_latency(preset, args.calls) for _ in range(args.rounds)]
        print(f"policy step, {preset} encoder + 1024-1024-512 MLP, batch 1, 1 thread: median {statistics.median(lat):.1f} ms "
              f"(rounds {min(lat):.1f}-{max(lat):.1f}); 15 Hz allows 66.7 ms")


if __name__ == "__main__":
    main()
