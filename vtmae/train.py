"""``vtmae train``: MAE pretraining on store shards, single process or DDP (torchrun).

This module is the set-up (config, ranks, model, loaders, AdamW with timm's weight-decay groups, timm's
warm-up + cosine schedule, metrics, resume) and the epoch sequence; the loop of optimizer steps,
validation and checkpoints is :mod:`vtmae.engine_pretrain`.

Determinism and exact resume
    * Model init is seeded (same on every rank).
    * The loader's order is a function of (seed, epoch) (``set_epoch``), and every rank gets the same
      number of batches.
    * The masks of optimizer step ``s``, micro-batch ``k`` on rank ``r`` come from a generator seeded with
      (seed, r, s, k), so they do not depend on how the run got to step ``s``.
    * The lr is a function of the optimizer step (``CosineLRScheduler.step_update`` before each step).
    * A checkpoint stores weights, optimizer state, scheduler state, the step and RNG states. On
      ``--resume`` the run re-enters epoch ``step // steps_per_epoch`` with ``set_epoch`` and skips the
      batches already consumed in it, so the remaining steps see exactly the data and masks of an
      uninterrupted run. Checkpoints written before the timm scheduler load for encode, attention and
      reconstruct, but are not resumed (:class:`CannotResume`).

Run folders
    A folder that holds a run (``train_config.json``, ``checkpoints/``, ``latest.json`` or ``metrics.csv``)
    takes a new run only with ``--resume`` (continue it) or ``--overwrite`` (replace it: the run's own files
    go, other files stay; a folder without ``train_config.json`` is never replaced): :mod:`vtmae.rundir`.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import os
import sys
import time
from dataclasses import MISSING, asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from timm.optim import param_groups_weight_decay
from timm.scheduler import CosineLRScheduler
from tqdm import tqdm

from vtdata.jsonio import write_json
from vtmae import checkpoint as ckpt_io
from vtmae.engine_pretrain import (
    NonFiniteLoss,
    Progress,
    Run,
    epoch_line,
    save,
    tactile_summary,
    train_one_epoch,
    validate,
)
from vtmae.model import PRESETS, FusionMAE, MAEConfig, make_config
from vtmae.rundir import (
    CONFIG,
    CannotResume,
    Metrics,
    RunExists,
    SetupError,
    clear_run,
    never_checkpointed,
    run_dir_problem,
)

__all__ = ["NonFiniteLoss", "TrainConfig", "SetupError", "CannotResume", "RunExists", "train", "cleanup_distributed"]



PRESET_LR = {"tiny": 1e-3}
"""Peak lr of a preset when --lr is not given. MAE's base-lr x batch / 256 (1.9e-5 at batch 32) left the
tiny model below the per-sensor tactile majority on held-out sessions after 1200 steps (docs/results.md)."""


def _opt(default=MISSING, help: str = "", **cli):
    """A TrainConfig field that is also a ``vtmae train`` option: ``help`` and argparse settings (``flag``,
    ``choices``, ``metavar``, ``nargs``, ``const``) in its metadata; the default is stated here only."""
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={"help": help, **cli})
    return field(default=default, metadata={"help": help, **cli})


@dataclass
class TrainConfig:
    """A training run. Fields with a ``help`` are ``vtmae train``'s options (``vtmae.cli`` builds them)."""

    data: list[str] = _opt(help="store directories", metavar="STORE")
    out: str = _opt(help="run directory", metavar="RUN")
    preset: str = _opt("tiny", "tiny: 112 px, dim 192, depth 4 (CPU); vits: the paper's ViT-S/16 at 224 px",
                       choices=tuple(sorted(PRESETS)))
    model: dict = field(default_factory=dict)  # MAEConfig overrides (the CLI's model options)
    epochs: int = _opt(10, "epochs of the train split")
    max_steps: int | None = _opt(None, "stop after this many optimizer steps (sets the schedule)")
    batch_size: int = _opt(64, "per process and micro-batch")
    accum_steps: int = _opt(1, "gradient accumulation micro-batches per step")
    lr: float | None = _opt(None, "absolute peak lr (default: the preset's -- tiny 1e-3, the CPU recipe -- else "
                                  "base-lr x effective batch / 256)")
    base_lr: float = _opt(1.5e-4, "peak lr per 256 samples of effective batch, when --lr is not given")
    min_lr: float = _opt(0.0, "lr at the end of the cosine")
    warmup_epochs: float = _opt(1.0, "linear warm-up length in epochs")
    warmup_steps: int | None = _opt(None, "linear warm-up length in optimizer steps; overrides --warmup-epochs")
    weight_decay: float = _opt(0.05, "AdamW weight decay, on weight matrices only")
    betas: tuple[float, float] = (0.9, 0.95)  # AdamW
    num_workers: int = _opt(2, "loader worker processes")
    shuffle_buffer: int = _opt(1000, "samples in the loader's shuffle buffer")
    seed: int = _opt(0, "model init, data order and masks")
    save_every: int = _opt(0, "also checkpoint every N optimizer steps (checkpoints are always written at "
                              "epoch ends)", metavar="N")
    keep: int = _opt(2, "checkpoints to keep")
    resume: str | None = _opt(None, "continue exactly from a checkpoint or run directory (default: RUN's latest)",
                              nargs="?", const="", metavar="CHECKPOINT")
    overwrite: bool = _opt(False, f"replace the vtmae run in RUN (a folder with {CONFIG}): its checkpoints, "
                                  "metrics and config are removed, other files are kept")
    amp: str = _opt("auto", "auto: bf16 autocast on CUDA devices that support it, float32 otherwise; bf16; none",
                    choices=("auto", "bf16", "none"))
    device: str = _opt("auto", "auto | cpu | cuda")
    val: bool = _opt(True, "skip validation", flag="--no-val")
    progress: bool = _opt(True, "no progress bar, a line per epoch (as when stderr is not a terminal)",
                          flag="--no-progress")
    log_every: int = _opt(1, "train rows in metrics.csv every N steps")


