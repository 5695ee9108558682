"""``vtmae train``: MAE pretraining on store shards, single process or DDP (torchrun).

Determinism and exact resume
    * Model init is seeded (same on every rank).
    * The loader's order is a function of (seed, epoch) (``set_epoch``), and every rank gets the same
      number of batches.
    * The masks of optimizer step ``s``, micro-batch ``k`` on rank ``r`` come from a generator seeded with
      (seed, r, s, k), so they do not depend on how the run got to step ``s``.
    * A checkpoint stores weights, optimizer state, scheduler step and RNG states. On ``--resume`` the
      run re-enters epoch ``step // steps_per_epoch`` with ``set_epoch`` and skips the batches already
      consumed in it, so the remaining steps see exactly the data and masks of an uninterrupted run.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from vtmae import checkpoint as ckpt_io
from vtmae.model import FusionMAE, MAEConfig, make_config

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CSV_FIELDS = ("split", "step", "epoch", "loss", "loss_image", "loss_tactile", "lr", "samples_per_s",
              "tactile_acc", "majority_acc", "per_sensor_majority_acc", "wall_s")


class NonFiniteLoss(RuntimeError):
    pass


@dataclass
class TrainConfig:
    data: list[str]
    out: str
    preset: str = "tiny"
    model: dict = field(default_factory=dict)  # MAEConfig overrides
    epochs: int = 10
    max_steps: int | None = None  # optimizer steps; also the schedule's length when given
    batch_size: int = 64  # per rank and micro-batch
    accum_steps: int = 1
    lr: float | None = None  # absolute; default base_lr * effective batch / 256
    base_lr: float = 1.5e-4
    min_lr: float = 0.0
    warmup_epochs: float = 1.0
    warmup_steps: int | None = None
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.95)
    num_workers: int = 2
    shuffle_buffer: int = 1000
    seed: int = 0
    save_every: int = 0  # optimizer steps; checkpoints are also written at every epoch end
    keep: int = 2
    resume: str | None = None  # a checkpoint or run directory
    amp: str = "auto"  # auto (bf16 on CUDA when supported) | bf16 | none
    device: str = "auto"
    val: bool = True
    progress: bool = True
    log_every: int = 1


# ---- schedule
class WarmupCosine:
    """Linear warm-up to ``lr`` over ``warmup`` steps, then cosine to ``min_lr`` at ``total``."""

    def __init__(self, lr: float, warmup: int, total: int, min_lr: float = 0.0):
        self.lr, self.warmup, self.total, self.min_lr = lr, warmup, max(total, 1), min_lr
        self.step = 0

    def lr_at(self, step: int) -> float:
        if step < self.warmup:
            return self.lr * (step + 1) / self.warmup
        progress = min((step - self.warmup) / max(self.total - self.warmup, 1), 1.0)
        return self.min_lr + (self.lr - self.min_lr) * 0.5 * (1.0 + math.cos(math.pi * progress))

    def state_dict(self) -> dict:
        return {"lr": self.lr, "warmup": self.warmup, "total": self.total, "min_lr": self.min_lr, "step": self.step}

    def load_state_dict(self, d: dict) -> None:
        self.lr, self.warmup, self.total, self.min_lr, self.step = d["lr"], d["warmup"], d["total"], d["min_lr"], d["step"]


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    """Weight decay on weight matrices only: not on biases, norms, tokens or embeddings."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim <= 1 or name.endswith(".bias") or name.endswith("_token") or name.endswith("_embed")
         else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


# ---- helpers
def setup_distributed(device: str) -> tuple[int, int, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    cuda = torch.cuda.is_available() and device in ("auto", "cuda")
    dev = torch.device(f"cuda:{local}" if cuda else ("cpu" if device == "auto" else device))
    if cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if cuda else "gloo")
    return rank, world, dev


def prepare_batch(batch: dict, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """uint8 CHW images -> ImageNet-normalised float on ``device``; tactile 0/1 float."""
    img = batch["image"].to(device, non_blocking=True).float().div_(255.0)
    mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)
    return (img - mean) / std, batch["tactile"].to(device, non_blocking=True).float()


def mask_generator(device: torch.device, seed: int, rank: int, step: int, micro: int) -> torch.Generator:
    g = torch.Generator(device=device)
    g.manual_seed(((seed * 1_000_003 + rank) * 1_000_033 + step) * 64 + micro)
    return g


