"""Batches balanced over the values of a frames column: a webdataset-style stage of the loader.

DAgger's student must see every task equally often in every batch, however many frames each task's
episodes left in the aggregate (tasks that end early on success leave fewer). The stage keeps one pool
of (shard, row) references per value and emits a batch once each pool holds its quota.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from vtdata.store.reader import ShardSource, batch_column, read_rows


def balanced(batch_size: int, column: str, values: Sequence, cap: int):
    """A webdataset-style stage: rows -> lists of ``batch_size`` rows holding each of ``values`` of frames
    column ``column`` equally often (counts differ by at most one; which values get the one more rotates).

    Rows of each value wait in their own pool; a pool past ``cap`` rows drops its oldest (rows of an
    abundant value are skipped rather than held: memory stays bounded, and the source cycles)."""
    values = list(values)
    if not values:
        raise ValueError(f"balance={column!r}: the shards hold no values of {column!r}")
    base, extra = divmod(batch_size, len(values))
    if base == 0:
        raise ValueError(f"balance={column!r}: batch_size {batch_size} is smaller than the {len(values)} values to balance")

    def stage(rows):
        pools: dict = {v: deque() for v in values}
        k = 0
        quota = _quotas(values, base, extra, k)
        for shard, r in rows:
            v = shard.columns[column][r]
            pool = pools.get(v)
            if pool is None:
                raise KeyError(f"{shard.src.path}: {column} {v!r} is not among the values to balance {values}")
            if len(pool) >= cap:
                pool.popleft()
            pool.append((shard, r))
            if len(pool) >= quota[v] and all(len(pools[u]) >= quota[u] for u in values):
                yield [pools[u].popleft() for u in values for _ in range(quota[u])]
                k += 1
                quota = _quotas(values, base, extra, k)
    return stage


def _quotas(values: list, base: int, extra: int, k: int) -> dict:
    n = len(values)
    return {v: base + (1 if (i - k) % n < extra else 0) for i, v in enumerate(values)}


def shard_values(sources: Sequence[ShardSource], column: str) -> list:
    """The distinct values of frames column ``column`` in these shards (read from their row groups)."""
    found: set = set()
    for src in sources:
        col = batch_column(read_rows(src.row_groups, [column], "shard", src.name), column)
        if col is None or (isinstance(col, np.ndarray) and col.ndim != 1):
            raise ValueError(f"{src.path}: frames column {column!r} has nulls or is not a scalar column; cannot balance on it")
        found.update(col.tolist() if isinstance(col, np.ndarray) else col)
    return sorted(found)
