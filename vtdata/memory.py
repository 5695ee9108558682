"""Hand freed heap memory back to the operating system.

glibc keeps freed blocks in its arenas for reuse. After pass 1 of a long session (tens of MB of
per-message arrays, blocks concatenated, sorted copies) most of that is free but still resident:
70 MB of a 30-minute session's peak RSS. ``malloc_trim`` returns it (a few ms).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.cache
def _malloc_trim():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc.malloc_trim
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to do
        return None


def release_freed_memory() -> bool:
    """Return free heap pages of every arena to the OS; False where the C library cannot."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
