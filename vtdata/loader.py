"""PyTorch loading from a store's shards: split by node and worker, deterministic per (seed, epoch),
and the same number of batches on every rank (uneven shards must not hang DDP).

Why not ``webdataset.tarfile_to_samples``: on this 2-core machine its tar expansion costs ~95 us a
sample, a third of the JPEG decode it feeds, and a fresh shared-memory batch per step costs ~50 us a
sample in page faults. So each worker reads a shard's frame rows from the Parquet ``frames`` table
(which records every JPEG's offset), slices the JPEGs out of the memory-mapped tar, and decodes into
batch buffers it reuses once the main process has let go of them (:class:`BatchRing`). The pipeline
itself is webdataset's (``DataPipeline``, ``shuffle``, ``batched``), and the shards stay plain
WebDataset tars for any other reader. Members the table does not hold (``mask.png``, extra ``.npy``)
are found by one pass over the shard's tar headers.
"""

from __future__ import annotations

import io
import itertools
import mmap
import multiprocessing
import os
import random
import shutil
import tarfile
import weakref
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import simplejpeg
import torch
import webdataset as wds
from torch.utils.data import IterableDataset, get_worker_info

from vtdata.layout import Layout
from vtdata.procs import watch

# workers fork from a server that has already imported the heavy modules, but started no threads
multiprocessing.set_forkserver_preload(["torch", "cv2", "webdataset", "vtdata.loader"])

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
STRING_FIELDS = ("key", "session_id")
PREFETCH = 4  # batches in flight per worker: slack, so one slow batch does not stall the other worker (in-order delivery)
RING_SLOTS = PREFETCH + 3  # batches of a worker alive at once: prefetched, held by the loop (2), in the making (1)


def decode_rgb(data, where: str = "image", out: np.ndarray | None = None) -> np.ndarray:
    """A JPEG (any bytes-like object) as RGB uint8 (H, W, 3), decoded into ``out`` when given.

    simplejpeg rather than OpenCV: the same libjpeg-turbo output, 25 % faster here (its build uses the
    SIMD paths), and it decodes into a caller's buffer, which saves the copy into the batch.
    """
    try:
        img = simplejpeg.decode_jpeg(data, colorspace="RGB", buffer=out)
    except ValueError as exc:
        raise ValueError(f"{where}: JPEG data cannot be decoded ({len(memoryview(data))} bytes): {exc}") from None
    if out is not None and img.shape != out.shape:
        raise ValueError(f"{where}: image is {img.shape[1]}x{img.shape[0]}, the batch holds "
                         f"{out.shape[1]}x{out.shape[0]}; pass image_size to bring frames to one size")
    return img


def jpeg_size(data) -> tuple[int, int]:
    """(height, width) from the JPEG header alone."""
    h, w, _, _ = simplejpeg.decode_jpeg_header(data)
    return h, w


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


# -- what a worker needs to know about a shard --------------------------------------------------------------
@dataclass(frozen=True)
class ShardSource:
    """A shard and the ``frames`` row groups that describe its samples (found once, from Parquet statistics)."""

    path: str
    name: str
    samples: int
    row_groups: tuple[tuple[str, tuple[int, ...]], ...]


def shard_sources(stores: Sequence, split: str) -> list[ShardSource]:
    """One :class:`ShardSource` per shard of ``split``. Reads only Parquet footers."""
    out = []
    for store in stores:
        groups: dict[str, list[tuple[str, int]]] = {}
        for f in store.files("frames"):
            meta = pq.ParquetFile(f).metadata
            col = meta.schema.to_arrow_schema().get_field_index("shard")
            for i in range(meta.num_row_groups):
                st = meta.row_group(i).column(col).statistics
                names = [st.min, st.max] if st is not None and st.has_min_max else [None]
                for n in set(names):
                    groups.setdefault(n, []).append((f, i))
        for s in store.shards(split):
            rgs = groups.get(s["name"], []) + groups.get(None, [])  # row groups without statistics: read and filter
            by_file: dict[str, list[int]] = {}
            for f, i in rgs:
                by_file.setdefault(f, []).append(i)
            out.append(ShardSource(s["path"], s["name"], s["samples"], tuple((f, tuple(sorted(set(i)))) for f, i in by_file.items())))
    return sorted(out, key=lambda s: s.path)


def _npy(data) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


