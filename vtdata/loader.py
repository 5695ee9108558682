"""PyTorch loading from a store's shards: split by node and worker, deterministic per (seed, epoch),
and the same number of batches on every rank (uneven shards must not hang DDP).

The sample path is three stages in a ``webdataset.DataPipeline`` (:meth:`ShardSamples.stages`):

    shard_rows (this slot's shards, rows in a seeded order)  ->  webdataset.shuffle  ->
    webdataset.batched(BatchDecoder)  (columns gathered, JPEGs decoded straight into the batch)

Why not ``webdataset.tarfile_to_samples``: its tar expansion costs more per sample than the JPEG
decode it feeds (figures in the README). So each worker reads a shard's frame rows from the Parquet
``frames`` table (which records every JPEG's offset), slices the JPEGs out of the memory-mapped tar
(:class:`vtdata.store.reader.OpenShard`), and decodes into batch buffers it reuses once the main
process has let go of them (:class:`vtdata.ring.BatchRing`). The shards stay plain WebDataset tars
for any other reader. Members the table does not hold (``mask.png``, extra ``.npy``) are found by
one pass over the shard's tar headers.
"""

from __future__ import annotations

import io
import itertools
import multiprocessing
import os
import random
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import pyarrow as pa
import torch
import webdataset as wds
from torch.utils.data import IterableDataset, get_worker_info

from vtdata.balance import balanced, shard_values
from vtdata.images import decode_into, decode_rgb, jpeg_size
from vtdata.procs import watch
from vtdata.ring import PREFETCH, BatchRing, ring_slots
from vtdata.store.reader import STRING_FIELDS, OpenShard, ShardSource

_PRELOAD = ["torch", "cv2", "webdataset", "vtdata.loader"]  # what the fork server imports before forking workers


def dist_info() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def assign_shards(n_shards: int, seed: int, epoch: int, slot: int, n_slots: int) -> list[int]:
    """The shards one (rank, worker) slot reads this epoch: a seeded permutation dealt round-robin.

    A slot left without a shard (more slots than shards) borrows one, so every slot yields data.
    """
    order = list(range(n_shards))
    random.Random(seed * 1_000_003 + epoch).shuffle(order)
    mine = order[slot::n_slots]
    return mine or [order[slot % n_shards]]


@dataclass(frozen=True)
class LoaderConfig:
    """What the user asked for; fixed once the loader is made (see :func:`make_loader` for the meaning)."""

    fields: tuple[str, ...]
    batch_size: int
    image_size: int | None
    tactile: str
    augment: Callable | None
    shuffle_buffer: int
    seed: int
    epoch_length: int | None
    num_workers: int
    balance: str | None = None

    @property
    def shuffled(self) -> bool:
        return self.shuffle_buffer > 1


def plan_fields(schema: pa.Schema | None, fields: Sequence[str], tactile: str) -> tuple[dict[str, str], dict[str, str]]:
    """Which frames column or shard member serves each field: ({field: column}, {field: member ext})."""
    columns, members = {}, {}
    for f in fields:
        if f == "image":
            continue
        if f == "mask":
            members[f] = "mask.png"
        elif f.startswith("image."):  # another camera's picture (profile role camera_NAME): member NAME.jpg
            members[f] = f[len("image."):] + ".jpg"
        elif f == "tactile":
            columns[f] = "tactile" if tactile == "binary" else "tactile_raw"
        elif schema is not None and schema.get_field_index(f) >= 0:
            columns[f] = f
        else:
            members[f] = f + ".npy"
    return columns, members


def image_batch_bytes(sources: Sequence[ShardSource], cfg: LoaderConfig) -> int:
    """Bytes of one image batch (a ring slot), from image_size or the first stored frame."""
    h, w = (cfg.image_size, cfg.image_size) if cfg.image_size else sources[0].first_image_size()
    return cfg.batch_size * h * w * 3


# -- stage 1: rows ------------------------------------------------------------------------------------------------
def shard_rows(mine: Sequence[ShardSource], columns: Sequence[str], members: Sequence[str], rng: np.random.Generator,
               shuffled: bool) -> Iterator[tuple[OpenShard, int]]:
    """(shard, row) of the given shards, over and over: each shard's rows permuted by ``rng`` when shuffled."""
    for src in itertools.cycle(mine):
        shard = OpenShard(src, columns, members)
        order = rng.permutation(shard.n) if shuffled else range(shard.n)
        for r in order:
            yield shard, int(r)


# -- stage 3: one batch ---------------------------------------------------------------------------------------------
def _npy(data) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


