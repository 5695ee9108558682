"""vtdata: visual-tactile recordings in, sharded stores out, one dataset API to read them."""

from vtdata.dataset import Dataset, open
from vtdata.store import Frame, Writer

__all__ = ["Dataset", "Frame", "Writer", "open"]