class OpenShard:
    """A shard opened in a worker: its tar memory-mapped and its rows' requested columns as arrays."""

    def __init__(self, src: ShardSource, columns: Sequence[str], members: Sequence[str]):
        self.src = src
        wanted = sorted({"shard", "image_offset", "image_bytes", "key", *columns})
        parts = [pq.ParquetFile(f).read_row_groups(list(rgs), columns=wanted) for f, rgs in src.row_groups]
        table = pa.concat_tables(parts) if parts else pa.table({c: pa.array([], pa.string()) for c in wanted})
        table = table.filter(pc.equal(table["shard"], src.name)).sort_by("image_offset")  # stored order
        self.n = table.num_rows
        if self.n != src.samples:
            raise ValueError(f"{src.path}: the manifest lists {src.samples} samples, the frames table has {self.n} rows for it")
        self.offset = table["image_offset"].to_numpy()
        self.size = table["image_bytes"].to_numpy()
        self.keys = table["key"].to_pylist()
        self.columns = {c: self._column(table, c) for c in columns}
        with open(src.path, "rb") as fh:
            self.mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        bad = (self.offset < 0) | (self.offset + self.size > len(self.mm))
        if bad.any():
            k = int(np.argmax(bad))
            raise ValueError(f"{src.path}: the frames table puts sample {self.keys[k]} at bytes {self.offset[k]}+{self.size[k]}, "
                             f"past the shard's {len(self.mm)} bytes (store damaged? `vtdata validate` lists the problems)")
        self.members = self._member_index(members, self.keys) if members else {}

    @staticmethod
    def _column(table: pa.Table, name: str):
        col = table[name].combine_chunks()
        if name in STRING_FIELDS:
            return col.to_pylist()
        if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
            if col.null_count:
                return None
            lengths = pc.list_value_length(col).to_numpy()
            if len(lengths) and (lengths != lengths[0]).any():
                raise ValueError(f"frames column {name!r} has rows of different lengths ({sorted(set(lengths.tolist()))[:5]}); cannot batch it")
            width = int(lengths[0]) if len(lengths) else 0
            return np.asarray(col.flatten().to_numpy(zero_copy_only=False), np.float32).reshape(-1, width)
        if name == "task_id":
            return col.fill_null(-1).to_numpy()
        return None if col.null_count else col.to_numpy(zero_copy_only=False)

    def _member_index(self, exts: Sequence[str], keys: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """(offset, size) per row of each member extension, from one pass over the tar headers."""
        row_of = {k: i for i, k in enumerate(keys)}
        found = {e: (np.full(self.n, -1, np.int64), np.zeros(self.n, np.int64)) for e in exts}
        with tarfile.open(self.src.path, "r:") as tar:
            for m in tar:
                key, _, ext = m.name.partition(".")
                if ext in found and key in row_of:
                    found[ext][0][row_of[key]], found[ext][1][row_of[key]] = m.offset_data, m.size
        for ext, (off, _) in found.items():
            if (off < 0).any():
                raise KeyError(f"{self.src.path}: sample {keys[int(np.argmax(off < 0))]} has no member {ext!r}")
        return found

    def member(self, ext: str, row: int) -> memoryview:
        off, size = self.members[ext]
        return memoryview(self.mm)[off[row]: off[row] + size[row]]

    def jpeg(self, row: int) -> np.ndarray:
        return np.frombuffer(self.mm, np.uint8, count=int(self.size[row]), offset=int(self.offset[row]))


# -- batch buffers reused across steps -----------------------------------------------------------------------
def ring_slots(workers: int, slot_bytes: int, shm: str = "/dev/shm") -> int:
    """Slots per worker: RING_SLOTS, fewer when they would take more than half the free shared memory
    (a container's /dev/shm is often 64 MB, and a page past it is a SIGBUS, not an error), none below 2."""
    try:
        free = shutil.disk_usage(shm).free
    except OSError:
        return RING_SLOTS
    fit = int(free // 2 // max(1, workers * slot_bytes))
    return min(RING_SLOTS, fit) if fit >= 2 else 0


class BatchRing:
    """Image batch buffers in shared memory, made once by the main process and written by the workers.

    A worker decodes into a free slot and sends only a ticket (worker, slot, token, shape, dtype); the
    main process views the slot in place: no file descriptor passed, no fresh pages faulted per batch.
    ``flags[worker, slot]`` holds the token of the batch in a slot (0: free): the worker claims free
    slots, and the main process frees one when the batch's array is garbage-collected (a finalizer),
    so a batch the user keeps is never overwritten. Out of free slots, a worker sends a fresh tensor.
    """

    def __init__(self, workers: int, slots: int, slot_bytes: int):
        self.slot_bytes = slot_bytes
        storage = torch.UntypedStorage._new_shared(workers * slots * slot_bytes)  # pages stay untouched until used
        self.data = torch.empty(0, dtype=torch.uint8).set_(storage).view(workers, slots, slot_bytes)
        self.flags = torch.zeros((workers, slots), dtype=torch.int64).share_memory_()
        self._counter = 0

    def __getstate__(self) -> dict:
        return {"slot_bytes": self.slot_bytes, "data": self.data, "flags": self.flags}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state, _counter=0)

    def claim(self, worker: int, epoch: int, shape: tuple, dtype: np.dtype) -> tuple[np.ndarray, tuple] | None:
        nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
        if nbytes > self.slot_bytes:
            return None
        flags = self.flags.numpy()
        for k in range(flags.shape[1]):
            if flags[worker, k] == 0:
                self._counter += 1
                token = (epoch + 1) << 32 | self._counter
                flags[worker, k] = token
                view = self.data.numpy()[worker, k, :nbytes].view(dtype).reshape(shape)
                return view, (worker, k, token, tuple(shape), np.dtype(dtype).str)
        return None

    def batch(self, ticket: tuple) -> torch.Tensor:
        """The main process's tensor for a ticket; its slot is freed when every view of it is gone."""
        worker, k, token, shape, dtype = ticket
        nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
        view = self.data.numpy()[worker, k, :nbytes].view(dtype).reshape(shape)  # a new array object per batch
        weakref.finalize(view, self._release, worker, k, token).atexit = False
        return torch.from_numpy(view)

    def _release(self, worker: int, k: int, token: int) -> None:
        flags = self.flags.numpy()
        if flags[worker, k] == token:
            flags[worker, k] = 0


# -- the dataset -------------------------------------------------------------------------------------------------
@dataclass
class LoaderConfig:
    fields: tuple[str, ...]
    batch_size: int
    image_size: int | None
    image_format: str
    tactile: str
    augment: Callable | None
    shuffle_buffer: int
    seed: int
    epoch_length: int | None
    num_workers: int
    ring: BatchRing | None = field(default=None, repr=False)
    main_pid: int | None = None  # the process iterating the loader; its workers end when it does
    epoch_box: torch.Tensor | None = field(default=None, repr=False)  # shared: persistent workers read the epoch here


class ShardSamples(IterableDataset):
    """Batches from shards. Each (rank, worker) yields exactly ``batches_per_worker`` batches an epoch."""

    def __init__(self, sources: Sequence[ShardSource], cfg: LoaderConfig, layout: Layout):
        self.sources, self.cfg, self.layout = list(sources), cfg, layout
        self.batch_size = cfg.batch_size
        self.rank, self.world = dist_info()
        self.num_workers = max(cfg.num_workers, 1)
        samples = sum(s.samples for s in self.sources)
        per_rank = (cfg.epoch_length or samples) // (self.world * cfg.batch_size)
        self.batches_per_worker = per_rank // self.num_workers
        if self.batches_per_worker == 0:
            raise ValueError(f"{samples} samples cannot fill one batch of {cfg.batch_size} per worker on "
                             f"{self.world} rank(s) x {self.num_workers} worker(s); lower batch_size or workers")
        self.columns, self.members = self._plan_fields(cfg.fields)
        self.epoch = self._epoch_now = 0
        self._worker = 0

    def image_batch_bytes(self) -> int:
        """Bytes of one image batch (the ring's slot size), from image_size or the first stored frame."""
        if self.cfg.image_size:
            h = w = self.cfg.image_size
        else:
            src = self.sources[0]
            f, rgs = src.row_groups[0]
            t = pq.ParquetFile(f).read_row_group(rgs[0], columns=["image_offset", "image_bytes"]).slice(0, 1).to_pylist()[0]
            with open(src.path, "rb") as fh:
                fh.seek(t["image_offset"])
                h, w = jpeg_size(fh.read(t["image_bytes"]))
        return self.batch_size * h * w * 3 * (1 if self.cfg.image_format == "uint8" else 4)

    def _plan_fields(self, fields: Sequence[str]) -> tuple[dict[str, str], dict[str, str]]:
        """Which frames column or shard member serves each field."""
        schema = pq.ParquetFile(self.sources[0].row_groups[0][0]).schema_arrow if self.sources and self.sources[0].row_groups else None
        columns, members = {}, {}
        for f in fields:
            if f == "image":
                continue
            if f == "mask":
                members[f] = "mask.png"
            elif f == "tactile":
                columns[f] = "tactile" if self.cfg.tactile == "binary" else "tactile_raw"
            elif schema is not None and schema.get_field_index(f) >= 0:
                columns[f] = f
            else:
                members[f] = f + ".npy"
        return columns, members

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        if self.cfg.epoch_box is not None:
            self.cfg.epoch_box[0] = self.epoch

    def _current_epoch(self) -> int:
        return int(self.cfg.epoch_box[0]) if self.cfg.epoch_box is not None else self.epoch

    def __len__(self) -> int:
        return self.batches_per_worker * self.num_workers

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        worker = info.id if info else 0
        slot, n_slots = self.rank * self.num_workers + worker, self.world * self.num_workers
        epoch = self._epoch_now = self._current_epoch()
        mine = [self.sources[i] for i in assign_shards(len(self.sources), self.cfg.seed, epoch, slot, n_slots)]
        rng = random.Random(hash((self.cfg.seed, epoch, slot)))
        np_rng = np.random.default_rng([self.cfg.seed, epoch, slot])
        ring = self.cfg.ring
        self._worker = worker
        stages = [lambda: self._rows(mine, np_rng)]
        if self.cfg.shuffle_buffer > 1:  # rows come permuted per shard; the buffer mixes across shard boundaries
            stages.append(wds.shuffle(self.cfg.shuffle_buffer, initial=min(self.cfg.shuffle_buffer, 100), rng=rng))
        stages.append(wds.batched(self.batch_size, collation_fn=lambda refs: self._collate(refs, ring, np_rng), partial=False))
        yield from itertools.islice(wds.DataPipeline(*stages), self.batches_per_worker)

    def _rows(self, mine: list[ShardSource], rng: np.random.Generator) -> Iterator[tuple[OpenShard, int]]:
        member_exts = sorted(set(self.members.values()))
        for src in itertools.cycle(mine):
            shard = OpenShard(src, sorted(set(self.columns.values())), member_exts)
            order = rng.permutation(shard.n) if self.cfg.shuffle_buffer > 1 else range(shard.n)
            for r in order:
                yield shard, int(r)

    # -- one batch -------------------------------------------------------------------------------------------
    def _collate(self, refs: list[tuple[OpenShard, int]], ring: BatchRing | None, rng: np.random.Generator) -> dict:
        """A batch of numpy arrays (pickled by value to the main process: small), the image as a ring ticket."""
        out: dict = {}
        for f in self.cfg.fields:
            if f == "image":
                out["image"] = self._images(refs, ring, rng)
            elif f in self.columns:
                out[f] = self._gather(refs, f)
            elif f == "mask":
                out[f] = np.stack([cv2.imdecode(np.frombuffer(s.member("mask.png", r), np.uint8), cv2.IMREAD_UNCHANGED) for s, r in refs])
            else:
                out[f] = np.stack([_npy(s.member(self.members[f], r)) for s, r in refs]).astype(np.float32)
        return out

    def _gather(self, refs: list[tuple[OpenShard, int]], f: str):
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

    def _images(self, refs: list[tuple[OpenShard, int]], ring: BatchRing | None, rng: np.random.Generator):
        """Decode straight into a (B, H, W, 3) buffer: a ring slot when one is free (sent as a ticket)."""
        size, augment = self.cfg.image_size, self.cfg.augment
        first = refs[0][0].jpeg(refs[0][1])
        shape = (len(refs), size, size, 3) if size else (len(refs), *jpeg_size(first), 3)
        final = np.uint8 if self.cfg.image_format == "uint8" else np.float32
        claimed = ring.claim(self._worker, self._epoch_now, shape, final) if ring is not None else None
        buf = claimed[0] if claimed is not None and final == np.uint8 else np.empty(shape, np.uint8)
        direct = augment is None and not size  # the common case: straight into the batch, nothing else per image
        for i, (s, r) in enumerate(refs):
            data = s.jpeg(r)
            if direct or (augment is None and jpeg_size(data) == (size, size)):
                try:
                    if simplejpeg.decode_jpeg(data, colorspace="RGB", buffer=buf[i]).shape == buf.shape[1:]:
                        continue
                except ValueError:
                    pass  # not decodable, or another size: decode_rgb below says so, naming the sample
            where = f"{s.src.path} sample {s.keys[r]}"
            if augment is None and (not size or jpeg_size(data) == (size, size)):
                decode_rgb(data, where, out=buf[i])
                continue
            img = decode_rgb(data, where)
            if size and img.shape[:2] != (size, size):
                img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
            if augment is not None:
                img = augment(img, rng)
            if img.shape != buf.shape[1:]:
                raise ValueError(f"{where}: image {img.shape} differs from the batch's {buf.shape[1:]} (augment must keep the size)")
            buf[i] = img
        if final == np.float32:
            x = claimed[0] if claimed is not None else np.empty(shape, np.float32)
            np.multiply(buf, 1.0 / (255.0 * IMAGENET_STD), out=x)
            x -= IMAGENET_MEAN / IMAGENET_STD
            buf = x
        return claimed[1] if claimed is not None else buf


def _as_is(batch: dict) -> dict:
    """Batches pass through untouched (the default would turn the numpy arrays into tensors in the worker,
    and every tensor then travels through its own shared-memory file)."""
    return batch


def _init_worker(_worker_id: int) -> None:
    """One OpenCV thread (the worker processes are the parallelism), and a watch on the main process."""
    cv2.setNumThreads(1)
    info = get_worker_info()
    main_pid = info.dataset.cfg.main_pid if info is not None else None
    if main_pid:
        watch(main_pid)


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
        ctx = mp_context if num_workers > 0 else None
        self.pin = torch.cuda.is_available()
        if num_workers > 0:  # workers live across epochs (starting them cost ~0.3 s an epoch); the epoch reaches them here
            dataset.cfg.epoch_box = torch.full((1,), dataset.epoch, dtype=torch.int64).share_memory_()
            dataset.cfg.main_pid = os.getpid()
        self.loader = torch.utils.data.DataLoader(dataset, batch_size=None, num_workers=num_workers,
                                                  persistent_workers=num_workers > 0, multiprocessing_context=ctx,
                                                  worker_init_fn=_init_worker, collate_fn=_as_is,
                                                  prefetch_factor=PREFETCH if num_workers > 0 else None)
        if "image" in dataset.cfg.fields:
            workers, slot = max(num_workers, 1), dataset.image_batch_bytes()
            slots = ring_slots(workers, slot)
            dataset.cfg.ring = BatchRing(workers, slots, slot) if slots else None

    def set_epoch(self, epoch: int) -> None:
        self.dataset.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.dataset)

    def __iter__(self) -> Iterator[dict]:
        ring = self.dataset.cfg.ring
        self.dataset.cfg.main_pid = os.getpid()  # read by the workers when they start (first epoch)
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


