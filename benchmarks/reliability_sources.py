"""Reliability class 6: sources. A FIFO, a missing path, zero or random bytes, MCAP magic then garbage among
good recordings; dangling symlinks, FIFOs and symlink loops in a folder; nothing to ingest at all (an empty
folder, a FIFO, missing paths, a character device); the disk filling up (RLIMIT_FSIZE) and a rerun with
space; an image worker of ``--workers 2`` killed with SIGKILL while the pool starts and while it is busy.
"""

from __future__ import annotations

import os
import resource
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from benchmarks.reliability_checks import check_ingest, check_refused, digest, manifest_sessions
from benchmarks.reliability_harness import (
    NotMeasured,
    Result,
    Started,
    Verdict,
    case,
    decide,
    ingest,
    ingest_argv,
    wait_for,
)
from benchmarks.reliability_inputs import busy_recording, good, meta_recording
from vtdata.store.lock import LOCK


# 6. sources ----------------------------------------------------------------------------------------------------------
def _bad_among_good(d: Path, make: Callable[[Path], Path], expect: str) -> Result:
    bad = make(d / "bad.mcap")
    g0, g1 = good(0), good(1)
    store = d / "store"
    res = ingest([*g0, bad, *g1], store, timeout=60)
    runs, v = [res], Verdict()
    check_ingest(res, store, runs, v, good={**g0, **g1}, fail=("bad.mcap",))
    if expect and not any(expect in line for line in res.errors()):
        v.problems.append(f"the error line does not say {expect!r}")
    return Result(runs, v, 1)


def _fifo(p: Path) -> Path:
    os.mkfifo(p)
    return p


def _zero_bytes(p: Path) -> Path:
    p.write_bytes(b"")
    return p


def _random_bytes(p: Path) -> Path:
    p.write_bytes(np.random.default_rng(0).integers(0, 256, 50_000, np.uint8).tobytes())
    return p


def _mcap_magic_then_garbage(p: Path) -> Path:
    p.write_bytes(b"\x89MCAP0\r\n" + np.random.default_rng(1).integers(0, 256, 50_000, np.uint8).tobytes())
    return p


case(6, "FIFO named .mcap among good recordings")(lambda d: _bad_among_good(d, _fifo, "FIFO"))
case(6, "missing path among good recordings")(lambda d: _bad_among_good(d, lambda p: p, "does not exist"))
case(6, "zero-byte .mcap among good recordings")(lambda d: _bad_among_good(d, _zero_bytes, ""))
case(6, "random bytes named .mcap among good recordings")(lambda d: _bad_among_good(d, _random_bytes, ""))
case(6, "MCAP magic then garbage among good recordings")(lambda d: _bad_among_good(d, _mcap_magic_then_garbage, ""))


def _folder_case(d: Path, extra: dict[str, Callable[[Path], Path]], expect_rc: int, fail: tuple[str, ...]) -> Result:
    src = d / "src"
    src.mkdir()
    g = {**good(0), **good(1)}
    for p in g:
        (src / p.name).symlink_to(p)
    for name, make in extra.items():
        make(src / name)
    store = d / "store"
    res = ingest([src], store, timeout=60)
    runs, v = [res], Verdict()
    check_ingest(res, store, runs, v, good=g, fail=fail)
    return Result(runs, v, expect_rc)


def _dangling(p: Path) -> Path:
    p.symlink_to(p.parent / "gone.mcap")
    return p


def _loop(p: Path) -> Path:
    p.symlink_to(p.parent, target_is_directory=True)
    return p


case(6, "dangling symlink in a folder of good recordings")(
    lambda d: _folder_case(d, {"moved.mcap": _dangling}, 1, ("moved.mcap",)))
case(6, "dangling symlink and FIFO in a folder")(
    lambda d: _folder_case(d, {"moved.mcap": _dangling, "pipe.mcap": _fifo}, 1, ("moved.mcap", "pipe.mcap")))
case(6, "symlink loop in a folder of good recordings")(lambda d: _folder_case(d, {"loop": _loop}, 0, ()))


def _nothing_case(d: Path, paths: list[Path], must: tuple[str, ...]) -> Result:
    store = d / "store"
    res = ingest(paths, store, timeout=60)
    v = Verdict()
    check_refused(res, store, {}, v, must=must, lines=len(paths))
    if store.exists():
        v.problems.append("a store folder was created")
    if res.out.strip():
        v.problems.append("a report was printed")
    return Result([res], v, 2)


def _empty(d: Path) -> Path:
    (d / "empty").mkdir()
    return d / "empty"


case(6, "empty folder alone")(lambda d: _nothing_case(d, [_empty(d)], ("no recordings",)))
case(6, "FIFO alone")(lambda d: _nothing_case(d, [_fifo(d / "pipe.mcap")], ("FIFO",)))
case(6, "two missing paths")(lambda d: _nothing_case(d, [d / "a.mcap", d / "b"], ("does not exist",)))
case(6, "character device (/dev/null) alone")(lambda d: _nothing_case(d, [Path("/dev/null")], ("device",)))