# ---- set-up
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


def _split_samples(ds, split: str) -> int:
    return sum(s["samples"] for st in ds.stores for s in st.shards(split))


def dist_rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def open_stores(data: list[str]):
    """``vtdata.open`` of ``--data``, with one-line :class:`SetupError` messages for what a new user gets
    wrong first: a path that does not exist, a folder of recordings instead of a store, no train split."""
    import vtdata
    from vtdata.store.manifest import MANIFEST
    from vtdata.store.remote import is_url

    data = [data] if isinstance(data, (str, Path)) else list(data)
    for d in data:
        if is_url(d):
            continue  # vtdata.open names a missing manifest, bucket or credentials in one line
        p = Path(d)
        if not p.is_dir():
            raise SetupError(f"--data {d}: no such store folder" if not p.exists() else
                             f"--data {d}: not a folder; a store is a folder with a {MANIFEST} (made by `vtdata ingest`)")
        if not (p / MANIFEST).is_file():
            raise SetupError(f"--data {d}: not a vtdex store (a store has a {MANIFEST}); if it holds recordings, "
                             f"make a store from them with `vtdata ingest {d} --out STORE` and train on STORE")
    ds = vtdata.open(data)
    if not _split_samples(ds, "train"):
        splits = sorted(set(ds.sessions["split"].dropna())) if len(ds.sessions) else []
        raise SetupError(f"--data {' '.join(map(str, data))}: no train split (sessions: "
                         f"{', '.join(splits) or 'none'}); vtmae train learns from the train split: ingest with a "
                         "--val-fraction below 1, or add a store with train sessions")
    return ds