class BatchDecoder:
    """The collation of ``webdataset.batched``: a batch of numpy arrays (pickled by value to the main
    process: small), the image decoded into a ring slot and sent as its ticket when a slot is free."""

    def __init__(self, cfg: LoaderConfig, columns: dict[str, str], members: dict[str, str], ring: BatchRing | None,
                 worker: int, epoch: int, rng: np.random.Generator):
        self.cfg, self.columns, self.members = cfg, columns, members
        self.ring, self.worker, self.epoch, self.rng = ring, worker, epoch, rng

    def __call__(self, refs: list[tuple[OpenShard, int]]) -> dict:
        out: dict = {}
        for f in self.cfg.fields:
            if f == "image":
                out["image"] = self.images(refs)
            elif f in self.columns:
                out[f] = self.gather(refs, f)
            elif f == "mask":
                out[f] = np.stack([cv2.imdecode(np.frombuffer(s.member("mask.png", r), np.uint8), cv2.IMREAD_UNCHANGED) for s, r in refs])
            elif f.startswith("image."):  # (B, H, W, 3) uint8 RGB of another camera
                out[f] = np.stack([decode_rgb(bytes(s.member(self.members[f], r)), f"{s.src.path} sample {s.keys[r]} {f}")
                                   for s, r in refs])
            else:
                out[f] = np.stack([_npy(s.member(self.members[f], r)) for s, r in refs]).astype(np.float32)
        return out

    def gather(self, refs: list[tuple[OpenShard, int]], f: str):
        col = self.columns[f]
        values = []
        for s, r in refs:
            arr = s.columns[col]
            if arr is None:
                raise KeyError(f"{s.src.path}: frames column {col!r} is empty (null) for this shard; field {f!r} cannot be read")
            values.append(arr[r])
        if col in STRING_FIELDS:
            return values
        stacked = np.stack(values)
        if stacked.dtype.kind == "f" or stacked.ndim > 1:
            stacked = stacked.astype(np.float32)
        return stacked

    def images(self, refs: list[tuple[OpenShard, int]]):
        """Decode straight into a (B, H, W, 3) buffer: a ring slot when one is free (sent as a ticket)."""
        size, augment = self.cfg.image_size, self.cfg.augment
        s0, r0 = refs[0]
        if s0.size[r0] == 0:
            _no_image(s0, r0)
        first = s0.jpeg(r0)
        shape = (len(refs), size, size, 3) if size else (len(refs), *jpeg_size(first), 3)
        claimed = self.ring.claim(self.worker, self.epoch, shape, np.uint8) if self.ring is not None else None
        buf = claimed[0] if claimed is not None else np.empty(shape, np.uint8)
        direct = augment is None and not size  # the common case: straight into the batch, nothing else per image
        for i, (s, r) in enumerate(refs):
            data = s.jpeg(r)
            if (direct or (augment is None and jpeg_size(data) == (size, size))) and decode_into(data, buf[i]):
                continue  # not decodable, or another size: decode_rgb below says so, naming the sample
            where = f"{s.src.path} sample {s.keys[r]}"
            if s.size[r] == 0:
                _no_image(s, r)
            if augment is None and (not size or jpeg_size(data) == (size, size)):
                decode_rgb(data, where, out=buf[i])
                continue
            img = decode_rgb(data, where)
            if size and img.shape[:2] != (size, size):
                img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
            if augment is not None:
                img = augment(img, self.rng)
            if img.shape != buf.shape[1:]:
                raise ValueError(f"{where}: image {img.shape} differs from the batch's {buf.shape[1:]} (augment must keep the size)")
            buf[i] = img
        return claimed[1] if claimed is not None else buf


def _no_image(s: OpenShard, r: int):
    raise ValueError(f"{s.src.path} sample {s.keys[r]}: stored without an image (a store without camera); "
                     "leave 'image' out of fields")


