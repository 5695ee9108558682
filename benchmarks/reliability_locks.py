"""Reliability class 2: two ingests into one store. A second ingest, a ``--force`` and the same sources while
a slow first one holds the store's lock (each refused in one line naming the running pid, the store
untouched); a kill -9'd ingest's stale lock taken over by the next run; lock files left by a run that exited,
written empty, or by a run on another host; two ingests started at the same moment into a new store.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path

from benchmarks._common import BIN
from benchmarks.reliability_checks import (
    check_ingest,
    check_refused,
    digest,
    manifest_sessions,
    stored,
    validated,
)
from benchmarks.reliability_harness import (
    NotMeasured,
    Res,
    Result,
    Started,
    Verdict,
    cached,
    case,
    fresh,
    ingest,
    ingest_argv,
    run,
    vtdata,
    wait_for,
    work,
)
from benchmarks.reliability_inputs import busy_recording, good
from vtdata.store.lock import LOCK, RunId, this_host

# 2. two ingests into one store --------------------------------------------------------------------------------
BUSY = (12, 300, 224)  # recordings, frames each (640x480), stored image size: an ingest of ~10 s here


@cached
def busy_sources() -> Path:
    """Recordings of 640x480 frames, enough for an ingest of several seconds at 224 px."""
    folder = work("busy")
    for k in range(BUSY[0]):
        busy_recording(folder / f"busy{k:02d}", k, BUSY[1])
    return folder


def _busy_expected() -> dict[Path, int]:
    return {p: BUSY[1] for p in sorted(busy_sources().glob("*.mcap"))}


@cached
def concurrent_runs() -> dict:
    """One slow ingest, and once it holds the lock, at once: another ingest, a --force and the same sources."""
    d = fresh("concurrent")
    store = d / "store"
    other = list(good(0))[0]
    first = Started(ingest_argv([busy_sources()], store, size=BUSY[2]))
    if not wait_for(lambda: (store / LOCK).exists(), 90, first):
        first.finish()
        return {"error": "the first ingest never took the lock"}
    before = digest(store)
    started = {name: Started(ingest_argv(srcs, store, *extra, size=BUSY[2]))
               for name, srcs, extra in (("other", [other], []), ("force", [other], ["--force"]),
                                         ("same", [busy_sources()], []))}
    seconds = {}
    for name, proc in started.items():
        r = proc.finish()
        seconds[name] = (r, before, first.running())
    done = first.finish()
    return {"store": store, "first": done, "pid": first.pid, "seconds": seconds, "other": other}


def _concurrent_case(d: Path, which: str) -> Result:
    got = concurrent_runs()
    if "error" in got:
        raise NotMeasured(got["error"])
    r, before, still = got["seconds"][which]
    if not still:
        raise NotMeasured(f"the first ingest had finished before the second ({which}) ended")
    first, store = got["first"], got["store"]
    v = Verdict()
    runs = [r, first]
    # the second: refused in one line naming the first run; its bytes in the store unchanged
    got_lines = r.lines()
    if len(got_lines) != 1:
        v.problems.append(f"{len(got_lines)} stderr lines, expected 1")
    elif f"pid {got['pid']}" not in got_lines[0] or "another run" not in got_lines[0]:
        v.problems.append("the line does not name the running ingest's pid")
    if r.out.strip():
        v.problems.append("the refused run printed a report")
    if which == "force" and list(store.parent.glob(f"{store.name}.bak-*")):
        v.silent.append("--force moved the store aside while another run was writing it")
    # the first: finished, everything stored, the store valid, the other recording not in it
    fv = Verdict()
    check_ingest(first, store, runs, fv, good=_busy_expected())
    if first.rc != 0:
        fv.problems.append(f"the first ingest exited {first.rc}")
    if got["other"].name in stored(store):
        fv.problems.append("the refused run's recording is in the store")
    v.silent += fv.silent
    v.problems += fv.problems
    v.notes.append(f"first ingest {first.seconds:.1f} s, still running when the second ended")
    return Result(runs, v, 2)


case(2, "second ingest (other recording) while the first runs")(lambda d: _concurrent_case(d, "other"))
case(2, "--force while another ingest runs")(lambda d: _concurrent_case(d, "force"))
case(2, "second ingest (same sources) while the first runs")(lambda d: _concurrent_case(d, "same"))


@case(2, "stale lock of a kill -9'd ingest")
def _killed_lock(d: Path) -> Result:
    store = d / "store"
    small = ["--shard-mb", "0.01"]  # a shard (and a publishing) per session
    first = Started(ingest_argv([busy_sources()], store, *small, size=BUSY[2]))
    if not wait_for(lambda: manifest_sessions(store) >= 1, 120, first) or not first.running():
        first.finish()
        raise NotMeasured("the first ingest finished before it could be killed")
    os.kill(first.pid, signal.SIGKILL)
    killed = first.finish()
    v = Verdict()
    runs: list[Res] = []
    after_kill = vtdata("validate", store)
    if not (store / LOCK).exists():
        v.notes.append("no lock file left by the killed run")
    published = manifest_sessions(store)
    again = ingest([busy_sources()], store, *small, size=BUSY[2])
    runs = [again, after_kill]
    if after_kill.rc == 1:
        v.silent.append(f"the store left by kill -9 does not validate: {after_kill.lines()[1:2]}")
    check_ingest(again, store, runs, v, good=_busy_expected())
    took = [line for line in again.lines() if "took over" in line]
    if len(took) != 1 or f"pid {first.pid}" not in took[0]:
        v.problems.append(f"{len(took)} 'took over' lines naming the killed pid {first.pid}, expected 1")
    v.notes.append(f"killed (exit {killed.rc}) with {published} session(s) published; rerun: "
                   + next((line for line in again.out.splitlines() if "ingested," in line), "?")[:60])
    return Result(runs, v, 0, first=took[0] if took else None)


def _lock_case(d: Path, write_lock: Callable[[Path], None], expect_rc: int, must: tuple[str, ...]) -> Result:
    store = d / "store"
    g0 = good(0)
    first = ingest(list(g0), store)
    if first.rc != 0:
        raise NotMeasured(f"the first ingest failed: {first.err.strip()[:200]}")
    write_lock(store)
    g1 = good(1)
    before = digest(store)
    res = ingest(list(g1), store)
    v = Verdict()
    runs = [res]
    if expect_rc == 2:
        check_refused(res, store, before, v, must=must)
    else:
        check_ingest(res, store, runs, v, good={**g0, **g1})
        took = [line for line in res.lines() if "took over" in line]
        if len(took) != 1:
            v.problems.append(f"{len(took)} 'took over' lines, expected 1")
    return Result(runs, v, expect_rc)


def _exited_holder(store: Path) -> None:
    code = ("import os, sys; from vtdata.store.lock import StoreLock; StoreLock(sys.argv[1]).acquire(); os._exit(0)")
    run([sys.executable, "-c", code, store])


def _garbage_lock(age_s: float):
    def write(store: Path) -> None:
        (store / LOCK).write_bytes(b"")
        t = time.time() - age_s
        os.utime(store / LOCK, (t, t))
    return write


def _foreign_lock(store: Path) -> None:
    run_id = RunId(pid=12345, host=this_host() + "-elsewhere", started=None, nonce="0badc0de", since=time.time())
    (store / LOCK).write_bytes(run_id.to_bytes())


case(2, "lock left by a run that exited without releasing it")(
    lambda d: _lock_case(d, _exited_holder, 0, ()))
case(2, "empty lock file, 1 h old (killed while taking it)")(lambda d: _lock_case(d, _garbage_lock(3600), 0, ()))
case(2, "empty lock file, just written")(lambda d: _lock_case(d, _garbage_lock(0), 2, ("lock",)))
case(2, "lock of a run on another host")(lambda d: _lock_case(d, _foreign_lock, 2, ("another run", "remove")))


@case(2, "two ingests started at the same moment into a new store")
def _race(d: Path) -> Result:
    store = d / "store"
    g0, g1 = good(0), good(1)
    args = ["--out", store, "--no-progress", "--image-size", "32"]
    a = Started([BIN / "vtdata", "ingest", *g0, *args])
    b = Started([BIN / "vtdata", "ingest", *g1, *args])
    ra, rb = a.finish(), b.finish()
    v = Verdict()
    runs = [ra, rb]
    rows = stored(store)
    for r, g in ((ra, g0), (rb, g1)):
        (p, n), = g.items()
        if r.rc == 0:
            if p.name not in rows or rows[p.name]["n_frames"] < n:
                v.silent.append(f"a run that exited 0 did not store {p.name} whole")
        elif r.rc == 2:
            if len(r.lines()) != 1 or "another run" not in r.err:
                v.problems.append(f"the refused run's stderr: {r.lines()[:2]}")
        else:
            v.problems.append(f"a run exited {r.rc}")
    if ra.rc == rb.rc == 2:
        v.problems.append("both runs were refused")
    if (store / LOCK).exists():
        v.problems.append("the lock file was left behind")
    validated(store, runs, v)
    v.notes.append(f"exit statuses {ra.rc} and {rb.rc}")
    main = ra if ra.rc == 2 else rb
    return Result([main, *[r for r in runs if r is not main]], v, main.rc if main.rc in (0, 2) else 2)
