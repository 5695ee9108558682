"""The reliability harness (``benchmarks/reliability.py``): commands run as a user runs them, with a timeout
and their peak RSS; the outcomes a case can have and how a case's runs are sorted into one (:func:`decide`);
the registry the case modules add their cases to (:func:`case`), and the work folder they build inputs in.
"""

from __future__ import annotations

import os
import resource
import shutil
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from benchmarks._common import BIN

CLASSES = {
    1: "wrong-shape session metadata",
    2: "two ingests into one store",
    3: "camera stamps",
    4: "hostile sizes",
    5: "MCAP damage",
    6: "sources",
    7: "append at another --image-size",
    8: "validate --deep on tampered stores",
    9: "tampered vtmae checkpoints",
    10: "names from data that become paths",
    11: "tampered policy runs",
    12: "unreadable paths and bad URLs",
    13: "streams lost inside a recording",
    14: "run folders after a kill",
}
OUTCOMES = ("clean", "silent loss", "traceback", "hang", "blow-up", "write outside", "unpickled", "other", "not measured")
BLOW_UP_RSS_MB = 2048
"""A command whose peak RSS passes this (the intact ones need well under 1 GB) counts as a blow-up."""
TIMEOUT = 120.0
WORK = Path("/nonexistent")


def configure(timeout: float, folder: Path) -> None:
    """The command line's ``--timeout`` and work folder (before any case runs)."""
    global TIMEOUT, WORK
    TIMEOUT, WORK = timeout, folder


# -- running commands ------------------------------------------------------------------------------------
@dataclass
class Res:
    argv: list[str]
    rc: int | None  # None: killed at the timeout
    out: str
    err: str
    seconds: float
    rss_mb: float = 0.0  # the command's peak resident memory

    @property
    def timed_out(self) -> bool:
        return self.rc is None

    @property
    def name(self) -> str:
        return " ".join(Path(a).name if i == 0 else a for i, a in enumerate(self.argv[:2]))

    def lines(self) -> list[str]:
        return [line for line in self.err.splitlines() if line.strip()]

    def errors(self) -> list[str]:
        return [line for line in self.lines() if line.startswith("error:")]

    def warnings(self) -> list[str]:
        return [line for line in self.lines() if line.startswith("warning:")]


def _text(data) -> str:
    if data is None:
        return ""
    return data.decode(errors="replace") if isinstance(data, bytes) else data


def run(argv, timeout: float | None = None, **kw) -> Res:
    """``argv`` to its end (or the timeout), with its output and its own peak RSS (``os.wait4``'s rusage)."""
    import threading

    argv = [str(a) for a in argv]
    t = time.perf_counter()
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, **kw)
    chunks: dict[str, bytes] = {}
    readers = [threading.Thread(target=lambda k=k, f=f: chunks.__setitem__(k, f.read()), daemon=True)
               for k, f in (("out", p.stdout), ("err", p.stderr))]
    for r in readers:
        r.start()
    deadline, rc, rss = time.time() + (timeout or TIMEOUT), None, 0.0
    while True:
        pid, status, usage = os.wait4(p.pid, os.WNOHANG)
        if pid:
            rc, rss = os.waitstatus_to_exitcode(status), usage.ru_maxrss / 1024
            p.returncode = rc  # reaped here: Popen must not wait for it again
            break
        if time.time() > deadline:
            p.kill()
            _, _, usage = os.wait4(p.pid, 0)
            p.returncode, rss = -9, usage.ru_maxrss / 1024
            break
        time.sleep(0.01)
    for r in readers:
        r.join(10)
    return Res(argv, rc, _text(chunks.get("out")), _text(chunks.get("err")), time.perf_counter() - t, rss)


def vtdata(*args, **kw) -> Res:
    return run([BIN / "vtdata", *args], **kw)


MAE_AS_BYTES = 6 << 30
"""vtmae commands run under RLIMIT_AS (6 GiB; the intact ones need ~2): a checkpoint that makes a model of
runaway size ends in MemoryError instead of taking this machine's memory (without the cap: a hang)."""


def _cap_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MAE_AS_BYTES, MAE_AS_BYTES))


def vtmae(*args, **kw) -> Res:
    return run([BIN / "vtmae", *args], preexec_fn=_cap_memory, **kw)