# -- the dataset ---------------------------------------------------------------------------------------------------
class ShardSamples(IterableDataset):
    """Batches from shards. Each (rank, worker) yields exactly ``batches_per_worker`` batches an epoch.

    State shared with the worker processes is passed in, never written into the config: ``ring`` (the
    image slots), ``epoch_box`` (a shared tensor the persistent workers read the epoch from) and
    ``main_pid`` (the process iterating the loader; its workers end when it does) and ``environ`` (the
    object-storage settings of that process when it starts iterating: see :data:`WORKER_ENV`).
    """

    def __init__(self, sources: Sequence[ShardSource], cfg: LoaderConfig, ring: BatchRing | None = None,
                 epoch_box: torch.Tensor | None = None, main_pid: int | None = None):
        self.sources, self.cfg = list(sources), cfg
        self.ring, self.epoch_box, self.main_pid = ring, epoch_box, main_pid
        self.environ: dict[str, str] = {}
        self.batch_size = cfg.batch_size
        self.rank, self.world = dist_info()
        self.num_workers = max(cfg.num_workers, 1)
        samples = sum(s.samples for s in self.sources)
        per_rank = (cfg.epoch_length or samples) // (self.world * cfg.batch_size)
        self.batches_per_worker = per_rank // self.num_workers
        if self.batches_per_worker == 0:
            raise ValueError(f"{samples} samples cannot fill one batch of {cfg.batch_size} per worker on "
                             f"{self.world} rank(s) x {self.num_workers} worker(s); lower batch_size or workers")
        schema = self.sources[0].frames_schema() if self.sources else None
        self.columns, self.members = plan_fields(schema, cfg.fields, cfg.tactile)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        if self.epoch_box is not None:
            self.epoch_box[0] = self.epoch

    def _current_epoch(self) -> int:
        return int(self.epoch_box[0]) if self.epoch_box is not None else self.epoch

    def __len__(self) -> int:
        return self.batches_per_worker * self.num_workers

    def stages(self, worker: int, epoch: int) -> list:
        """The pipeline of one (rank, worker) slot for one epoch: rows -> shuffle -> batched decode."""
        cfg = self.cfg
        slot, n_slots = self.rank * self.num_workers + worker, self.world * self.num_workers
        rng = random.Random(hash((cfg.seed, epoch, slot)))
        np_rng = np.random.default_rng([cfg.seed, epoch, slot])
        if cfg.balance:  # every slot samples from all shards (in its own order), so every batch can hold every value
            mine = [self.sources[i] for i in np_rng.permutation(len(self.sources))]
        else:
            mine = [self.sources[i] for i in assign_shards(len(self.sources), cfg.seed, epoch, slot, n_slots)]
        columns = sorted(set(self.columns.values()) | ({cfg.balance} if cfg.balance else set()))
        members = sorted(set(self.members.values()))
        stages = [lambda: shard_rows(mine, columns, members, np_rng, cfg.shuffled)]
        if cfg.shuffled:  # rows come permuted per shard; the buffer mixes across shard boundaries
            stages.append(wds.shuffle(cfg.shuffle_buffer, initial=min(cfg.shuffle_buffer, 100), rng=rng))
        decoder = BatchDecoder(cfg, self.columns, self.members, self.ring, worker, epoch, np_rng)
        if cfg.balance:
            values = shard_values(self.sources, cfg.balance)
            stages += [balanced(cfg.batch_size, cfg.balance, values, cap=max(4 * cfg.batch_size, cfg.shuffle_buffer)),
                       wds.map(decoder)]
        else:
            stages.append(wds.batched(cfg.batch_size, collation_fn=decoder, partial=False))
        return stages

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        pipeline = wds.DataPipeline(*self.stages(info.id if info else 0, self._current_epoch()))
        yield from itertools.islice(pipeline, self.batches_per_worker)


def _as_is(batch: dict) -> dict:
    """Batches pass through untouched (the default would turn the numpy arrays into tensors in the worker,
    and every tensor then travels through its own shared-memory file)."""
    return batch


WORKER_ENV = ("AWS_", "VTDATA_", "FSSPEC_", "GOOGLE_", "AZURE_")
"""Prefixes of the environment variables a worker takes from the process iterating the loader when it
starts: a fork server keeps the environment it was started with, so credentials or an endpoint set after
it (in a notebook, by a test) would otherwise never reach the workers reading ``s3://`` shards."""


def _worker_environ() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k.startswith(WORKER_ENV)}


def _init_worker(_worker_id: int) -> None:
    """One OpenCV thread (the worker processes are the parallelism), the storage settings of the main
    process (:data:`WORKER_ENV`), and a watch on it."""
    cv2.setNumThreads(1)
    info = get_worker_info()
    if info is not None:
        os.environ.update(info.dataset.environ)
    main_pid = info.dataset.main_pid if info is not None else None
    if main_pid:
        watch(main_pid)


GUARD_MESSAGE = ('the loader\'s worker processes import this script to start (forkserver and spawn do), so the '
                 'loop over the loader must be under `if __name__ == "__main__":`')
"""Said when a script's top level iterates a loader with workers: each worker re-runs the script."""


def _starting_a_child() -> bool:
    """True while this process is a worker importing its parent's main script (multiprocessing's own test)."""
    return bool(getattr(multiprocessing.current_process(), "_inheriting", False))


def worker_context(mp_context: str | None, num_workers: int) -> str | None:
    """The ``multiprocessing_context`` of the DataLoader (None without workers)."""
    if num_workers <= 0:
        return None
    if mp_context == "forkserver":  # workers fork from a server that has imported the heavy modules, but started no threads
        multiprocessing.set_forkserver_preload(_PRELOAD)
    return mp_context


