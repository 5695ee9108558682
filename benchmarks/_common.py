"""Helpers that several benchmarks share (nothing the tests need: that is in ``_hostile.py`` and
``_s3server.py``)."""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

BIN = Path(sys.executable).parent
"""This interpreter's bin folder: the ``vtdata`` / ``vtmae`` / ``vtpolicy`` commands the benchmarks run."""


def spread(xs: list[float]) -> str:
    """The median of the rounds and their range."""
    return f"median {statistics.median(xs):.3f} (min {min(xs):.3f}, max {max(xs):.3f})"
