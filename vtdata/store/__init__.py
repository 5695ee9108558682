"""Stores: Parquet tables + WebDataset shards + an atomically replaced manifest (see design.md)."""

from vtdata.store.shard import Frame
from vtdata.store.writer import Writer

__all__ = ["Frame", "Writer"]