@case(6, "empty folder among good recordings")
def _empty_among(d: Path) -> Result:
    empty = _empty(d)
    g = good(0)
    store = d / "store"
    res = ingest([empty, *g], store)
    runs, v = [res], Verdict()
    check_ingest(res, store, runs, v, good=g, warn=("empty",))
    if len(res.lines()) != 1:
        v.problems.append(f"{len(res.lines())} stderr lines, expected 1 warning")
    return Result(runs, v, 0)


@case(6, "disk full (RLIMIT_FSIZE 1 MiB)")
def _disk_full(d: Path) -> Result:
    src = d / "src"
    paths = {name: meta_recording(src / name, seed, n=n) for name, seed, n in (("a", 1, 40), ("b", 2, 40), ("c", 3, 400), ("d", 4, 40))}
    store = d / "store"
    limit = 1 << 20

    def limited():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    res = ingest([src], store, "--shard-mb", "0.1", preexec_fn=limited)
    runs, v = [res], Verdict()
    check_ingest(res, store, runs, v, good={paths["a"]: 40, paths["b"]: 40}, fail=("c.mcap",))
    if not any("writing the store failed" in line for line in res.errors()):
        v.problems.append("the error line does not say the store could not be written")
    if "failed" not in res.out:
        v.problems.append("no report table on stdout")
    again = ingest([src], store, "--shard-mb", "0.1")
    runs.append(again)
    v2 = Verdict()
    check_ingest(again, store, runs, v2, good={p: n for p, n in zip(paths.values(), (40, 40, 400, 40), strict=True)})
    if again.rc != 0:
        v2.problems.append(f"the rerun with space exited {again.rc}")
    v.silent += [f"rerun: {s}" for s in v2.silent]
    v.problems += [f"rerun: {s}" for s in v2.problems]
    return Result(runs, v, 1)


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(p.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _cpu_ticks(pid: int) -> int:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])  # utime + stime
    except (OSError, IndexError, ValueError):
        return 0


WORST = ("unpickled", "write outside", "hang", "blow-up", "traceback", "silent loss", "other", "clean")


def _worker_kill(d: Path, busy_ticks: int, tries: int = 1, timeout: float | None = None) -> Result:
    """``vtdata ingest --workers 2`` and a SIGKILL from outside of one image worker (a grandchild of the
    ingest: a child of its fork server): once it exists (``busy_ticks`` 0: the pool is starting), or once
    it has done ``busy_ticks`` clock ticks of work (the pool is up, batches in flight). The outcome
    depends on the moment, so the case runs ``tries`` times (each under ``timeout``) and keeps the worst."""
    src = d / "src"
    for k in range(8):
        busy_recording(src / f"w{k}", 20 + k, 200)
    clean = d / "clean"
    small = ["--shard-mb", "0.01"]  # a shard (and a publishing) per session
    base = ingest([src], clean, *small, size=224)
    if base.rc != 0:
        raise NotMeasured(f"the clean ingest failed: {base.err.strip()[:200]}")
    clean_digest = digest(clean)
    results: list[tuple[str, Result]] = []
    for attempt in range(tries):
        store = d / f"store{attempt}"
        proc = Started(ingest_argv([src], store, "--workers", "2", *small, size=224))
        workers: list[int] = []

        def ready(proc: Started = proc, workers: list[int] = workers) -> bool:
            workers[:] = [g for c in _children(proc.pid) for g in _children(c) if _cpu_ticks(g) >= busy_ticks]
            return bool(workers)

        if not wait_for(ready, 120, proc) or not proc.running():
            proc.finish()
            continue
        t_kill = time.perf_counter() - proc.t
        ticks = _cpu_ticks(workers[0])
        os.kill(workers[0], signal.SIGKILL)
        res = proc.finish(timeout)
        runs, v = [res, base], Verdict()
        if not res.timed_out:
            check_ingest(res, store, runs, v, good={p: 200 for p in sorted(src.glob("*.mcap"))})
            if not any("worker" in line for line in res.warnings()):
                v.problems.append("no 'warning:' line mentions the dead image worker")
            if digest(store) != clean_digest:
                v.problems.append("the store differs from a clean --workers 1 ingest's")
            else:
                v.notes.append("store byte-identical to a clean --workers 1 ingest")
        else:
            v.notes.append(f"{manifest_sessions(store)} of 8 sessions in the manifest, report "
                           f"{'printed' if 'ingested,' in res.out else 'not printed'}, lock file "
                           f"{'left' if (store / LOCK).exists() else 'removed'}")
        v.notes.append(f"killed worker pid {workers[0]} at {t_kill:.1f} s after {ticks} ticks of its CPU")
        results.append((decide(Result(runs, v, 0))[0], Result(runs, v, 0)))
    if not results:
        raise NotMeasured("the ingest finished before a worker could be killed")
    worst = min(results, key=lambda r: WORST.index(r[0]))[1]
    if tries > 1:
        worst.verdict.notes.insert(0, "tries: " + ", ".join(o for o, _ in results)
                                   + f" (the worst shown{f'; {timeout:g} s limit a try' if timeout else ''})")
    return worst


case(6, "SIGKILL of an image worker while the pool starts (--workers 2, 3 tries)")(
    lambda d: _worker_kill(d, 0, tries=3, timeout=60))
case(6, "SIGKILL of a busy image worker (--workers 2, 2 tries)")(lambda d: _worker_kill(d, 200, tries=2, timeout=60))
