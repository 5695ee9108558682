"""Plain-text tables for the command lines (``vtdata synth``, ``ingest``, ``import-vtdexmanip``, ``probe``,
``info``): one header line from the rows' keys, columns two spaces apart, no trailing blanks."""

from __future__ import annotations

from collections.abc import Collection, Sequence
from typing import Literal


def write_table(rows: list[dict], out, *, columns: Sequence[str] | None = None,
                right: Collection[str] | Literal["numbers"] = (), indent: str = "") -> None:
    """Write ``rows`` (dicts with the same keys, in column order) to ``out``.

    ``columns``: the keys to show, in order (default: the first row's); without rows, only their header
    is written (nothing when no ``columns`` are given). Columns are left-aligned except those named in
    ``right``, or, with ``right="numbers"``, those whose every cell is a number (or ``-``). Each line
    starts with ``indent``."""
    if not rows and columns is None:
        return
    cols = list(columns if columns is not None else rows[0])
    cells = [[str(r[c]) for c in cols] for r in rows]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(cols)]
    if right == "numbers":
        flush = [all(_is_number(row[i]) for row in cells) for i in range(len(cols))]
    else:
        flush = [c in right for c in cols]

    def line(values: list[str]) -> str:
        return indent + "  ".join(v.rjust(w) if r else v.ljust(w) for v, w, r in zip(values, widths, flush)).rstrip()

    out.write(line(cols) + "\n")
    for row in cells:
        out.write(line(row) + "\n")


def _is_number(text: str) -> bool:
    if text == "-":
        return True
    try:
        float(text)
    except ValueError:
        return False
    return True
