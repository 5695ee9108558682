"""One writer per store: an exclusive lock file, and temporary names that say which run wrote them.

``STORE/.vtdata.lock`` is created with ``O_CREAT | O_EXCL`` (atomic: of two runs, one creates it and
the other finds it) and holds JSON: the holder's pid, host, process start time and a random nonce
that tells one run of a process from another. A lock whose process is gone (same host: no such
pid, a zombie, or the pid reused by a process started at another time) is stale and taken over, with
a line saying so; a live holder, or one on another host (whose process cannot be checked from here),
is refused with :class:`StoreLocked` naming it. A takeover removes the stale file only under an
``flock`` of the store folder and only if it still holds the bytes judged stale, so two runs taking
over the same stale lock cannot remove each other's fresh one.

Temporary files carry the run that writes them (:meth:`RunId.temp_suffix`: host, pid, nonce), so
that the cleanup of a killed run's files (:func:`stale_temporary`) never removes the files of a run
that is still writing.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import secrets
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from vtdata.names import safe_name
from vtdata.store.files import fsync_dir

LOCK = ".vtdata.lock"
_UNREADABLE_GRACE_S = 10.0
"""A lock file that holds no readable holder (a run killed between creating and writing it) is taken
over once it is this old; a younger one may be being written by a live run."""
_TEMP = re.compile(r"\.tmp-(?P<host>[A-Za-z0-9_\-]+)-(?P<pid>\d+)-(?P<nonce>[0-9a-f]{8})$")


class StoreLocked(Exception):
    """Another run holds the store's lock."""


def this_host() -> str:
    return socket.gethostname()


def _process_start(pid: int) -> int | None:
    """The process's start time in clock ticks since boot (``/proc/PID/stat`` field 22); None if unknown."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return int(fields[19]) if fields[0] not in ("Z", "X") else None


def pid_alive(pid: int, started: int | None = None) -> bool:
    """Whether process ``pid`` of this host runs (a zombie does not; with ``started``, a process of that
    pid started at another time is another process)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, someone else's
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return True  # no /proc: kill(0) is all we know
    if state[0] in ("Z", "X"):
        return False
    return started is None or int(state[19]) == started


@dataclass(frozen=True)
class RunId:
    """One run of a writer: the lock file's content and the tag of its temporary files."""

    pid: int
    host: str
    started: int | None
    nonce: str
    since: float

    @classmethod
    def new(cls) -> RunId:
        pid = os.getpid()
        return cls(pid, this_host(), _process_start(pid), secrets.token_hex(4), round(time.time(), 3))

    def temp_suffix(self) -> str:
        """``tmp-HOST-PID-NONCE``: appended to a temporary file's name (``.NAME.tmp-...``)."""
        return f"tmp-{safe_name(self.host)}-{self.pid}-{self.nonce}"

    def describe(self) -> str:
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.since))
        return f"pid {self.pid} on {self.host}, since {when}"

    def to_bytes(self) -> bytes:
        return (json.dumps(asdict(self), sort_keys=True) + "\n").encode()

    @classmethod
    def from_bytes(cls, data: bytes) -> RunId | None:
        try:
            doc = json.loads(data)
            return cls(int(doc["pid"]), str(doc["host"]), None if doc.get("started") is None else int(doc["started"]),
                       str(doc["nonce"]), float(doc["since"]))
        except (ValueError, TypeError, KeyError):
            return None

    def alive(self) -> bool | None:
        """Whether the run's process runs; None when it is on another host (cannot be checked)."""
        if self.host != this_host():
            return None
        return pid_alive(self.pid, self.started)


def refuse_a_live_holder(holder: RunId, root, lock) -> None:
    """Raise :class:`StoreLocked` naming ``holder`` unless its process is known to be gone (a process on
    another host cannot be checked: the message says to remove ``lock`` once that run is gone)."""
    alive = holder.alive()
    if alive is None:
        raise StoreLocked(f"{root}: another run is writing this store ({holder.describe()}); if that run is no longer "
                          f"running, remove {lock}")
    if alive:
        raise StoreLocked(f"{root}: another run is writing this store ({holder.describe()}); wait for it to finish")


