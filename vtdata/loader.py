"""PyTorch loading from WebDataset shards: split by node and worker, deterministic per (seed, epoch),
and the same number of batches on every rank (uneven shards must not hang DDP)."""

from __future__ import annotations

import io
import itertools
import json
import multiprocessing
import random
from collections.abc import Callable, Sequence

import cv2
import numpy as np
import torch
import webdataset as wds
from torch.utils.data import IterableDataset, default_collate, get_worker_info

from vtdata.layout import Layout

# workers fork from a server that has already imported the heavy modules, but started no threads
multiprocessing.set_forkserver_preload(["torch", "cv2", "webdataset", "vtdata.loader"])

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
JSON_FIELDS = ("session_id", "frame_index", "timestamp_ns", "task_id")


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


_NPY_HEADERS: dict[bytes, tuple[int, np.dtype, tuple]] = {}


def _npy(data: bytes) -> np.ndarray:
    """A ``.npy`` member. Each distinct header is parsed once by numpy (no pickles), then reused: the
    samples of a store share a handful of headers, and np.load's per-call parsing was a third of a
    small member's cost."""
    key = bytes(data[:128])
    hit = _NPY_HEADERS.get(key)
    if hit is None:
        buf = io.BytesIO(data)
        version = np.lib.format.read_magic(buf)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read_header(buf)
        if fortran or dtype.hasobject:
            return np.load(io.BytesIO(data), allow_pickle=False)
        hit = (buf.tell(), dtype, shape)
        if len(_NPY_HEADERS) < 64 and hit[0] <= 128:
            _NPY_HEADERS[key] = hit
    offset, dtype, shape = hit
    return np.frombuffer(data, dtype=dtype, offset=offset, count=int(np.prod(shape))).reshape(shape)


