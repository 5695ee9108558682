"""MAE train-step throughput: the fusion MAE against an image-only MAE of identical dims, in the same run.

Both models are ``vtmae.model.FusionMAE`` built from the same timm blocks (``modalities="VT"`` and
``"V"``); a train step is forward + backward + AdamW. Throughput counts tokens processed per sample:
encoder tokens (IPL + visible) plus decoder tokens (IPL + every token). Target: fusion tokens/s ≥ 0.9 ×
image-only tokens/s (samples/s is lower by design: the fusion model processes more tokens per sample).
Rounds of the two models alternate so that machine noise hits both alike; the median round counts.

Then the loader: a real training loop on a store (made from synthetic sessions unless --data is given)
with ``--workers`` loader processes; target: time waiting for batches ≤ 5 % of step time.

    python benchmarks/mae_step.py --preset tiny
    python benchmarks/mae_step.py --preset vits --batch-size 8 --rounds 3
    python benchmarks/mae_step.py --device cuda --preset vits --bf16 --batch-size 128
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from timm.optim import param_groups_weight_decay

from vtdata.jsonio import write_json
from vtmae.data import prepare_batch
from vtmae.model import FusionMAE, make_config


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _autocast(device: torch.device, bf16: bool):
    return torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()


class Stepper:
    def __init__(self, cfg, device, bf16: bool, batch: int, seed: int = 0):
        torch.manual_seed(seed)
        self.model = FusionMAE(cfg).to(device).train()
        groups = param_groups_weight_decay(self.model, 0.05, no_weight_decay_list=self.model.no_weight_decay())
        self.opt = torch.optim.AdamW(groups, lr=1e-4, betas=(0.9, 0.95))
        self.device, self.bf16, self.batch = device, bf16, batch
        g = torch.Generator().manual_seed(seed)
        self.images = torch.randn(batch, 3, cfg.image_size, cfg.image_size, generator=g).to(device)
        self.tactile = (torch.rand(batch, cfg.num_tactile, generator=g) > 0.7).float().to(device)
        counts = self.model.token_counts()
        self.tokens_per_sample = counts["encoder"] + counts["decoder"]

    def step(self, images=None, tactile=None) -> float:
        images = self.images if images is None else images
        tactile = self.tactile if tactile is None else tactile
        with _autocast(self.device, self.bf16):
            out = self.model(images, tactile)
        out.loss.backward()
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)
        return out.loss.item()

    def timed(self, n: int) -> float:
        """Seconds per step over ``n`` steps."""
        _sync(self.device)
        t = time.perf_counter()
        for _ in range(n):
            self.step()
        _sync(self.device)
        return (time.perf_counter() - t) / n


def model_throughput(cfg_kw: dict, device, bf16: bool, batch: int, rounds: int, steps: int, warmup: int) -> dict:
    fusion = Stepper(make_config(modalities="VT", **cfg_kw), device, bf16, batch)
    image = Stepper(make_config(modalities="V", **cfg_kw), device, bf16, batch)
    for s in (fusion, image):
        s.timed(warmup)
    times = {"fusion": [], "image_only": []}
    for _ in range(rounds):
        times["fusion"].append(fusion.timed(steps))
        times["image_only"].append(image.timed(steps))
    out = {}
    for name, s in (("fusion", fusion), ("image_only", image)):
        t = statistics.median(times[name])
        out[name] = {"step_s": t, "samples_per_s": batch / t, "tokens_per_sample": s.tokens_per_sample,
                     "tokens_per_s": batch * s.tokens_per_sample / t}
    out["tokens_per_s_ratio"] = out["fusion"]["tokens_per_s"] / out["image_only"]["tokens_per_s"]
    out["samples_per_s_ratio"] = out["fusion"]["samples_per_s"] / out["image_only"]["samples_per_s"]
    return out


def synth_store(root: Path, size: int, sessions: int = 8, seconds: float = 6.0) -> Path:
    from vtdata.ingest.options import IngestOptions
    from vtdata.ingest.run import ingest
    from vtdata.synth import SynthConfig, synth_session

    for i in range(sessions):
        synth_session(root / "src" / f"s{i}", "mcap", seed=i, cfg=SynthConfig(seconds=seconds, width=160, height=120))
    ingest([root / "src"], root / "store", IngestOptions(image_size=size, shard_bytes=1 << 20), progress=False)
    return root / "store"


def loader_wait(cfg_kw: dict, store: Path, device, bf16: bool, batch: int, workers: int, steps: int, warmup: int) -> dict:
    import vtdata

    cfg = make_config(**cfg_kw)
    s = Stepper(cfg, device, bf16, batch)
    loader = vtdata.open(store).torch("train", batch_size=batch, num_workers=workers, image_size=cfg.image_size,
                                      seed=0)
    wait = total = 0.0
    done = 0
    epoch = 0
    while done < warmup + steps:
        loader.set_epoch(epoch)
        epoch += 1
        it = iter(loader)
        while done < warmup + steps:
            t0 = time.perf_counter()
            try:
                b = next(it)
            except StopIteration:
                break
            t1 = time.perf_counter()
            images, tactile = prepare_batch(b, device)
            s.step(images, tactile)
            _sync(device)
            t2 = time.perf_counter()
            if done >= warmup:  # epoch starts (worker start-up) count too, as they do in training
                wait += t1 - t0
                total += t2 - t0
            done += 1
    return {"workers": workers, "steps": steps, "loader_wait_share": wait / max(total, 1e-9),
            "step_s": total / steps, "samples_per_s": batch * steps / total}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="tiny", choices=("tiny", "vits"))
    p.add_argument("--device", default="cpu")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast")
    p.add_argument("--batch-size", type=int, default=None, help="default: 32 for tiny, 8 for vits on CPU, 128 on CUDA")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=5, help="steps per round and model")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--data", default=None, help="a store for the loader measurement (default: a synthetic one)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--loader-steps", type=int, default=30)
    p.add_argument("--no-loader", action="store_true", help="skip the loader measurement")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args(argv)

    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    batch = args.batch_size or (128 if device.type == "cuda" else (32 if args.preset == "tiny" else 8))
    cfg_kw = {"preset": args.preset}
    res = {"preset": args.preset, "device": str(device), "bf16": args.bf16, "batch_size": batch,
           "threads": torch.get_num_threads(), "torch": torch.__version__}
    if device.type == "cuda":
        res["gpu"] = torch.cuda.get_device_name(device)
    res["model"] = model_throughput(cfg_kw, device, args.bf16, batch, args.rounds, args.steps, args.warmup)
    if not args.no_loader:
        with tempfile.TemporaryDirectory() as tmp:
            store = Path(args.data) if args.data else synth_store(Path(tmp), make_config(**cfg_kw).image_size)
            res["loader"] = loader_wait(cfg_kw, store, device, args.bf16, batch, args.workers, args.loader_steps,
                                        args.warmup)
    m = res["model"]
    print(f"{args.preset} on {res.get('gpu', device)} (batch {batch}, bf16={args.bf16}, {res['threads']} threads)")
    for name in ("fusion", "image_only"):
        r = m[name]
        print(f"  {name:10s}: {r['samples_per_s']:8.1f} samples/s  {r['tokens_per_s']:10.0f} tokens/s  "
              f"({r['tokens_per_sample']} tokens/sample, {1000 * r['step_s']:.1f} ms/step)")
    verdict = "ok" if m["tokens_per_s_ratio"] >= 0.9 else "BELOW TARGET"
    print(f"  fusion / image-only tokens/s: {m['tokens_per_s_ratio']:.3f} (target >= 0.9: {verdict}); "
          f"samples/s ratio {m['samples_per_s_ratio']:.3f}")
    if "loader" in res:
        ld = res["loader"]
        verdict = "ok" if ld["loader_wait_share"] <= 0.05 else "ABOVE TARGET"
        print(f"  loader wait ({ld['workers']} workers): {100 * ld['loader_wait_share']:.1f}% of step time "
              f"(target <= 5%: {verdict}); {ld['samples_per_s']:.1f} samples/s with real data")
    if args.json:
        write_json(args.json, res, strict=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
