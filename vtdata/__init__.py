"""vtdata: visual-tactile recordings in, sharded stores out, one dataset API to read them."""

from vtdata.store import Frame, Writer

__all__ = ["Dataset", "Frame", "Writer", "open"]


def __getattr__(name: str):
    """``open`` and ``Dataset`` load pandas and the readers' stack on first use: ``vtdata ingest`` and its
    workers never need them (0.3 s and ~60 MB per process)."""
    if name in ("open", "Dataset"):
        from vtdata import dataset

        return getattr(dataset, name)
    raise AttributeError(f"module 'vtdata' has no attribute {name!r}")