class ShardSamples(IterableDataset):
    """Batches from shards. Each (rank, worker) yields exactly ``batches_per_worker`` batches an epoch."""

    def __init__(self, shards: Sequence[dict], fields: Sequence[str], layout: Layout, batch_size: int,
                 image_size: int | None, image_format: str, tactile: str, augment: Callable | None,
                 shuffle_buffer: int, seed: int, epoch_length: int | None, num_workers: int):
        self.urls = [s["path"] for s in sorted(shards, key=lambda s: s["path"])]
        self.fields, self.layout, self.batch_size = tuple(fields), layout, batch_size
        self.image_size, self.image_format, self.tactile = image_size, image_format, tactile
        self.augment, self.shuffle_buffer, self.seed = augment, shuffle_buffer, seed
        self.rank, self.world = dist_info()
        self.num_workers = max(num_workers, 1)
        samples = sum(s["samples"] for s in shards)
        per_rank = (epoch_length or samples) // (self.world * batch_size)
        self.batches_per_worker = per_rank // self.num_workers
        if self.batches_per_worker == 0:
            raise ValueError(f"{samples} samples cannot fill one batch of {batch_size} per worker on "
                             f"{self.world} rank(s) x {self.num_workers} worker(s); lower batch_size or workers")
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.batches_per_worker * self.num_workers

    def __iter__(self):
        info = get_worker_info()
        worker = info.id if info else 0
        slot, n_slots = self.rank * self.num_workers + worker, self.world * self.num_workers
        mine = [self.urls[i] for i in assign_shards(len(self.urls), self.seed, self.epoch, slot, n_slots)]
        rng = random.Random(hash((self.seed, self.epoch, slot)))
        np_rng = np.random.default_rng([self.seed, self.epoch, slot])

        def shard_cycle():
            for url in itertools.cycle(mine):
                yield {"url": url}

        stages = [shard_cycle, wds.tarfile_to_samples()]
        if self.shuffle_buffer > 1:
            stages.append(wds.shuffle(self.shuffle_buffer, initial=min(self.shuffle_buffer, 100), rng=rng))
        stages += [wds.map(lambda s: self._decode(s, np_rng)),
                   wds.batched(self.batch_size, collation_fn=_collate, partial=False)]
        yield from itertools.islice(wds.DataPipeline(*stages), self.batches_per_worker)

    def _decode(self, sample: dict, rng: np.random.Generator) -> dict:
        out: dict = {}
        meta = json.loads(sample["json"]) if "json" in sample else {}
        for f in self.fields:
            if f == "image":
                img = cv2.cvtColor(cv2.imdecode(np.frombuffer(sample["jpg"], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                if self.image_size and img.shape[0] != self.image_size:
                    img = cv2.resize(img, (self.image_size, self.image_size), interpolation=cv2.INTER_AREA)
                if self.augment is not None:
                    img = self.augment(img, rng)
                out["image"] = _image_tensor(img, self.image_format)
            elif f == "tactile":
                key = "tactile.npy" if self.tactile == "binary" else "tactile_raw.npy"
                out["tactile"] = torch.from_numpy(_npy(sample[key]).astype(np.float32))
            elif f == "mask":
                out["mask"] = torch.from_numpy(cv2.imdecode(np.frombuffer(sample["mask.png"], np.uint8), cv2.IMREAD_UNCHANGED))
            elif f == "key":
                out["key"] = sample["__key__"]
            elif f in JSON_FIELDS:
                v = meta.get(f)
                out[f] = -1 if v is None and f == "task_id" else v
            elif f + ".npy" in sample:
                out[f] = torch.from_numpy(_npy(sample[f + ".npy"]).astype(np.float32))
            else:
                raise KeyError(f"sample {sample['__key__']} has no field {f!r}; members: {sorted(k for k in sample if not k.startswith('_'))}")
        return out


def _image_tensor(img: np.ndarray, fmt: str) -> torch.Tensor:
    """CHW as a view: the batch's stack makes the one contiguous copy."""
    if fmt == "uint8":
        return torch.from_numpy(img).permute(2, 0, 1)
    x = (img.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return torch.from_numpy(x).permute(2, 0, 1)


def _collate(samples: list[dict]) -> dict:
    out = {}
    for k in samples[0]:
        vals = [s[k] for s in samples]
        if isinstance(vals[0], torch.Tensor):
            out[k] = default_collate(vals)  # in a worker it stacks straight into shared memory: no copy on transfer
        elif isinstance(vals[0], (int, float)) and not isinstance(vals[0], bool):
            out[k] = torch.tensor(vals)
        else:
            out[k] = vals
    return out


def _one_cv2_thread(_worker_id: int) -> None:
    """Worker processes are the parallelism: OpenCV's own threads would oversubscribe the cores."""
    cv2.setNumThreads(1)


class StoreLoader:
    """Iterate batches; call :meth:`set_epoch` before each epoch for a new, reproducible order."""

    def __init__(self, dataset: ShardSamples, num_workers: int, mp_context: str | None = "forkserver"):
        self.dataset = dataset
        # forkserver by default: a forked copy of a process whose OpenCV thread pool (or EGL context)
        # is running can deadlock in its first cv2 call
        ctx = mp_context if num_workers > 0 else None
        self.loader = torch.utils.data.DataLoader(dataset, batch_size=None, num_workers=num_workers,
                                                  pin_memory=torch.cuda.is_available(), persistent_workers=False,
                                                  multiprocessing_context=ctx, worker_init_fn=_one_cv2_thread)

    def set_epoch(self, epoch: int) -> None:
        self.dataset.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.dataset)

    def __iter__(self):
        return iter(self.loader)


def make_loader(shards: Sequence[dict], layout: Layout, fields: Sequence[str] = ("image", "tactile"),
                image_size: int | None = None, augment: Callable | None = None, shuffle_buffer: int = 1000,
                batch_size: int = 32, num_workers: int = 0, seed: int = 0, epoch_length: int | None = None,
                image_format: str = "uint8", tactile: str = "binary", mp_context: str | None = "forkserver") -> StoreLoader:
    """Batches of ``fields`` (image, tactile, mask, proprio, key, session_id, frame_index, timestamp_ns,
    task_id, or any ``.npy`` member). ``image_format`` uint8 (CHW) or float (ImageNet-normalised);
    ``tactile`` binary or raw. ``epoch_length`` in samples over all ranks (default: the split's size).
    ``mp_context`` starts the worker processes ("forkserver", "spawn" or "fork")."""
    if image_format not in ("uint8", "float"):
        raise ValueError(f"image_format {image_format!r}: expected 'uint8' or 'float'")
    if tactile not in ("binary", "raw"):
        raise ValueError(f"tactile {tactile!r}: expected 'binary' or 'raw'")
    ds = ShardSamples(shards, fields, layout, batch_size, image_size, image_format, tactile, augment,
                      shuffle_buffer, seed, epoch_length, num_workers)
    return StoreLoader(ds, num_workers, mp_context)