def _stderr_line(text: str) -> None:
    print(text, file=sys.stderr)


class StoreLock:
    """The exclusive lock on the store at ``root`` (created if missing), held from :meth:`acquire` to
    :meth:`release`; a context manager."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.path = self.root / LOCK
        self.run = RunId.new()
        self._bytes = self.run.to_bytes()
        self.held = False

    def acquire(self, notice: Callable[[str], None] = _stderr_line) -> StoreLock:
        """Take the lock or raise :class:`StoreLocked` (one line naming the holder). ``notice`` gets the
        line that says a stale lock was taken over."""
        self.root.mkdir(parents=True, exist_ok=True)
        for _ in range(10):
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                self._take_over_if_stale(notice)
                continue
            try:
                os.write(fd, self._bytes)
                os.fsync(fd)
            finally:
                os.close(fd)
            fsync_dir(self.root)
            self.held = True
            return self
        raise StoreLocked(f"{self.root}: could not take the store's lock {self.path}: it keeps changing hands")

    def _take_over_if_stale(self, notice: Callable[[str], None]) -> None:
        try:
            data, age = self.path.read_bytes(), time.time() - self.path.stat().st_mtime
        except FileNotFoundError:
            return  # released meanwhile: try again
        holder = RunId.from_bytes(data)
        if holder is None:
            if age < _UNREADABLE_GRACE_S:
                raise StoreLocked(f"{self.root}: another run is taking the store's lock ({self.path} is being "
                                  "written); try again in a moment")
            why = f"{self.path} names no holder (a run was killed while taking it)"
        else:
            refuse_a_live_holder(holder, self.root, self.path)
            why = f"the lock of {holder.describe()}, which is no longer running"
        if self._remove_if_unchanged(data):
            notice(f"{self.root}: took over {why}")

    def _remove_if_unchanged(self, data: bytes) -> bool:
        """Remove the lock file if it still holds ``data``; serialised by an flock of the store folder."""
        dfd = os.open(self.root, os.O_RDONLY)
        try:
            fcntl.flock(dfd, fcntl.LOCK_EX)
            try:
                now = self.path.read_bytes()
                fresh = time.time() - self.path.stat().st_mtime < _UNREADABLE_GRACE_S
            except FileNotFoundError:
                return False
            if now != data or (RunId.from_bytes(now) is None and fresh):
                return False  # someone else's by now
            self.path.unlink()
            return True
        finally:
            os.close(dfd)  # releases the flock

    def relocate(self, root: str | Path) -> None:
        """The store folder (with the lock file in it) was moved to ``root``."""
        self.root = Path(root)
        self.path = self.root / LOCK

    def release(self) -> None:
        """Remove the lock file if it is still this run's (idempotent)."""
        if not self.held:
            return
        self.held = False
        try:
            if self.path.read_bytes() == self._bytes:
                self.path.unlink()
        except FileNotFoundError:
            pass

    def __enter__(self) -> StoreLock:
        return self.acquire() if not self.held else self

    def __exit__(self, *exc) -> None:
        self.release()


def temp_owner(name: str) -> tuple[str, int, str] | None:
    """``(host, pid, nonce)`` of the run whose temporary file ``name`` is; None for a name without a run."""
    m = _TEMP.search(name)
    return (m["host"], int(m["pid"]), m["nonce"]) if m else None


def stale_temporary(name: str, holder: RunId) -> bool:
    """Whether the temporary file ``name`` may be removed by ``holder``, the run that holds the lock.

    Removed: a name without a run (an earlier vtdex's), the holder's own, an earlier run of the holder's
    process, a run of this host whose process is gone, and a run of another host (its process cannot be
    checked from here, and no run that takes the lock writes while another holds it). Kept: the files of
    a live process of this host (a writer that does not take the lock)."""
    owner = temp_owner(name)
    if owner is None:
        return True
    host, pid, _ = owner
    if host != safe_name(this_host()) or pid == holder.pid:
        return True
    return not pid_alive(pid)
