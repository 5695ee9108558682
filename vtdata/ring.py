"""Image batch buffers in shared memory, reused across steps by the loader's workers.

A fresh shared-memory tensor per batch costs a page fault per page in the main process; slots made
once and handed back when a batch is collected do not. Used by :mod:`vtdata.loader`.
"""

from __future__ import annotations

import shutil
import weakref

import numpy as np
import torch

PREFETCH = 4  # batches in flight per worker: slack, so one slow batch does not stall the other worker (in-order delivery)
RING_SLOTS = PREFETCH + 3  # batches of a worker alive at once: prefetched, held by the loop (2), in the making (1)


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