def autocast_context(amp: str, device: torch.device):
    use = amp == "bf16" or (amp == "auto" and device.type == "cuda" and torch.cuda.is_bf16_supported())
    if amp not in ("auto", "bf16", "none"):
        raise ValueError(f"amp {amp!r}: expected auto, bf16 or none")
    return (lambda: torch.autocast(device.type, dtype=torch.bfloat16)) if use else contextlib.nullcontext, use


def weights_digest(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class Metrics:
    """Rows to ``metrics.csv`` (always) and TensorBoard (when ``torch.utils.tensorboard`` imports)."""

    def __init__(self, run: Path, keep_until_step: int | None, enabled: bool):
        self.enabled = enabled
        self.path = run / "metrics.csv"
        self.tb = None
        if not enabled:
            return
        rows = []
        if keep_until_step is not None and self.path.exists():  # resume: drop what came after the checkpoint
            with open(self.path, newline="", encoding="utf-8") as fh:
                for r in csv.DictReader(fh):
                    with contextlib.suppress(TypeError, ValueError):
                        if int(r["step"]) <= keep_until_step and None not in r.values():
                            rows.append(r)
        self.fh = open(self.path, "w", newline="", encoding="utf-8")  # noqa: SIM115 (open for the run)
        self.writer = csv.DictWriter(self.fh, CSV_FIELDS)
        self.writer.writeheader()
        self.writer.writerows(rows)
        self.fh.flush()
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run / "tb"), purge_step=keep_until_step)
        except ImportError:
            self.tb = None

    def log(self, split: str, step: int, epoch: int, **values) -> None:
        if not self.enabled:
            return
        row = {"split": split, "step": step, "epoch": epoch, **{k: ("" if v is None else v) for k, v in values.items()}}
        self.writer.writerow({k: row.get(k, "") for k in CSV_FIELDS})
        self.fh.flush()
        if self.tb is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and k != "wall_s":
                    self.tb.add_scalar(f"{split}/{k}", v, step)

    def close(self) -> None:
        if self.enabled:
            self.fh.close()
            if self.tb is not None:
                self.tb.close()


def _all_reduce(t: torch.Tensor, world: int) -> torch.Tensor:
    if world > 1:
        dist.all_reduce(t)
    return t


@torch.no_grad()
def evaluate(model: FusionMAE, loader, device, seed: int, rank: int, world: int, autocast) -> dict:
    """Validation loss with fixed masks, and the masked-tactile accuracy against majority baselines."""
    was_training = model.training
    model.eval()
    loader.set_epoch(0)
    t = model.cfg.num_tactile
    sums = torch.zeros(4, dtype=torch.float64, device=device)  # loss, loss_image, loss_tactile, batches
    counts = torch.zeros(3, t, dtype=torch.float64, device=device)  # masked, masked positives, correct
    for i, batch in enumerate(loader):
        imgs, tac = prepare_batch(batch, device)
        with autocast():
            out = model(imgs, tac, generator=mask_generator(device, seed + 7919, rank, i, 0))
        sums += torch.tensor([out.loss.item(), _item(out.loss_image), _item(out.loss_tactile), 1.0],
                             dtype=torch.float64, device=device)
        if out.mask_tactile is not None:
            m = out.mask_tactile.double()
            pred = (model.tactile_probability(out.pred_tactile) > 0.5).double()
            counts[0] += m.sum(0)
            counts[1] += (m * tac).sum(0)
            counts[2] += (m * (pred == tac)).sum(0)
    _all_reduce(sums, world)
    _all_reduce(counts, world)
    model.train(was_training)
    n = max(sums[3].item(), 1.0)
    res = {"loss": sums[0].item() / n, "loss_image": sums[1].item() / n if model.use_image else None,
           "loss_tactile": sums[2].item() / n if model.use_tactile else None,
           "tactile_acc": None, "majority_acc": None, "per_sensor_majority_acc": None}
    total = counts[0].sum().item()
    if model.use_tactile and total > 0:
        pos = counts[1]
        res["tactile_acc"] = counts[2].sum().item() / total
        res["majority_acc"] = max(pos.sum().item(), total - pos.sum().item()) / total
        res["per_sensor_majority_acc"] = torch.maximum(pos, counts[0] - pos).sum().item() / total
    return res


def _item(x) -> float:
    return 0.0 if x is None else float(x.item())


def _split_samples(ds, split: str) -> int:
    return sum(s["samples"] for st in ds.stores for s in st.shards(split))


