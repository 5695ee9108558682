"""The pretraining loop: one epoch of optimizer steps, validation and checkpoints (as in MAE's
``engine_pretrain.py``); :func:`vtmae.train.train` does the set-up and calls these epoch by epoch.

What the set-up built is a :class:`Run` (fixed for the run); what the loop advances is a
:class:`Progress` (the optimizer step, the last good checkpoint, timings). Both are passed explicitly.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from vtmae import checkpoint as ckpt_io
from vtmae.data import prepare_batch
from vtmae.model import FusionMAE, MAEConfig


class NonFiniteLoss(RuntimeError):
    pass


@dataclass
class Run:
    """Everything the set-up built; the loop reads it and never replaces a field."""

    tc: Any  # the TrainConfig
    cfg: MAEConfig
    dir: Path
    rank: int
    world: int
    device: torch.device
    model: FusionMAE
    net: torch.nn.Module  # the model, or its DistributedDataParallel wrapper
    optimizer: torch.optim.Optimizer
    scheduler: Any  # timm.scheduler.CosineLRScheduler
    loader: Any
    val_loader: Any
    accum: int
    steps_per_epoch: int
    total: int  # optimizer steps of the run (and the schedule's length)
    warmup: int
    lr: float  # the peak lr this run's settings give (a resumed run follows its checkpoint's schedule)
    eff_batch: int
    autocast: Any  # a context-manager factory
    bf16: bool
    metrics: Any  # vtmae.train.Metrics
    t_start: float
    train_prior: Any = None  # (T,) contact rate of each pad over the train split: the trivial predictor's prior

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def ddp(self) -> torch.nn.parallel.DistributedDataParallel | None:
        return self.net if self.net is not self.model else None


@dataclass
class Progress:
    """What the loop advances: optimizer steps done, the newest checkpoint, time spent waiting on data."""

    step: int
    last_good: str | None = None
    wait_s: float = 0.0
    steps_run: int = 0


def schedule_index(step: int, warmup: int) -> int:
    """timm's update count for optimizer step ``step`` (from 0).

    Our schedule: warm-up step ``s`` uses ``lr * (s + 1) / warmup`` (its last step reaches the peak), then
    the cosine starts again at the peak on step ``warmup``. ``CosineLRScheduler(warmup_t=warmup,
    warmup_lr_init=0, warmup_prefix=True, t_initial=total - warmup)`` gives that when warm-up steps are
    counted from 1 and the cosine's from ``warmup``: the update count is ``step + 1`` during warm-up and
    ``step`` after it.
    """
    return step + 1 if step < warmup else step


def mask_generator(device: torch.device, seed: int, rank: int, step: int, micro: int) -> torch.Generator:
    g = torch.Generator(device=device)
    g.manual_seed(((seed * 1_000_003 + rank) * 1_000_033 + step) * 64 + micro)
    return g


def all_reduce(t: torch.Tensor, world: int) -> torch.Tensor:
    if world > 1:
        dist.all_reduce(t)
    return t


def _item(x) -> float:
    return 0.0 if x is None else float(x.item())


def train_one_epoch(run: Run, epoch: int, progress: Progress, bar) -> dict:
    """The optimizer steps of ``epoch`` from ``progress.step`` on (a resumed run skips the batches its
    checkpoint already consumed), with mid-epoch checkpoints every ``save_every`` steps. Returns the
    epoch's steps run here, their mean train loss, the last lr and samples/s (for :func:`epoch_line`).

    Raises :class:`NonFiniteLoss` before the update of a step whose loss is NaN/inf.
    """
    tc, model, device, accum = run.tc, run.model, run.device, run.accum
    run.loader.set_epoch(epoch)
    it = iter(run.loader)
    for _ in range((progress.step - epoch * run.steps_per_epoch) * accum):  # resume inside an epoch
        next(it)
    t_epoch, steps, loss_sum, cur_lr = time.perf_counter(), 0, 0.0, None
    while progress.step < min((epoch + 1) * run.steps_per_epoch, run.total):
        step = progress.step
        t0 = time.perf_counter()
        losses = torch.zeros(3, dtype=torch.float64, device=device)
        for k in range(accum):
            tw = time.perf_counter()
            batch = next(it)
            progress.wait_s += time.perf_counter() - tw
            imgs, tac = prepare_batch(batch, device)
            sync = run.ddp.no_sync() if run.ddp is not None and k < accum - 1 else contextlib.nullcontext()
            with sync:
                with run.autocast():
                    out = run.net(imgs, tac, generator=mask_generator(device, tc.seed, run.rank, step, k))
                (out.loss / accum).backward()
            losses += torch.tensor([out.loss.item(), _item(out.loss_image), _item(out.loss_tactile)],
                                   dtype=torch.float64, device=device) / accum
        all_reduce(losses, run.world)
        losses /= run.world
        if not torch.isfinite(losses).all():
            raise NonFiniteLoss(
                f"non-finite loss ({losses[0].item()}) at step {step} (epoch {epoch}); stopping. "
                f"Weights were not updated. Last good checkpoint: {progress.last_good or 'none (no checkpoint yet)'}. "
                "Try a lower --lr, --amp none, or check the data.")
        run.scheduler.step_update(schedule_index(step, run.warmup))
        cur_lr = run.optimizer.param_groups[0]["lr"]
        run.optimizer.step()
        run.optimizer.zero_grad(set_to_none=True)
        progress.step = step = step + 1
        dt = time.perf_counter() - t0
        progress.steps_run += 1
        steps += 1
        loss_sum += losses[0].item()
        sps = run.eff_batch / dt
        if step % tc.log_every == 0 or step == run.total:
            run.metrics.log("train", step, epoch, loss=losses[0].item(),
                            loss_image=losses[1].item() if model.use_image else None,
                            loss_tactile=losses[2].item() if model.use_tactile else None,
                            lr=cur_lr, samples_per_s=sps, wall_s=time.perf_counter() - run.t_start)
        bar.update()
        bar.set_postfix(loss=f"{losses[0].item():.4f}", lr=f"{cur_lr:.2e}", samples_s=f"{sps:.1f}")
        end_of_epoch = step == (epoch + 1) * run.steps_per_epoch or step == run.total
        if tc.save_every and step % tc.save_every == 0 and not end_of_epoch:
            save(run, progress, epoch)
    elapsed = time.perf_counter() - t_epoch
    return {"steps": steps, "loss": loss_sum / steps if steps else None, "lr": cur_lr,
            "samples_per_s": run.eff_batch * steps / elapsed if steps and elapsed > 0 else None}


def save(run: Run, progress: Progress, epoch: int) -> Path:
    """A training checkpoint at ``progress.step`` (rank 0 writes; every rank waits), now the last good one."""
    path = run.dir / "checkpoints" / f"step_{progress.step:08d}"
    if run.main:
        ckpt_io.save_checkpoint(path, run.model, run.cfg, run.optimizer, {
            "step": progress.step, "epoch": epoch, "steps_per_epoch": run.steps_per_epoch, "total_steps": run.total,
            "scheduler": run.scheduler.state_dict(), "world_size": run.world, "train_config": asdict(run.tc)})
        ckpt_io.mark_latest(run.dir, path)
        ckpt_io.prune(run.dir, run.tc.keep)
    if run.world > 1:
        dist.barrier()
    progress.last_good = str(path)
    return path


def validate(run: Run, progress: Progress, epoch: int) -> dict | None:
    """:func:`evaluate` on the val loader (``None`` without one), logged as a ``val`` row."""
    if run.val_loader is None:
        return None
    res = evaluate(run.model, run.val_loader, run.device, run.tc.seed, run.rank, run.world, run.autocast,
                   run.train_prior)
    run.metrics.log("val", progress.step, epoch, wall_s=time.perf_counter() - run.t_start, **res)
    return res


def epoch_line(run: Run, epoch: int, epochs: int, progress: Progress, stats: dict, val: dict | None) -> str:
    """One line for the end of an epoch: step, train loss, lr and throughput, val loss and the tactile
    summary (without validation: the train part), and the time since the run started."""
    parts = [f"epoch {epoch + 1}/{epochs} step {progress.step}/{run.total}:"]
    if stats.get("loss") is not None:
        parts.append(f"train loss {stats['loss']:.4f}, lr {stats['lr']:.2e}, {stats['samples_per_s']:.1f} samples/s;")
    if val is not None:
        parts.append(f"val loss {val['loss']:.4f}{tactile_summary(val)};")
    parts.append(f"{time.perf_counter() - run.t_start:.0f} s")
    return " ".join(parts)


def tactile_verdict(res: dict) -> str:
    """What the masked-tactile figures say, in words (empty without tactile): accuracy beyond the
    per-sensor majority a model could learn from train (the claim of docs/results.md), and, where that is
    not reached, whether the model at least ranks contacts above non-contacts better than each pad's train
    contact rate does (the AUROCs: they do not reward guessing the common state)."""
    acc = res.get("tactile_acc")
    base = res.get("train_prior_majority_acc")
    if base is None:
        base = res.get("per_sensor_majority_acc")
    if acc is None or base is None:
        return ""
    if acc > base:
        return (f"touch is learned: masked pads are predicted better ({acc:.3f}) than by each pad's usual state "
                f"({base:.3f}, the per-sensor majority)")
    auc, ci = res.get("tactile_auroc"), res.get("tactile_auroc_ci")
    ranks = auc is not None and ci is not None and auc - ci > 0.5
    head = ("touch is partly learned: " if ranks else "touch is NOT learned yet: ") + (
        f"masked pads are predicted no better ({acc:.3f}) than by each pad's usual state ({base:.3f}, the "
        "per-sensor majority: always guessing a pad's most common state on train)")
    if auc is not None and ci is not None:
        head += (f"; within each pad the model {'does' if ranks else 'does not'} rank contact above no contact "
                 f"beyond chance (AUROC {auc:.3f} ± {ci:.3f}; 0.5 is chance, what each pad's usual state scores)")
    return (head + ". A short run on a few sessions does not get there: `python pipelines/run.py pipelines/cpu.toml` "
            "(96 sessions, 1500 steps) learns it in the visible world, and pipelines/touch.toml measures the glove "
            "world (docs/results.md, 'The touch study')")


def tactile_summary(res: dict) -> str:
    """How the masked-tactile accuracy and AUROC compare with the trivial predictors (empty without tactile)."""
    if res.get("tactile_acc") is None:
        return ""
    base = res.get("train_prior_majority_acc")
    base_txt = "" if base is None else f", train per-sensor majority {base:.3f} ({res['tactile_acc'] - base:+.3f})"
    auc, ci = res.get("tactile_auroc"), res.get("tactile_auroc_ci")
    auc_txt = "" if auc is None or ci is None else f", per-pad AUROC {auc:.3f} ± {ci:.3f}"
    return (f", masked tactile acc {res['tactile_acc']:.3f} vs per-sensor majority {res['per_sensor_majority_acc']:.3f} "
            f"({res['tactile_acc'] - res['per_sensor_majority_acc']:+.3f}){base_txt}{auc_txt}")


@torch.no_grad()
def evaluate(model: FusionMAE, loader, device, seed: int, rank: int, world: int, autocast, train_prior=None) -> dict:
    """Validation loss with fixed masks, and the masked-tactile accuracy against the trivial predictors:
    the overall majority and the per-sensor majority of these val frames (an oracle: it knows val's
    class balance), and, given ``train_prior`` (each pad's contact rate on train), the per-sensor majority
    a model could have learned from train alone. ``tactile_auroc``: the masked pads' AUROC within each pad,
    averaged over the pads that had both states, with its 95 % half-width (``tactile_auroc_ci``): it does not
    depend on the class balance, and any predictor that knows only each pad's usual state scores 0.5."""
    was_training = model.training
    model.eval()
    loader.set_epoch(0)
    t = model.cfg.num_tactile
    sums = torch.zeros(4, dtype=torch.float64, device=device)  # loss, loss_image, loss_tactile, batches
    counts = torch.zeros(3, t, dtype=torch.float64, device=device)  # masked, masked positives, correct
    # Masked pads by score bin, for the per-pad AUROC: [contact, no contact] x pad x bins.
    hist = torch.zeros(2, t, AUROC_BINS, dtype=torch.float64, device=device)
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
            _bin_scores(hist, model.tactile_probability(out.pred_tactile), tac, m)
    all_reduce(sums, world)
    all_reduce(counts, world)
    all_reduce(hist, world)
    model.train(was_training)
    n = max(sums[3].item(), 1.0)
    res = {"loss": sums[0].item() / n, "loss_image": sums[1].item() / n if model.use_image else None,
           "loss_tactile": sums[2].item() / n if model.use_tactile else None,
           "tactile_acc": None, "majority_acc": None, "per_sensor_majority_acc": None, "train_prior_majority_acc": None,
           "tactile_auroc": None, "tactile_auroc_ci": None}
    total = counts[0].sum().item()
    if model.use_tactile and total > 0:
        pos = counts[1]
        res["tactile_acc"] = counts[2].sum().item() / total
        res["majority_acc"] = max(pos.sum().item(), total - pos.sum().item()) / total
        res["per_sensor_majority_acc"] = torch.maximum(pos, counts[0] - pos).sum().item() / total
        if train_prior is not None:
            says_contact = torch.as_tensor(np.asarray(train_prior), device=device) > 0.5
            res["train_prior_majority_acc"] = torch.where(says_contact, pos, counts[0] - pos).sum().item() / total
        res["tactile_auroc"], res["tactile_auroc_ci"] = per_pad_auroc(hist[0], hist[1])
    return res


AUROC_BINS = 1000
"""Score bins of the masked-tactile AUROC, even on the logit scale over ±``AUROC_LOGIT`` (rare contacts have
probabilities near 0: bins even in probability would tie them); ties within a bin count one half."""
AUROC_LOGIT = 12.0


def _bin_scores(hist: torch.Tensor, score: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> None:
    """Add the masked entries' scores (batch x pads) to ``hist`` ([contact, no contact] x pads x bins)."""
    pads = torch.arange(score.shape[1], device=score.device).expand_as(score)
    sel = mask > 0
    z = torch.logit(score[sel].float(), eps=1e-6).clamp(-AUROC_LOGIT, AUROC_LOGIT)
    idx = pads[sel] * AUROC_BINS + ((z + AUROC_LOGIT) / (2 * AUROC_LOGIT) * (AUROC_BINS - 1)).round().long()
    pos = target[sel] > 0.5
    size = hist.shape[1] * AUROC_BINS
    hist[0] += torch.bincount(idx[pos], minlength=size).double().view(hist.shape[1:])
    hist[1] += torch.bincount(idx[~pos], minlength=size).double().view(hist.shape[1:])


def binned_auroc(pos: torch.Tensor, neg: torch.Tensor) -> float | None:
    """The AUROC from score histograms of the positives and the negatives: the chance that a contact scores
    above a non-contact, ties (the same bin) counting one half. Histograms add up across ranks, so this is
    exact under DDP as well. None when either class is absent."""
    p, n = pos.sum().item(), neg.sum().item()
    if p == 0 or n == 0:
        return None
    below = torch.cumsum(neg, 0) - neg
    return float(((pos * (below + 0.5 * neg)).sum() / (p * n)).item())


def per_pad_auroc(pos: torch.Tensor, neg: torch.Tensor) -> tuple[float | None, float | None]:
    """The mean over pads (those with both states) of each pad's :func:`binned_auroc`, and the 95 %
    half-width of that mean from the Hanley–McNeil standard errors. Pads and frames are taken as
    independent; consecutive frames of a session are not, so the interval is narrower than the truth."""
    aucs, variances = [], []
    for k in range(pos.shape[0]):
        a = binned_auroc(pos[k], neg[k])
        if a is None:
            continue
        n1, n0 = pos[k].sum().item(), neg[k].sum().item()
        q1, q2 = a / (2 - a), 2 * a * a / (1 + a)
        variances.append(max(a * (1 - a) + (n1 - 1) * (q1 - a * a) + (n0 - 1) * (q2 - a * a), 0.0) / (n1 * n0))
        aucs.append(a)
    if not aucs:
        return None, None
    return float(np.mean(aucs)), float(1.96 * np.sqrt(np.sum(variances)) / len(aucs))
