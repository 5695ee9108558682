"""Untrusted tactile pickles (the VTDexManip release's ``tactile/<id>.pkl``) read without running them.

:class:`RestrictedUnpickler` refuses every global (so no class, function or ``__reduce__`` payload can
run or even be looked up); only the builtin containers and scalars that the pickle opcodes build by
themselves can appear, and :func:`grids_from` then refuses anything that is not a list of grids of the
layout's shape. The importer bounds sizes before anything is parsed.
"""

from __future__ import annotations

import io
import pickle

import numpy as np

MAX_GRIDS = 1_000_000  # frames per session
_NUMBER = (int, float)  # exact types: bool (a subclass of int) is not a tactile value


class PickleRefused(pickle.UnpicklingError):
    """The pickle asked for something a plain list of numbers never needs (a global, a persistent id)."""


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickle builtin data only: every global is refused, so nothing can be imported or called.

    Without globals the opcodes can only build None, bools, ints, floats, strings, bytes, lists, tuples,
    dicts and sets; :func:`grids_from` accepts only the lists/tuples of numbers among them.
    """

    def find_class(self, module: str, name: str):
        raise PickleRefused(f"the pickle needs the global {module}.{name}; only plain lists of numbers are accepted "
                            "(a numpy array must be saved as array.tolist())")

    def persistent_load(self, pid):
        raise PickleRefused("the pickle uses a persistent id; only plain lists of numbers are accepted")


def restricted_loads(data: bytes, source: str) -> object:
    """Decode untrusted pickle bytes with :class:`RestrictedUnpickler`; errors name ``source``."""
    try:
        return RestrictedUnpickler(io.BytesIO(data)).load()
    except PickleRefused as exc:
        raise ValueError(f"{source}: refused: {exc}") from None
    except Exception as exc:  # any failure of a hostile or broken stream is a refusal
        raise ValueError(f"{source}: not a readable pickle ({type(exc).__name__}: {exc})") from None


def _describe(obj: object) -> str:
    if isinstance(obj, list | tuple | dict | set | frozenset | str | bytes | bytearray):
        return f"{type(obj).__name__} of length {len(obj)}"
    return f"{type(obj).__name__} {obj!r}"[:80]


def grids_from(obj: object, source: str, shape: tuple[int, int]) -> np.ndarray:
    """``(n, rows, cols)`` float32 from a decoded list of grids, or ValueError naming ``source`` and what was found."""
    rows, cols = shape
    if not isinstance(obj, list | tuple):
        raise ValueError(f"{source}: expected a list of {rows}x{cols} grids (one per frame), found {_describe(obj)}")
    if len(obj) > MAX_GRIDS:
        raise ValueError(f"{source}: {len(obj)} grids, more than the limit of {MAX_GRIDS} frames per session")
    out = np.empty((len(obj), rows, cols), np.float64)
    for i, grid in enumerate(obj):
        if not isinstance(grid, list | tuple) or len(grid) != rows:
            raise ValueError(f"{source}: grid {i}: expected {rows} rows of {cols} numbers, found {_describe(grid)}")
        for r, row in enumerate(grid):
            if not isinstance(row, list | tuple) or len(row) != cols:
                raise ValueError(f"{source}: grid {i} row {r}: expected {cols} numbers, found {_describe(row)}")
            for c, v in enumerate(row):
                if type(v) not in _NUMBER:
                    raise ValueError(f"{source}: grid {i} cell [{r}][{c}]: expected a number, found {_describe(v)}")
            try:
                out[i, r] = row
            except OverflowError:
                raise ValueError(f"{source}: grid {i} row {r}: a value is too large for float32") from None
    out32 = out.astype(np.float32)
    bad = np.argwhere(~np.isfinite(out32))
    if len(bad):
        i, r, c = (int(v) for v in bad[0])
        raise ValueError(f"{source}: grid {i} cell [{r}][{c}]: {float(out[i, r, c])!r} is not a finite float32 "
                         f"({len(bad)} such cells)")
    return out32