def make_loader(sources: Sequence[ShardSource], layout: Layout, fields: Sequence[str] = ("image", "tactile"),
                image_size: int | None = None, augment: Callable | None = None, shuffle_buffer: int = 1000,
                batch_size: int = 32, num_workers: int = 0, seed: int = 0, epoch_length: int | None = None,
                image_format: str = "uint8", tactile: str = "binary", mp_context: str | None = "forkserver") -> StoreLoader:
    """Batches of ``fields``: image, tactile, mask, key, session_id, frame_index, timestamp_ns, task_id,
    any other ``frames`` column (proprio, action, reward, ...) or any ``.npy`` shard member.

    ``image_format`` uint8 or float (ImageNet-normalised), both (B, 3, H, W) channels-last;
    ``tactile`` binary or raw. ``shuffle_buffer`` 0 or 1 reads in stored order; otherwise each shard
    is read in a seeded random order and a buffer of that many samples mixes across shards.
    ``epoch_length`` in samples over all ranks (default: the split's size). ``augment(img, rng)`` maps
    an RGB uint8 HWC array to another of the same size. ``mp_context`` starts the worker processes
    ("forkserver", "spawn" or "fork")."""
    if image_format not in ("uint8", "float"):
        raise ValueError(f"image_format {image_format!r}: expected 'uint8' or 'float'")
    if tactile not in ("binary", "raw"):
        raise ValueError(f"tactile {tactile!r}: expected 'binary' or 'raw'")
    cfg = LoaderConfig(tuple(fields), batch_size, image_size, image_format, tactile, augment, shuffle_buffer, seed,
                       epoch_length, num_workers)
    return StoreLoader(ShardSamples(sources, cfg, layout), num_workers, mp_context)
