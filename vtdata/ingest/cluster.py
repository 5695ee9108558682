"""``vtdata ingest --ray``: one Ray task per recording; only the driver writes the store.

Each task ingests its recording into a one-session store in a temporary folder of its node (the same
code as a one-machine ingest, with one image process) and returns that store's files as bytes and its
report line. The driver copies each session into the store (:mod:`vtdata.store.copy`) in the order of
the sources, with the split a one-machine ingest gives it, packing shards exactly as one machine would:
the store is byte-identical to a one-machine ingest of the same sources (tests/test_cluster.py). The
one exception: a recording that fails after its first pass (none of its frames decodes) still counts
as a planned session for a small store's val promotion on one machine, not here.

A task whose worker or node dies is retried by Ray (``max_retries``); one that still fails is a failed
recording in the report, like a recording that cannot be read. Stored sessions stay stored and
published; a rerun skips them (each task checks the session id against the store's first).

Sources are read by the node that runs the task: local paths on a one-node cluster, otherwise a file
system every node mounts at the same path. At most ``2 x`` the cluster's CPUs results wait for the
driver at a time, so the driver's memory stays bounded however many recordings there are.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections import deque
from dataclasses import replace
from pathlib import Path

from vtdata.ingest.options import IngestOptions, open_writer
from vtdata.ingest.run import IngestReport, SessionOutcome, checked_sources, ingest
from vtdata.ingest.session import session_id_for
from vtdata.readers import open_source
from vtdata.store.copy import session_parts
from vtdata.store.lock import StoreLock
from vtdata.store.remote import FAULT_ENV, RemoteLock, is_url
from vtdata.store.rows import RowError
from vtdata.store.split import split_for
from vtdata.store.writer import Writer

MAX_RETRIES = 2


def ingest_one(path: str, opts: IngestOptions, known: frozenset[str]) -> dict:
    """A Ray task: ``{"outcome": SessionOutcome, "files": {name: bytes}}`` of recording ``path``
    ingested into a one-session store (no files when it is already in ``known`` or failed)."""
    fault = os.environ.get(FAULT_ENV, "")
    if fault.startswith("task-dies-once:") and not os.path.exists(marker := fault.split(":", 1)[1]):
        Path(marker).touch()  # tests: this worker dies as a lost node's would; Ray runs the task again
        os._exit(1)
    try:
        sid = session_id_for(open_source(Path(path)).sha256())
        if sid in known:
            return {"outcome": SessionOutcome(path, "present", sid), "files": {}}
    except Exception:  # noqa: BLE001 (the ingest below reports what is wrong with the recording)
        pass
    with tempfile.TemporaryDirectory(prefix="vtdata-ray-") as tmp:
        store = Path(tmp) / "store"
        report = ingest([Path(path)], store, opts, workers=1, progress=False)
        outcome = report.outcomes[0] if report.outcomes else SessionOutcome(path, "failed", message=f"{path}: not read")
        files = {}
        if outcome.status == "ingested":
            files = {str(p.relative_to(store)): p.read_bytes() for p in store.rglob("*")
                     if p.is_file() and not p.name.startswith(".")}
    return {"outcome": outcome, "files": files}


def ingest_ray(paths, store: str | Path, opts: IngestOptions, address: str | None = None,
               progress: bool | None = None, num_cpus: int | None = None) -> IngestReport:
    """:func:`vtdata.ingest.run.ingest` with the recordings read on a Ray cluster: ``address`` of a
    running one (``auto``: the one this machine belongs to), or None to start a local one (with
    ``num_cpus``). Errors before any work are those of ``ingest``."""
    import ray
    from tqdm import tqdm

    t0 = time.perf_counter()
    report = IngestReport()
    sources = [str(p) for p in checked_sources(paths, opts, report)]
    lock = (RemoteLock(store) if is_url(store) else StoreLock(store)).acquire()
    started = False
    try:
        writer = open_writer(store, opts, lock)
        try:
            if not ray.is_initialized():
                ray.init(address=address, num_cpus=None if address else num_cpus, include_dashboard=False,
                         log_to_driver=False, configure_logging=False)
                started = True
            task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(ingest_one)
            known = frozenset(writer.manifest["sessions"])
            window = max(2, 2 * int(ray.cluster_resources().get("CPU", 1)))
            # the splits in the store and of this run's sessions so far, as a one-machine ingest counts them
            splits = [s["split"] for s in writer.manifest["shards"] for _ in s.get("sessions") or [None]]
            pending: deque = deque()
            bar = tqdm(total=len(sources), desc="ingest (ray)", unit="session", disable=None if progress is None else not progress)
            for k in range(len(sources)):
                while len(pending) < window and k + len(pending) < len(sources):
                    pending.append(task.remote(sources[k + len(pending)], opts, known))
                outcome = _store_result(sources[k], pending.popleft(), writer, opts, splits, last=k == len(sources) - 1)
                report.outcomes.append(outcome)
                bar.update()
            bar.close()
        finally:
            writer.close()  # complete sessions are published, also on Ctrl-C
    finally:
        lock.release()
        if started:
            ray.shutdown()
    report.seconds = time.perf_counter() - t0
    return report


def _store_result(path: str, ref, writer: Writer, opts: IngestOptions, splits: list[str], last: bool) -> SessionOutcome:
    import ray

    try:
        result = ray.get(ref)
    except ray.exceptions.RayError as exc:  # the task failed MAX_RETRIES + 1 times (its worker or node died...)
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return SessionOutcome(path, "failed", message=f"{path}: its Ray task failed {MAX_RETRIES + 1} times "
                              f"({type(exc).__name__}: {first[:200]}); run again to retry it")
    outcome: SessionOutcome = result["outcome"]
    if outcome.status != "ingested":
        return outcome
    sid = outcome.session_id
    if writer.has_session(sid):  # the same recording twice in one run
        return SessionOutcome(path, "present", sid)
    with tempfile.TemporaryDirectory(prefix="vtdata-ray-") as tmp:
        for name, data in result["files"].items():
            (Path(tmp) / name).parent.mkdir(parents=True, exist_ok=True)
            (Path(tmp) / name).write_bytes(data)
        record, frames, streams = session_parts(tmp, sid)
        record.split = split_for(sid, opts.split_seed, opts.val_fraction, splits, last=last, fixed=opts.split)
        splits.append(record.split)
        try:
            n = writer.add_session(record, frames, streams if streams.num_rows else None)
        except RowError as exc:
            return replace(outcome, status="failed", frames=0, message=f"{path}: {exc}")
    return replace(outcome, frames=n)