def make_loaders(tc: TrainConfig, cfg: MAEConfig, world: int):
    ds = open_stores(tc.data)
    touch = "T" in cfg.modalities
    if touch and len(ds.layout) == 0:
        raise SetupError(f"--data {' '.join(map(str, tc.data))}: the store has no tactile (layout {ds.layout.id}); a "
                         f"{cfg.modalities} model needs touch: train an image model with --modalities V")
    if touch and not ds.layout.binarizes:
        raise SetupError(f"--data {' '.join(map(str, tc.data))}: layout {ds.layout.id} has no thresholds, so the store "
                         "holds raw tactile values but no contact events to reconstruct; add binarize.threshold to the "
                         "layout file and ingest again, or train with --modalities V")
    if touch and len(ds.layout) != cfg.num_tactile:
        raise SetupError(f"store layout {ds.layout.id} has {len(ds.layout)} sensors; the model expects {cfg.num_tactile}")
    sight = "V" in cfg.modalities
    cameraless = [str(s.root) for s in ds.stores if not s.manifest.get("image_size") and s.manifest["sessions"]]
    if sight and cameraless:
        raise SetupError(f"--data {cameraless[0]}: the store holds no camera frames (its modalities: T, tactile "
                         f"{ds.layout.id}); a {cfg.modalities} model needs images: train it with --modalities T")
    common = dict(fields=(("image",) if sight else ()) + (("tactile",) if touch else ()), image_size=cfg.image_size,
                  tactile="binary", seed=tc.seed)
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


def make_schedule(optimizer, warmup: int, total: int, min_lr: float) -> CosineLRScheduler:
    """Linear warm-up to the optimizer's lr over ``warmup`` steps, then cosine to ``min_lr`` at ``total``;
    step it with ``step_update(engine_pretrain.schedule_index(step, warmup))`` before each optimizer step.

    Optimizer step ``s`` gets ``lr * (s + 1) / warmup`` while ``s < warmup``, then
    ``min_lr + (lr - min_lr) / 2 * (1 + cos(pi * min((s - warmup) / max(total - warmup, 1), 1)))``.
    """
    log = logging.getLogger(CosineLRScheduler.__module__)
    level = log.level
    log.setLevel(logging.ERROR)  # its "no effect when t_initial = 1" warning ignores the warm-up before it
    try:
        return CosineLRScheduler(optimizer, t_initial=max(max(total, 1) - warmup, 1), lr_min=min_lr,
                                 warmup_t=warmup, warmup_lr_init=0.0, warmup_prefix=True, t_in_epochs=False)
    finally:
        log.setLevel(level)


def check_resumable(meta: dict, path, steps_per_epoch: int | None = None) -> None:
    """Raise :class:`CannotResume` for a checkpoint this run cannot continue exactly (the step count of
    an epoch is checked once the loaders exist)."""
    if "t_initial" not in meta.get("scheduler", {}):
        raise CannotResume(f"{ckpt_io.resolve(path)} was written before vtmae used timm's CosineLRScheduler and "
                           "cannot be resumed exactly; start a new run (its weights still load for encode, "
                           "attention and reconstruct)")
    if steps_per_epoch is not None and meta.get("steps_per_epoch") not in (None, steps_per_epoch):
        raise CannotResume(f"cannot resume exactly: the checkpoint had {meta['steps_per_epoch']} steps an "
                           f"epoch, this run has {steps_per_epoch} (same data, batch size, workers and ranks?)")


def _refused_on_rank0(refused: bool, world: int, device: torch.device) -> bool:
    """Whether rank 0 refused the run folder, on every rank (only rank 0 looks at it)."""
    if world == 1:
        return refused
    flag = torch.tensor([int(refused)], device=device)
    dist.broadcast(flag, src=0)
    return bool(flag.item())