def ingest(sources, store: Path, *extra, size: int = 32, **kw) -> Res:
    return vtdata("ingest", *sources, "--out", store, "--no-progress", "--image-size", str(size), *extra, **kw)


def ingest_argv(sources, store: Path, *extra, size: int = 32) -> list:
    """The argv of :func:`ingest`, for a command started in the background (:class:`Started`)."""
    return [BIN / "vtdata", "ingest", *sources, "--out", store, "--no-progress", "--image-size", str(size), *extra]


class Started:
    """A command started in the background (for the cases that need two at once)."""

    def __init__(self, argv):
        self.argv = [str(a) for a in argv]
        self.t = time.perf_counter()
        self.proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     errors="replace", stdin=subprocess.DEVNULL)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def running(self) -> bool:
        return self.proc.poll() is None

    def finish(self, timeout: float | None = None) -> Res:
        try:
            out, err = self.proc.communicate(timeout=timeout or TIMEOUT)
            return Res(self.argv, self.proc.returncode, out, err, time.perf_counter() - self.t)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
            return Res(self.argv, None, out, err, time.perf_counter() - self.t)


def wait_for(cond: Callable[[], bool], timeout: float, while_alive: Started | None = None) -> bool:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return True
        if while_alive is not None and not while_alive.running():
            return cond()
        time.sleep(0.02)
    return False


# -- judging -----------------------------------------------------------------------------------------------
class NotMeasured(Exception):
    """The case could not be set up as intended (no verdict on vtdex)."""


@dataclass
class Verdict:
    silent: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    outside: list[str] = field(default_factory=list)  # files written outside the folders a command may write
    unpickled: list[str] = field(default_factory=list)  # a pickle payload ran (its marker file exists)


@dataclass
class Result:
    runs: list[Res]
    verdict: Verdict
    expect_rc: int | None
    first: str | None = None  # the stderr line to show (default: the main run's first)


@dataclass
class Case:
    cls: int
    name: str
    outcome: str
    rc: int | None
    first: str
    detail: str
    stderr: str
    seconds: float


def decide(result: Result) -> tuple[str, str]:
    runs, v = result.runs, result.verdict
    if v.unpickled:
        return "unpickled", "; ".join([*v.unpickled, *v.notes])
    if v.outside:
        return "write outside", "; ".join([*v.outside, *v.notes])
    for r in runs:
        if r.timed_out:
            return "hang", "; ".join([f"{r.name} was still running after {r.seconds:.0f} s", *v.notes])
    for r in runs:
        if "MemoryError" in r.err or (r.rc is not None and r.rc < 0) or r.rss_mb > BLOW_UP_RSS_MB:
            return "blow-up", f"{r.name}: exit status {r.rc}, peak RSS {r.rss_mb:.0f} MB"
    for r in runs:
        if "Traceback (most recent call last)" in r.err:
            last = [line for line in r.lines() if line.strip()][-1]
            return "traceback", f"{r.name}: a traceback ({last.strip()})"
        if r.rc not in (0, 1, 2):
            return "traceback", f"{r.name}: exit status {r.rc}"
    if v.silent:
        return "silent loss", "; ".join([*v.silent, *v.notes])
    main = runs[0]
    if result.expect_rc is not None and main.rc != result.expect_rc:
        return "other", "; ".join([f"exit status {main.rc}, expected {result.expect_rc}", *v.problems, *v.notes])
    if v.problems:
        return "other", "; ".join([*v.problems, *v.notes])
    return "clean", "; ".join(v.notes)


# -- the work folder and the cases -------------------------------------------------------------------------
_CACHE: dict[str, object] = {}


def cached(fn):
    """``fn()`` built once a run (inputs that several cases share)."""
    def inner():
        if fn.__name__ not in _CACHE:
            _CACHE[fn.__name__] = fn()
        return _CACHE[fn.__name__]
    return inner


def work(*parts: str) -> Path:
    """A path in this run's work folder."""
    return WORK.joinpath(*parts)


def fresh(name: str) -> Path:
    d = WORK / "cases" / name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    return d


REGISTRY: list[tuple[int, str, Callable[[Path], Result]]] = []


def case(cls: int, name: str):
    def register(fn):
        REGISTRY.append((cls, name, fn))
        return fn
    return register
