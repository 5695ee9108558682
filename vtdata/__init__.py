"""vtdata: visual-tactile recordings in, sharded stores out, one dataset API to read them."""

__all__ = ["Dataset", "Frame", "Writer", "open"]

_LAZY = {"open": "vtdata.dataset", "Dataset": "vtdata.dataset", "Frame": "vtdata.store", "Writer": "vtdata.store"}


def __getattr__(name: str):
    """Everything loads on first use: ``open`` and ``Dataset`` bring pandas and the readers' stack, the
    store brings pyarrow and jsonschema; ingest's image workers need none of them (0.2 s per process)."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'vtdata' has no attribute {name!r}")