def setup(tc: TrainConfig) -> tuple[Run, Progress, bool]:
    """Build the run: ranks and device, model, loaders, optimizer, schedule, metrics; restore a checkpoint
    with ``tc.resume``. Returns (run, progress, resumed).

    Everything that can refuse the run (the run folder, the data, the checkpoint to resume) is checked
    before anything is written: a :class:`SetupError` leaves ``tc.out`` as it was."""
    rank, world, device = setup_distributed(tc.device)
    out = Path(tc.out)
    if never_checkpointed(tc.resume, out):  # killed before its first checkpoint: start it again from step 0
        if rank == 0:
            print(f"--resume: {out} holds no checkpoint yet (stopped before its first); starting it again "
                  "from step 0", file=sys.stderr)
        tc = replace(tc, resume=None, overwrite=True)
    problem = run_dir_problem(out, bool(tc.resume), tc.overwrite) if rank == 0 else None
    if _refused_on_rank0(problem is not None, world, device):
        raise problem or SetupError(f"--out {out}: refused on rank 0 (its message says why)")

    resume_meta = None
    if tc.resume:
        try:
            resume_meta, state_tensors, optim_state = ckpt_io.load_training_state(tc.resume)
        except ckpt_io.CheckpointError as exc:
            raise SetupError(f"--resume: {exc}") from None
        check_resumable(resume_meta, tc.resume)
        try:  # sizes bounded before any model is built from it
            cfg = ckpt_io.read_config(ckpt_io.resolve(tc.resume))
        except ckpt_io.CheckpointError as exc:
            raise SetupError(f"--resume: {exc}") from None
    else:  # the number of tactile tokens and the layout come from the store (not from glove20)
        layout = open_stores(tc.data).layout
        overrides = dict(tc.model)
        if len(layout) and overrides.get("num_tactile") is None:
            overrides.update(layout=layout.id, num_tactile=len(layout))
        cfg = make_config(tc.preset, **overrides)

    torch.manual_seed(tc.seed)
    np.random.seed(tc.seed)
    model = FusionMAE(cfg).to(device)
    loader, val_loader = make_loaders(tc, cfg, world)
    accum = max(1, tc.accum_steps)
    steps_per_epoch = len(loader) // accum
    if steps_per_epoch == 0:
        raise SetupError(f"{len(loader)} batches an epoch cannot make one step of {accum} accumulated batches "
                         "(a smaller --batch-size or --accum-steps?)")
    if resume_meta is not None:
        check_resumable(resume_meta, tc.resume, steps_per_epoch)
    if rank == 0:  # every check passed: now the run folder
        if tc.overwrite and (out / CONFIG).is_file():
            clear_run(out)
        out.mkdir(parents=True, exist_ok=True)
    total = tc.max_steps or tc.epochs * steps_per_epoch
    eff_batch = tc.batch_size * accum * world
    lr = tc.lr if tc.lr is not None else PRESET_LR.get(tc.preset, tc.base_lr * eff_batch / 256)
    warmup = tc.warmup_steps if tc.warmup_steps is not None else round(tc.warmup_epochs * steps_per_epoch)
    groups = param_groups_weight_decay(model, tc.weight_decay, no_weight_decay_list=model.no_weight_decay())
    # fused: one kernel a step over every tensor (the tiny preset's 92 tensors: ~4x faster than the per-tensor loop on the CPU)
    optimizer = torch.optim.AdamW(groups, lr=lr, betas=tuple(tc.betas), fused=device.type in ("cpu", "cuda"))
    scheduler = make_schedule(optimizer, warmup, total, tc.min_lr)

    progress = Progress(step=0)
    if resume_meta is not None:
        model.load_state_dict(ckpt_io.load_file_state(tc.resume))
        optimizer.load_state_dict(optim_state)
        scheduler.load_state_dict(resume_meta["scheduler"])
        warmup = scheduler.warmup_t  # the checkpoint's schedule continues
        ckpt_io.set_rng(state_tensors)
        progress = Progress(step=int(resume_meta["step"]), last_good=str(ckpt_io.resolve(tc.resume)))

    autocast, bf16 = autocast_context(tc.amp, device)
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    metrics = Metrics(out, progress.step if resume_meta is not None else None, rank == 0)
    if rank == 0:
        write_json(out / CONFIG, asdict(tc), strict=False, default=str)
    run = Run(tc=tc, cfg=cfg, dir=out, rank=rank, world=world, device=device, model=model, net=net,
              optimizer=optimizer, scheduler=scheduler, loader=loader, val_loader=val_loader, accum=accum,
              steps_per_epoch=steps_per_epoch, total=total, warmup=warmup, lr=lr, eff_batch=eff_batch,
              autocast=autocast, bf16=bf16, metrics=metrics, t_start=time.perf_counter(),
              train_prior=train_prior(tc.data) if model.use_tactile and val_loader is not None else None)
    return run, progress, resume_meta is not None


