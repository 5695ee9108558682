"""The commands' last word on the operating system: a file or folder that cannot be read or written (no
permission, a vanished path, an I/O error) ends a command in one line naming the path, exit status 2,
never a traceback. Each command handles the errors it can explain better; this is only the edge."""

from __future__ import annotations

import sys
from collections.abc import Callable


def os_error_line(exc: OSError) -> str:
    """``PATH: cannot be read or written (REASON)``, or the error's own text when it names no path
    (pyarrow's errors put the path in their message)."""
    if exc.filename is not None:
        where = f"{exc.filename}" + (f" -> {exc.filename2}" if exc.filename2 is not None else "")
        return f"{where}: cannot be read or written ({exc.strerror or type(exc).__name__})"
    return " ".join(str(exc).split()) or type(exc).__name__


def run_edge(prog: str, command: str | None, body: Callable[[], int]) -> int:
    """``body()``, with an OSError that escaped it as one line on stderr (``PROG COMMAND: ...``) and exit 2."""
    try:
        return int(body() or 0)
    except OSError as exc:
        print(f"{prog}{' ' + command if command else ''}: {os_error_line(exc)}", file=sys.stderr)
        return 2