class StoreLoader:
    """Iterate batches; call :meth:`set_epoch` before each epoch for a new, reproducible order.

    Images come as (B, 3, H, W) in channels-last memory (decoded HWC, not transposed: convolutions
    take it as is; call ``.contiguous()`` for NCHW memory). Shared memory held: up to RING_SLOTS image
    batches per worker (fewer when /dev/shm is small).
    """

    def __init__(self, dataset: ShardSamples, num_workers: int, mp_context: str | None = "forkserver"):
        self.dataset = dataset
        # forkserver by default: a forked copy of a process whose OpenCV thread pool (or EGL context)
        # is running can deadlock in its first cv2 call
        ctx = worker_context(mp_context, num_workers)
        self.reruns_main = ctx in ("forkserver", "spawn")  # their workers import a script's top level first
        self.pin = torch.cuda.is_available()
        # workers live across epochs (starting them cost ~0.3 s an epoch); the epoch reaches them in dataset.epoch_box
        self.loader = torch.utils.data.DataLoader(dataset, batch_size=None, num_workers=num_workers,
                                                  persistent_workers=num_workers > 0, multiprocessing_context=ctx,
                                                  worker_init_fn=_init_worker, collate_fn=_as_is,
                                                  prefetch_factor=PREFETCH if num_workers > 0 else None)

    def set_epoch(self, epoch: int) -> None:
        self.dataset.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.dataset)

    def __iter__(self) -> Iterator[dict]:
        if self.loader.num_workers > 0 and _starting_a_child():
            # a worker importing a script that iterates a loader at its top level: it ends quietly, and the
            # main process says why (below) instead of multiprocessing's ~150 lines
            raise SystemExit(1)
        ring = self.dataset.ring
        if self.dataset.epoch_box is not None:
            self.dataset.main_pid = os.getpid()  # read by the workers when they start (first epoch)
        if self.loader.num_workers > 0:
            self.dataset.environ = _worker_environ()
        try:
            yield from self._batches(ring)
        except RuntimeError as exc:
            if self.reruns_main and "exited unexpectedly" in str(exc):
                raise RuntimeError(f"loader workers exited at start; if this is a script: {GUARD_MESSAGE}") from None
            raise

    def _batches(self, ring: BatchRing | None) -> Iterator[dict]:
        for batch in self.loader:
            for k, v in batch.items():
                if k == "image" and isinstance(v, tuple):
                    v = ring.batch(v)
                if isinstance(v, np.ndarray):
                    v = torch.from_numpy(v)
                if isinstance(v, torch.Tensor):
                    if k == "image":
                        v = v.permute(0, 3, 1, 2)
                    batch[k] = v.pin_memory() if self.pin else v
            yield batch


def make_loader(sources: Sequence[ShardSource], fields: Sequence[str] = ("image", "tactile"),
                image_size: int | None = None, augment: Callable | None = None, shuffle_buffer: int = 1000,
                batch_size: int = 32, num_workers: int = 0, seed: int = 0, epoch_length: int | None = None,
                tactile: str = "binary", mp_context: str | None = "forkserver",
                balance: str | None = None) -> StoreLoader:
    """Batches of ``fields``: image, tactile, mask, key, session_id, frame_index, timestamp_ns, task_id,
    any other ``frames`` column (proprio, action, reward, ...) or any ``.npy`` shard member.

    ``image`` uint8 (B, 3, H, W) channels-last (a model normalises it itself);
    ``tactile`` binary or raw. ``shuffle_buffer`` 0 or 1 reads in stored order; otherwise each shard
    is read in a seeded random order and a buffer of that many samples mixes across shards.
    ``epoch_length`` in samples over all ranks (default: the split's size). ``augment(img, rng)`` maps
    an RGB uint8 HWC array to another of the same size. ``mp_context`` starts the worker processes
    ("forkserver", "spawn" or "fork"); under forkserver and spawn each worker first imports the main script,
    so a script's loop over the loader must be under ``if __name__ == "__main__":`` (else one line says so).
    ``balance`` (a frames column, e.g. ``task_id``) makes every batch
    hold each of that column's values equally often (± 1): every worker then samples from all shards in its
    own seeded order (with replacement across workers), rarer values more often."""
    if tactile not in ("binary", "raw"):
        raise ValueError(f"tactile {tactile!r}: expected 'binary' or 'raw'")
    cfg = LoaderConfig(tuple(fields), batch_size, image_size, tactile, augment, shuffle_buffer, seed,
                       epoch_length, num_workers, balance)
    ring = None
    if "image" in cfg.fields and sources:
        workers, slot = max(num_workers, 1), image_batch_bytes(sources, cfg)
        slots = ring_slots(workers, slot)
        ring = BatchRing(workers, slots, slot) if slots else None  # shared pages stay untouched until used
    shared = num_workers > 0  # persistent workers read the epoch from a shared tensor and watch this process
    epoch_box = torch.zeros(1, dtype=torch.int64).share_memory_() if shared else None
    dataset = ShardSamples(sources, cfg, ring=ring, epoch_box=epoch_box, main_pid=os.getpid() if shared else None)
    return StoreLoader(dataset, num_workers, mp_context)