def train_prior(stores: list[str]) -> np.ndarray:
    """Each pad's contact rate over the train split's frames (read a record batch at a time)."""
    import vtdata

    ds = vtdata.open(stores)
    total, n = 0, None
    width = len(ds.layout)  # the store's sensors (the column is a list of that many since schema 3)
    for rb in ds.iter_frames(columns=["tactile"], filter={"split": "train"}):
        col = rb.column("tactile")
        x = np.asarray(col.flatten().to_numpy(zero_copy_only=False), np.float64).reshape(-1, width)
        n = x.sum(0) if n is None else n + x.sum(0)
        total += len(x)
    return n / total if total else None


def train(tc: TrainConfig) -> dict:
    """Run (or resume) a training run; returns a summary. Raises :class:`NonFiniteLoss` on a NaN/inf loss,
    and :class:`SetupError` before anything is written for a run that cannot start (:class:`RunExists`:
    ``tc.out`` holds a run and neither ``resume`` nor ``overwrite`` is set; :class:`CannotResume`: a
    checkpoint that cannot be continued exactly; bad ``--data``).

    Progress: a tqdm bar when ``tc.progress`` and stderr is a terminal; a line per epoch on stdout always."""
    run, progress, resumed = setup(tc)
    n_epochs = math.ceil(run.total / run.steps_per_epoch)
    bar_on = run.main and tc.progress and sys.stderr.isatty()  # a bar on a terminal; in logs, a line an epoch
    say = tqdm.write if bar_on else (lambda line: print(line, flush=True))
    first_val = validate(run, progress, -1) if not resumed else None
    if run.main and first_val is not None:
        say(f"before training (step {progress.step}): val loss {first_val['loss']:.4f}{tactile_summary(first_val)}")
    last_val = first_val
    bar = tqdm(total=run.total, initial=progress.step, desc="train", unit="step", disable=not bar_on,
               dynamic_ncols=True)
    run.model.train()
    t_steps = time.perf_counter()
    try:
        for epoch in range(progress.step // run.steps_per_epoch, n_epochs):
            if progress.step >= run.total:
                break
            stats = train_one_epoch(run, epoch, progress, bar)
            val = validate(run, progress, epoch)
            last_val = val if val is not None else last_val
            save(run, progress, epoch)
            if run.main:
                say(epoch_line(run, epoch, n_epochs, progress, stats, val))
    finally:
        bar.close()
        run.metrics.close()
    elapsed = time.perf_counter() - t_steps
    summary = {"steps": progress.step, "epochs": n_epochs, "steps_per_epoch": run.steps_per_epoch,
               "world_size": run.world, "bf16": run.bf16, "effective_batch": run.eff_batch, "lr": run.lr,
               "checkpoint": progress.last_good,
               "val_first": first_val, "val_last": last_val, "loader_wait_s": progress.wait_s, "train_s": elapsed,
               "weights_sha256": weights_digest(run.model)}
    if run.world > 1:
        write_json(run.dir / f"rank{run.rank}.json", {
            "rank": run.rank, "steps": progress.step, "steps_run": progress.steps_run,
            "weights_sha256": summary["weights_sha256"]}, indent=None, strict=False)
        dist.barrier()
    if run.main:
        write_json(run.dir / "summary.json", summary)
    return summary


def cleanup_distributed() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use `vtmae train` (python -m vtmae.cli train)")
