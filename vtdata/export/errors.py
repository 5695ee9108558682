"""The one error of the exports and imports, and how their commands report."""

from __future__ import annotations

import sys
from collections.abc import Callable


class ExportError(ValueError):
    """An export or import refused; the message is one line naming the store, folder, file or field."""


def report(prog: str, work: Callable[[], list[str]]) -> int:
    """Run ``work``; print its report's lines (exit 0), or its :class:`ExportError` as one line (exit 1)."""
    try:
        lines = work()
    except ExportError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    for line in lines:
        print(line)
    return 0