def dist_rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def make_loaders(tc: TrainConfig, cfg: MAEConfig, world: int):
    import vtdata

    ds = vtdata.open(tc.data)
    if len(ds.layout) != cfg.num_tactile:
        raise ValueError(f"store layout {ds.layout.id} has {len(ds.layout)} sensors; the model expects {cfg.num_tactile}")
    common = dict(fields=("image", "tactile"), image_size=cfg.image_size, image_format="uint8", tactile="binary",
                  seed=tc.seed)
    train = ds.torch("train", batch_size=tc.batch_size, num_workers=tc.num_workers,
                     shuffle_buffer=tc.shuffle_buffer, **common)
    val = None
    n_val = _split_samples(ds, "val")
    if tc.val and not n_val and dist_rank() == 0:
        print(f"vtmae train: {ds} has no val split; validation is skipped", file=sys.stderr)
    if tc.val and n_val:
        vb = max(1, min(tc.batch_size, n_val // world))
        workers = max(0, min(tc.num_workers, n_val // (world * vb)))
        val = ds.torch("val", batch_size=vb, num_workers=workers, shuffle_buffer=0, **common)
    return train, val


def train(tc: TrainConfig) -> dict:
    """Run (or resume) a training run; returns a summary. Raises :class:`NonFiniteLoss` on a NaN/inf loss."""
    rank, world, device = setup_distributed(tc.device)
    run = Path(tc.out)
    main_rank = rank == 0
    if main_rank:
        run.mkdir(parents=True, exist_ok=True)

    resume_meta = None
    if tc.resume:
        resume_meta, state_tensors, optim_state = ckpt_io.load_training_state(tc.resume)
        cfg = MAEConfig.from_dict(json.loads((ckpt_io.resolve(tc.resume) / "config.json").read_text()))
    else:
        cfg = make_config(tc.preset, **tc.model)

    torch.manual_seed(tc.seed)
    np.random.seed(tc.seed)
    model = FusionMAE(cfg).to(device)
    loader, val_loader = make_loaders(tc, cfg, world)
    accum = max(1, tc.accum_steps)
    steps_per_epoch = len(loader) // accum
    if steps_per_epoch == 0:
        raise ValueError(f"{len(loader)} batches an epoch cannot make one step of {accum} accumulated batches")
    total = tc.max_steps or tc.epochs * steps_per_epoch
    n_epochs = math.ceil(total / steps_per_epoch)
    eff_batch = tc.batch_size * accum * world
    lr = tc.lr if tc.lr is not None else tc.base_lr * eff_batch / 256
    warmup = tc.warmup_steps if tc.warmup_steps is not None else round(tc.warmup_epochs * steps_per_epoch)
    optimizer = torch.optim.AdamW(param_groups(model, tc.weight_decay), lr=lr, betas=tuple(tc.betas))
    sched = WarmupCosine(lr, warmup, total, tc.min_lr)

    step = 0
    if resume_meta is not None:
        model.load_state_dict(ckpt_io.load_file_state(tc.resume))
        optimizer.load_state_dict(optim_state)
        sched.load_state_dict(resume_meta["scheduler"])
        ckpt_io.set_rng(state_tensors)
        step = int(resume_meta["step"])
        if resume_meta.get("steps_per_epoch") not in (None, steps_per_epoch):
            raise ValueError(f"cannot resume exactly: the checkpoint had {resume_meta['steps_per_epoch']} steps an "
                             f"epoch, this run has {steps_per_epoch} (same data, batch size, workers and ranks?)")

    autocast, bf16 = autocast_context(tc.amp, device)
    ddp = None
    if world > 1:
        ddp = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    net = ddp or model
    metrics = Metrics(run, step if resume_meta is not None else None, main_rank)
    if main_rank:
        (run / "train_config.json").write_text(json.dumps(asdict(tc), indent=1, default=str), encoding="utf-8")
    t_start = time.perf_counter()

    def save(epoch: int) -> Path | None:
        if main_rank:
            path = run / "checkpoints" / f"step_{step:08d}"
            ckpt_io.save_checkpoint(path, model, cfg, optimizer, {
                "step": step, "epoch": epoch, "steps_per_epoch": steps_per_epoch, "total_steps": total,
                "scheduler": sched.state_dict(), "world_size": world, "train_config": asdict(tc)})
            ckpt_io.mark_latest(run, path)
            ckpt_io.prune(run, tc.keep)
        if world > 1:
            dist.barrier()
        return run / "checkpoints" / f"step_{step:08d}"

    def validate(epoch: int) -> dict | None:
        if val_loader is None:
            return None
        res = evaluate(model, val_loader, device, tc.seed, rank, world, autocast)
        metrics.log("val", step, epoch, wall_s=time.perf_counter() - t_start, **res)
        if main_rank and tc.progress:
            acc = "" if res["tactile_acc"] is None else (
                f", masked tactile acc {res['tactile_acc']:.3f} (majority {res['majority_acc']:.3f})")
            tqdm.write(f"epoch {epoch} step {step}: val loss {res['loss']:.4f}{acc}")
        return res

    first_val = validate(-1) if resume_meta is None else None
    last_val = first_val
    bar = tqdm(total=total, initial=step, desc="train", unit="step", disable=not (main_rank and tc.progress),
               dynamic_ncols=True)
    model.train()
    last_good = None if resume_meta is None else str(ckpt_io.resolve(tc.resume))
    wait_s = 0.0
    t_steps = time.perf_counter()
    steps_timed = 0
    try:
        for epoch in range(step // steps_per_epoch, n_epochs):
            if step >= total:
                break
            loader.set_epoch(epoch)
            it = iter(loader)
            for _ in range((step - epoch * steps_per_epoch) * accum):  # resume inside an epoch: skip consumed batches
                next(it)
            while step < min((epoch + 1) * steps_per_epoch, total):
                t0 = time.perf_counter()
                losses = torch.zeros(3, dtype=torch.float64, device=device)
                for k in range(accum):
                    tw = time.perf_counter()
                    batch = next(it)
                    wait_s += time.perf_counter() - tw
                    imgs, tac = prepare_batch(batch, device)
                    sync = ddp.no_sync() if ddp is not None and k < accum - 1 else contextlib.nullcontext()
                    with sync:
                        with autocast():
                            out = net(imgs, tac, generator=mask_generator(device, tc.seed, rank, step, k))
                        (out.loss / accum).backward()
                    losses += torch.tensor([out.loss.item(), _item(out.loss_image), _item(out.loss_tactile)],
                                           dtype=torch.float64, device=device) / accum
                _all_reduce(losses, world)
                losses /= world
                if not torch.isfinite(losses).all():
                    raise NonFiniteLoss(
                        f"non-finite loss ({losses[0].item()}) at step {step} (epoch {epoch}); stopping. "
                        f"Weights were not updated. Last good checkpoint: {last_good or 'none (no checkpoint yet)'}. "
                        "Try a lower --lr, --amp none, or check the data.")
                cur_lr = sched.lr_at(step)
                for g in optimizer.param_groups:
                    g["lr"] = cur_lr
                optimizer.step()
                optimizer.zero_grad(set_to_none=True)
                step += 1
                sched.step = step
                dt = time.perf_counter() - t0
                steps_timed += 1
                sps = eff_batch / dt
                if step % tc.log_every == 0 or step == total:
                    metrics.log("train", step, epoch, loss=losses[0].item(),
                                loss_image=losses[1].item() if model.use_image else None,
                                loss_tactile=losses[2].item() if model.use_tactile else None,
                                lr=cur_lr, samples_per_s=sps, wall_s=time.perf_counter() - t_start)
                bar.update()
                bar.set_postfix(loss=f"{losses[0].item():.4f}", lr=f"{cur_lr:.2e}", samples_s=f"{sps:.1f}")
                end_of_epoch = step == (epoch + 1) * steps_per_epoch or step == total
                if tc.save_every and step % tc.save_every == 0 and not end_of_epoch:
                    last_good = str(save(epoch))
            last_val = validate(epoch)
            last_good = str(save(epoch))
    finally:
        bar.close()
        metrics.close()
    elapsed = time.perf_counter() - t_steps
    summary = {"steps": step, "epochs": n_epochs, "steps_per_epoch": steps_per_epoch, "world_size": world,
               "bf16": bf16, "effective_batch": eff_batch, "lr": lr, "checkpoint": last_good,
               "val_first": first_val, "val_last": last_val, "loader_wait_s": wait_s, "train_s": elapsed,
               "weights_sha256": weights_digest(model)}
    if world > 1:
        (run / f"rank{rank}.json").write_text(json.dumps({"rank": rank, "steps": step, "steps_run": steps_timed,
                                                          "weights_sha256": summary["weights_sha256"]}))
        dist.barrier()
    if main_rank:
        (run / "summary.json").write_text(json.dumps(summary, indent=1, default=str), encoding="utf-8")
    return summary


def cleanup_distributed() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use `vtmae train` (python -m vtmae.cli train)")
