"""Stores: Parquet tables + WebDataset shards + an atomically replaced manifest (see design.md)."""

from vtdata.store.writer import Frame, Writer

__all__ = ["Frame", "Writer"]
