"""Worker processes that end with the process they work for."""

from __future__ import annotations

import os
import select
import threading
import time


def exit_with(pid: int) -> None:
    """End this process when process ``pid`` is gone (killed, crashed, exited without shutting us down).

    Workers started from a fork server are its children, not the main process's: a parent check (torch's
    watchdog) watches the fork server, which outlives the main process because every worker holds its
    liveness pipe; and a pool worker waiting on its task queue holds that queue's write end itself, so
    it never sees end-of-file. Without this a SIGKILLed run left its workers (and their memory) behind.
    """
    try:
        fd = os.pidfd_open(pid)
    except (AttributeError, OSError):
        fd = None
    if fd is not None:
        select.select([fd], [], [])  # readable once the process has exited
    else:
        while True:
            time.sleep(1.0)
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                break
            except PermissionError:
                continue
    os._exit(0)


def watch(pid: int) -> None:
    """:func:`exit_with` ``pid``, from a daemon thread."""
    threading.Thread(target=exit_with, args=(pid,), name="vtdata-watch-main", daemon=True).start()
