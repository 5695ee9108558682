"""Reliability (issue 17): each class of adversarial input tried as a user would, and what came of it.

Every case builds its inputs with the real writers (``vtdata.recording.open_recording``,
``vtdata.synth.synth_session`` / ``vtdata synth``, ``vtdata ingest`` for stores, ``vtmae train`` for
checkpoints), damages them the way the issue describes, runs the real command line (``vtdata`` /
``vtmae`` from this interpreter's bin folder) in a subprocess with a timeout, and sorts the result:

- **hang**: a command was still running when its timeout (``--timeout``, default 120 s) expired;
- **unpickled**: a pickle payload planted in an input ran (it leaves a marker file; classes 11);
- **write outside**: a file appeared outside the folders the command may write (class 10);
- **blow-up**: a MemoryError, a kill by a signal, or a peak RSS over 2 GB (``BLOW_UP_RSS_MB``; the intact
  commands need well under 1 GB);
- **traceback**: a Python traceback on stderr, or an exit status other than 0, 1 or 2 (of any command the
  case ran, the follow-up ``vtdata validate`` included);
- **silent loss**: data lost without a line saying so: a good recording not stored and named by no line,
  fewer frames stored than the file holds and not counted (``n_frames + frames_dropped_decode +
  frames_dropped_sync + messages_lost`` of its ``sessions`` row below what the file holds), frames lost
  with exit 0 and no warning or error line naming the recording, or a store that ``vtdata validate``
  refuses after the run. For class 8 (``vtdata validate --deep`` on a tampered store) it means validate
  said ok; for class 9 (tampered checkpoints) that the command accepted the checkpoint (exit 0);
- **clean**: none of those, the expected exit status (2 for a run-wide mistake, 1 when a recording
  failed, 0 when everything was stored, possibly with warnings), one error line per bad input (one line
  in all for a run-wide mistake), the good recordings of the same run stored whole;
- **other**: none of the above but not clean either (a wrong exit status, a missing or extra line, a
  Python ``warnings`` message instead of a ``warning:`` line, a left-over lock or temporary file, a store
  that differs from a clean ingest's);
- **not measured**: the case could not be set up (the harness failed, or a timing-dependent case such as
  "a second ingest while the first runs" found the first already finished): not a verdict on vtdex.

What a file "holds" is known by construction (the frames written), counted independently with the
``mcap`` library (a truncated file's complete chunks), or measured by a clean ingest of the undamaged
recording. Classes: 1 wrong-shape session metadata, 2 two ingests into one store, 3 camera stamps,
4 hostile sizes, 5 MCAP damage, 6 sources, 7 append at another ``--image-size``, 8 ``validate --deep`` on
tampered stores, 9 tampered vtmae checkpoints. ``vtmae`` commands run under an address-space limit
(RLIMIT_AS 6 GiB, ~3 times what the intact ones need) so that a checkpoint that makes a model of runaway
size fails with MemoryError (a blow-up) instead of filling this machine's memory until the timeout (a hang).
The two image-worker kills of class 6 depend on the moment they land, so they run 3 and 2 times (60 s
each) and the worst outcome counts (each try's is in the case's note).

Run (from the repository root; ~10 minutes on 2 busy cores, everything sequential, in a temporary
folder that is removed unless ``--keep``)::

    MUJOCO_GL=egl .venv/bin/python benchmarks/reliability.py [--only 1,5] [--timeout 120] [--keep]

It prints a Markdown table per class (tried and the count of each outcome above), one
line per case (class, case, outcome, exit status, first stderr line), the details of every case that is
not clean, and the wall time; it exits 0 whatever it found.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import pickle
import re
import resource
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the tests' recording helpers

from tests.test_hostile_inputs import LAUGHS, claiming  # one home for the hostile bytes: the tests
from vtdata.profiles import load_profile
from vtdata.recording import open_recording
from vtdata.store.lock import LOCK, RunId, this_host
from vtdata.store.manifest import MANIFEST
from vtdata.synth import SynthConfig, synth_session

BIN = Path(sys.executable).parent
T0 = 1_700_000_000_000_000_000
FRAME_NS = 33_333_333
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
}
PY_WARNING = re.compile(r"\.py:\d+: \w*Warning: ")
OUTCOMES = ("clean", "silent loss", "traceback", "hang", "blow-up", "write outside", "unpickled", "other", "not measured")
BLOW_UP_RSS_MB = 2048
"""A command whose peak RSS passes this (the intact ones need well under 1 GB) counts as a blow-up."""
TIMEOUT = 120.0
WORK = Path("/nonexistent")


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


# -- stores --------------------------------------------------------------------------------------------------
def sessions(store: Path) -> list[dict]:
    folder = store / "tables" / "sessions"
    if not folder.is_dir():
        return []
    return [r for p in sorted(folder.glob("*.parquet")) for r in pq.read_table(p).to_pylist()]


def stored(store: Path) -> dict[str, dict]:
    return {Path(r["source_path"]).name: r for r in sessions(store)}


def counted(row: dict) -> int:
    return row["frames_dropped_decode"] + row["frames_dropped_sync"] + row["messages_lost"]


def frame_stamps(store: Path, session_id: str) -> list[int]:
    folder = store / "tables" / "frames"
    t = pa.concat_tables([pq.read_table(p, columns=["session_id", "timestamp_ns"]) for p in sorted(folder.glob("*.parquet"))])
    return [ts for sid, ts in zip(t["session_id"].to_pylist(), t["timestamp_ns"].to_pylist(), strict=True) if sid == session_id]


def digest(root: Path) -> dict[str, str]:
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def temporaries(store: Path) -> list[str]:
    return sorted(str(p.relative_to(store)) for p in store.rglob(".*.tmp*")) if store.exists() else []


def manifest_sessions(store: Path) -> int:
    try:
        return len(json.loads((store / MANIFEST).read_text())["sessions"])
    except (OSError, ValueError, KeyError):
        return 0


def validated(store: Path, runs: list[Res], v: Verdict, deep: bool = False) -> Res | None:
    """``vtdata validate STORE`` after a run: a store that it refuses is a silent loss."""
    if not (store / MANIFEST).exists():
        return None
    r = vtdata("validate", *(["--deep"] if deep else []), store)
    runs.append(r)
    if r.rc == 1:
        problems = [line.strip() for line in r.lines()[1:2]]
        v.silent.append(f"the store does not validate after the run ({'; '.join(problems) or r.err.strip()[:200]})")
    return r


def check_ingest(res: Res, store: Path, runs: list[Res], v: Verdict, *, good: dict[Path, int] | None = None,
                 fail: tuple[str, ...] = (), kept: dict[Path, int] | None = None, warn: tuple[str, ...] = (),
                 validate: bool = True) -> dict[str, dict]:
    """The common checks of an ingest run. ``good``: recordings that must be stored whole (frames expected);
    ``fail``: names that must fail with one error line each; ``kept``: recordings stored with every frame of
    the file stored or counted (frames the file holds); ``warn``: names a warning line must name."""
    rows = stored(store)
    lines = res.lines()

    def named(name: str) -> list[str]:
        return [line for line in lines if name in line]

    for path, n in (good or {}).items():
        row = rows.get(path.name)
        if row is None:
            (v.problems if named(path.name) else v.silent).append(f"good recording {path.name} not stored")
        elif row["n_frames"] < n:
            if row["n_frames"] + counted(row) >= n and named(path.name):
                v.problems.append(f"good recording {path.name}: {row['n_frames']} of {n} frames stored (rest counted)")
            else:
                v.silent.append(f"good recording {path.name}: {row['n_frames']} of {n} frames stored, "
                                f"{counted(row)} counted, {len(named(path.name))} lines name it")
    for name in fail:
        if name in rows:
            v.problems.append(f"{name} was stored ({rows[name]['n_frames']} frames), expected it to fail")
        errs = [line for line in res.errors() if name in line]
        if len(errs) != 1:
            v.problems.append(f"{len(errs)} error lines name {name}, expected 1")
    for path, n in (kept or {}).items():
        row = rows.get(path.name)
        if row is None:
            (v.problems if named(path.name) else v.silent).append(f"{path.name} not stored")
            continue
        got, c = row["n_frames"], counted(row)
        if got + c < n:
            v.silent.append(f"{path.name}: {got} frames stored + {c} counted < {n} frames in the file")
        elif got < n and not named(path.name):
            v.silent.append(f"{path.name}: {got} of {n} frames stored and no line names it")
        elif got < n:
            v.notes.append(f"{path.name}: {got} of {n} frames stored, {c} counted")
        else:
            v.notes.append(f"{path.name}: all {n} frames stored")
    for name in warn:
        if not any(name in line for line in res.warnings()):
            v.problems.append(f"no warning line names {name}")
    if len(res.errors()) != len(fail):
        v.problems.append(f"{len(res.errors())} error lines, expected {len(fail)}")
    if raw := [line.strip() for line in lines if PY_WARNING.search(line)]:
        v.problems.append(f"a Python warning on stderr, not a 'warning:' line ({raw[0][:160]})")
    if store.exists() and (store / LOCK).exists():
        v.problems.append("the store's lock file was left behind")
    if left := temporaries(store):
        v.problems.append(f"temporary files left: {left[:3]}")
    if validate:
        validated(store, runs, v)
    return rows


def check_refused(res: Res, store: Path, before: dict[str, str], v: Verdict, must: tuple[str, ...] = (),
                  lines: int = 1, prog: str = "vtdata ingest:") -> None:
    """A run-wide refusal: ``lines`` stderr lines starting with ``prog``, the store unchanged (or not created)."""
    got = res.lines()
    if len(got) != lines:
        v.problems.append(f"{len(got)} stderr lines, expected {lines}")
    if not all(line.startswith(prog) for line in got):
        v.problems.append(f"a stderr line not starting with {prog!r}")
    for word in must:
        if not any(word in line for line in got):
            v.problems.append(f"no line says {word!r}")
    after = digest(store)
    if after != before:
        changed = sorted(set(after) ^ set(before) | {k for k in after if k in before and after[k] != before[k]})
        v.silent.append(f"the refused run changed the store: {changed[:4]}")


# -- inputs ----------------------------------------------------------------------------------------------------
NO_INFO = object()


def jpeg_level(level: int, h: int = 24, w: int = 32) -> bytes:
    return cv2.imencode(".jpg", np.full((h, w, 3), level, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()


def jpeg_noise(seed: int = 0, h: int = 48, w: int = 64, blur: int = 0, quality: int = 90) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), np.uint8)
    if blur:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def png_zeros(h: int = 48, w: int = 64) -> bytes:
    return cv2.imencode(".png", np.zeros((h, w), np.uint8))[1].tobytes()


def tactile_around(rec, start_ns: int, end_ns: int, value: float = 0.04) -> None:
    for t in range(start_ns - 100_000_000, end_ns + 100_000_000, 5_000_000):
        rec.tactile(t, np.full(20, value, np.float32))


def raw_string(rec, role: str, text: str, stamp_ns: int) -> None:
    """A std_msgs/String on ``role`` holding ``text`` as it is (session info that is not JSON)."""
    rec._emit(role, "std_msgs/msg/String", rec._types["std_msgs/msg/String"](data=text), stamp_ns)


def raw_mask(rec, stamp_ns: int, png: bytes) -> None:
    """A segmentation CompressedImage holding ``png`` as it is (a hostile header)."""
    msg = rec._types["sensor_msgs/msg/CompressedImage"](header=rec._header(stamp_ns, "camera"), format="png",
                                                        data=np.frombuffer(png, np.uint8))
    rec._emit("segmentation", "sensor_msgs/msg/CompressedImage", msg, stamp_ns)


def meta_recording(path: Path, seed: int, info=NO_INFO, text: str | None = None, n: int = 40) -> Path:
    """``n`` uniform frames, 7.5 tactile messages a frame; session info ``info`` (JSON) or ``text`` (raw)."""
    jpg = cv2.imencode(".jpg", np.full((48, 64, 3), 10 + seed, np.uint8))[1].tobytes()
    with open_recording(path, "mcap") as rec:
        if text is not None:
            raw_string(rec, "session_info", text, T0)
        elif info is not NO_INFO:
            rec.session_info(info, stamp_ns=T0)
        for k in range(n):
            rec.image(T0 + k * FRAME_NS, jpg)
        for j in range(n * 15 // 2):
            rec.tactile(T0 + j * 5_000_000, np.full(20, 0.1 + seed / 1000, np.float32))
    return Path(rec.path)


def frames_recording(path: Path, frames: list[bytes], masks: list[bytes] | None = None) -> Path:
    """The given camera payloads at 30 Hz (and raw mask payloads), tactile at 200 Hz around them."""
    with open_recording(path, "mcap") as rec:
        for k in range(-2, len(frames) * 7 + 2):
            rec.tactile(T0 + k * 5_000_000, np.full(20, 0.3, np.float32))
        for i, data in enumerate(frames):
            rec.image(T0 + i * FRAME_NS, data)
            if masks is not None:
                raw_mask(rec, T0 + i * FRAME_NS, masks[i])
    return Path(rec.path)


def busy_recording(path: Path, seed: int, frames: int, size=(480, 640)) -> Path:
    """``frames`` frames of ``size`` (blurred noise: a few ms of image work each), tactile around them."""
    jpgs = [jpeg_noise(seed * 10 + k, *size, blur=2) for k in range(4)]
    with open_recording(path, "mcap") as rec:
        for k in range(frames):
            rec.image(T0 + k * FRAME_NS, jpgs[k % 4])
        for j in range(frames * 15 // 2):
            rec.tactile(T0 + j * 5_000_000, np.full(20, 0.1 + seed / 1000, np.float32))
    return Path(rec.path)


_CACHE: dict[str, object] = {}


def cached(fn):
    def inner():
        if fn.__name__ not in _CACHE:
            _CACHE[fn.__name__] = fn()
        return _CACHE[fn.__name__]
    return inner


@cached
def goods() -> dict[Path, int]:
    """Three synthetic sessions (vtdata.synth, MCAP, 2 s at 96x72) and the frames a clean ingest stores."""
    folder = WORK / "goods"
    paths = [Path(synth_session(folder / f"good{k}", "mcap", seed=100 + k, task="bottle_cap",
                                cfg=SynthConfig(seconds=2.0, width=96, height=72)).path) for k in range(3)]
    store = WORK / "goods-store"
    res = ingest(paths, store)
    if res.rc != 0:
        raise RuntimeError(f"the baseline ingest of the good recordings failed: {res.err.strip()[-400:]}")
    rows = stored(store)
    return {p: rows[p.name]["n_frames"] for p in paths}


def good(k: int) -> dict[Path, int]:
    p = list(goods())[k]
    return {p: goods()[p]}


def fresh(name: str) -> Path:
    d = WORK / "cases" / name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    return d


# -- the cases --------------------------------------------------------------------------------------------------
REGISTRY: list[tuple[int, str, Callable[[Path], Result]]] = []


def case(cls: int, name: str):
    def register(fn):
        REGISTRY.append((cls, name, fn))
        return fn
    return register


# 1. session metadata of the wrong shape ----------------------------------------------------------------------
def _meta_case(d: Path, info=NO_INFO, text: str | None = None, rerun: bool = False) -> Result:
    src = d / "src"
    a = meta_recording(src / "a", 1, {"kind": "glove", "subject": "ada"})
    meta_recording(src / "b", 2, info, text)
    c = meta_recording(src / "c", 3)
    store = d / "store"
    res = ingest([src], store)
    runs, v = [res], Verdict()
    check_ingest(res, store, runs, v, good={a: 40, c: 40}, fail=("b.mcap",))
    if "b.mcap" in " ".join(res.errors()) and "session info" not in " ".join(res.errors()):
        v.problems.append("the error line does not say 'session info'")
    if rerun:  # the next run: the bad one fails again, the good ones are present, nothing crashes
        again = ingest([src], store)
        runs.insert(0, again)
        v2 = Verdict()
        check_ingest(again, store, runs, v2, good={a: 40, c: 40}, fail=("b.mcap",))
        if "2 already present" not in again.out:
            v2.problems.append("the rerun does not report 2 already present")
        v.silent += v2.silent
        v.problems += v2.problems
    return Result(runs, v, 1)


for _case_name, _case_info, _case_text in [
    ("'subject' an object", {"kind": "glove", "subject": {"name": "ada"}}, None),
    ("'kind' 7", {"kind": 7}, None),
    ("'kind' null", {"kind": None}, None),
    ("top-level [1]", [1], None),
    ("top-level 5", 5, None),
    ("top-level null", None, None),
    ("'task' 7", {"task": 7}, None),
]:
    case(1, _case_name)(lambda d, info=_case_info, text=_case_text: _meta_case(d, info, text))
@case(1, "text that is not JSON (ignored with a warning)")
def _not_json_info(d: Path) -> Result:
    """Info that is not JSON at all: vtdex keeps the recording without it, with a warning (not a failure)."""
    src = d / "src"
    a = meta_recording(src / "a", 1, {"kind": "glove", "subject": "ada"})
    b = meta_recording(src / "b", 2, text="{not json")
    store = d / "store"
    res = ingest([src], store)
    runs, v = [res], Verdict()
    check_ingest(res, store, runs, v, good={a: 40}, kept={b: 40}, warn=("b.mcap",))
    return Result(runs, v, 0)


case(1, "rerun after a wrong-shape failure")(lambda d: _meta_case(d, {"subject": {"name": "ada"}}, rerun=True))


# 2. two ingests into one store --------------------------------------------------------------------------------
BUSY = (12, 300, 224)  # recordings, frames each (640x480), stored image size: an ingest of ~10 s here


@cached
def busy_sources() -> Path:
    """Recordings of 640x480 frames, enough for an ingest of several seconds at 224 px."""
    folder = WORK / "busy"
    for k in range(BUSY[0]):
        busy_recording(folder / f"busy{k:02d}", k, BUSY[1])
    return folder


def _busy_expected() -> dict[Path, int]:
    return {p: BUSY[1] for p in sorted(busy_sources().glob("*.mcap"))}


def _ingest_argv(sources, store: Path, *extra, size: int = 32) -> list:
    return [BIN / "vtdata", "ingest", *sources, "--out", store, "--no-progress", "--image-size", str(size), *extra]


@cached
def concurrent_runs() -> dict:
    """One slow ingest, and once it holds the lock, at once: another ingest, a --force and the same sources."""
    d = fresh("concurrent")
    store = d / "store"
    other = list(good(0))[0]
    first = Started(_ingest_argv([busy_sources()], store, size=BUSY[2]))
    if not wait_for(lambda: (store / LOCK).exists(), 90, first):
        first.finish()
        return {"error": "the first ingest never took the lock"}
    before = digest(store)
    started = {name: Started(_ingest_argv(srcs, store, *extra, size=BUSY[2]))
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
    first = Started(_ingest_argv([busy_sources()], store, *small, size=BUSY[2]))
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


# 3. camera stamps -----------------------------------------------------------------------------------------------
def _stamps_case(d: Path, write: Callable[[object], int], name: str) -> Result:
    with open_recording(d / name, "mcap") as rec:
        n = write(rec)
    path = Path(rec.path)
    g = good(0)
    store = d / "store"
    res = ingest([path, *g], store)
    runs, v = [res], Verdict()
    rows = check_ingest(res, store, runs, v, good=g, kept={path: n}, warn=(path.name,))
    if path.name in rows:
        stamps = frame_stamps(store, rows[path.name]["session_id"])
        if any(b <= a for a, b in zip(stamps, stamps[1:], strict=False)):
            v.problems.append("the stored frame times are not strictly increasing")
    return Result(runs, v, 0)


def _zero(rec) -> int:
    for k in range(40):
        rec.image(0, jpeg_level(5 + 6 * k), log_ns=T0 + k * FRAME_NS)
        rec.segmentation(0, np.full((24, 32), k % 3, np.uint8), log_ns=T0 + k * FRAME_NS)
    tactile_around(rec, T0, T0 + 40 * FRAME_NS)
    return 40


def _pairs(rec) -> int:
    for k in range(40):
        stamp = T0 + (k // 2) * 2 * FRAME_NS
        rec.image(stamp, jpeg_level(5 + 6 * k), log_ns=T0 + k * FRAME_NS)
        rec.segmentation(stamp, np.full((24, 32), 1 + k % 2, np.uint8), log_ns=T0 + k * FRAME_NS)
    tactile_around(rec, T0, T0 + 40 * FRAME_NS)
    return 40


def _reversed(rec) -> int:
    tactile_around(rec, T0, T0 + 300 * FRAME_NS)
    for k in reversed(range(300)):
        rec.image(T0 + k * FRAME_NS, jpeg_level(k % 250))
    return 300


def _backwards(rec) -> int:
    for k in range(40):
        rec.image(T0 + k * FRAME_NS - (10 * 10**9 if k >= 20 else 0), jpeg_level(5 + 6 * k),
                  log_ns=T0 + 12_000_000 + k * FRAME_NS)
    tactile_around(rec, T0, T0 + 40 * FRAME_NS)
    return 40


def _jump(rec) -> int:
    for k in range(40):
        rec.image(T0 + k * FRAME_NS + (3600 * 10**9 if k == 4 else 0), jpeg_level(5 + 6 * k),
                  log_ns=T0 + 12_000_000 + k * FRAME_NS)
    tactile_around(rec, T0, T0 + 40 * FRAME_NS)
    return 40


def _mixed(rec) -> int:
    for k in range(30):
        stamp = 0 if k in (3, 4) else T0 + (k - k % 2 * (k > 20)) * FRAME_NS
        rec.image(stamp, jpeg_level(5 + 6 * k), log_ns=T0 + k * FRAME_NS)
    tactile_around(rec, T0, T0 + 30 * FRAME_NS)
    return 30


for _case_name, _case_fn, _case_file in [("all header stamps 0", _zero, "zero"), ("equal stamps in pairs", _pairs, "pairs"),
                          ("300 frames in reverse order", _reversed, "reverse"),
                          ("camera clock steps back 10 s", _backwards, "backwards"),
                          ("one stamp jumps 1 h ahead", _jump, "jump"),
                          ("zeros, pairs and order mixed", _mixed, "mixed")]:
    case(3, _case_name)(lambda d, fn=_case_fn, f=_case_file: _stamps_case(d, fn, f))


# 4. hostile sizes ------------------------------------------------------------------------------------------------
def _hostile_frames_case(d: Path, bad: dict[int, bytes], masks: dict[int, bytes] | None = None,
                         expect_stored: int | None = None) -> Result:
    frames = [jpeg_noise(seed=i) for i in range(12)]
    for i, data in bad.items():
        frames[i] = data
    mask_list = None
    if masks is not None:
        mask_list = [cv2.imencode(".png", np.full((48, 64), i % 3, np.uint8))[1].tobytes() for i in range(12)]
        for i, data in masks.items():
            mask_list[i] = data
    path = frames_recording(d / "hostile", frames, mask_list)
    g = good(0)
    store = d / "store"
    res = ingest([path, *g], store)
    runs, v = [res], Verdict()
    rows = check_ingest(res, store, runs, v, good=g, kept={path: 12}, warn=(path.name,))
    row = rows.get(path.name)
    if row is not None and expect_stored is not None and row["n_frames"] != expect_stored:
        v.problems.append(f"{row['n_frames']} frames stored, expected {expect_stored}")
    v.notes.append(f"{res.seconds:.1f} s")
    return Result(runs, v, 0)


case(4, "JPEG header declaring 20000x20000")(
    lambda d: _hostile_frames_case(d, {5: claiming(jpeg_noise(5), 20000, 20000)}, expect_stored=11))
case(4, "PNG 65500x65500 as a camera frame")(
    lambda d: _hostile_frames_case(d, {8: claiming(png_zeros(), 65500, 65500)}, expect_stored=11))
case(4, "JPEG header declaring 48x9000 (a side over 8192)")(
    lambda d: _hostile_frames_case(d, {3: claiming(jpeg_noise(3), 48, 9000)}, expect_stored=11))
case(4, "segmentation PNG declaring 30000x30000")(
    lambda d: _hostile_frames_case(d, {}, masks={6: claiming(png_zeros(), 30000, 30000)}, expect_stored=12))

def _yaml_case(d: Path, fmt: str) -> Result:
    truth = synth_session(d / "intact" / "bag", fmt, seed=31, task="lever", cfg=SynthConfig(seconds=2.0, width=96, height=72))
    intact = Path(truth.path)
    base = ingest([intact], d / "baseline")
    if base.rc != 0:
        raise NotMeasured(f"the intact rosbag2 folder does not ingest: {base.err.strip()[:200]}")
    n = stored(d / "baseline")[intact.name]["n_frames"]
    bomb = d / "src" / "bag"
    shutil.copytree(intact, bomb)
    (bomb / "metadata.yaml").write_text(LAUGHS)
    g = good(0)
    store = d / "store"
    res = ingest([bomb, *g], store)
    runs, v = [res, base], Verdict()
    rows = check_ingest(res, store, runs, v, good=g, kept={bomb: n}, warn=("metadata.yaml",))
    if bomb.name in rows and not any("alias" in line for line in res.warnings()):
        v.problems.append("no warning says 'alias'")
    v.notes.append(f"{res.seconds:.1f} s")
    return Result(runs, v, 0)


case(4, "YAML alias bomb metadata.yaml (rosbag2 sqlite3)")(lambda d: _yaml_case(d, "ros2-sqlite3"))
case(4, "YAML alias bomb metadata.yaml (rosbag2 mcap)")(lambda d: _yaml_case(d, "ros2-mcap"))


def _grid(v: float = 0.1) -> list:
    return [[v] * 5 for _ in range(4)]


def _vtdexmanip_session(root: Path, sid: str, n_png: int, pickle_bytes: bytes) -> None:
    (root / "videos" / sid).mkdir(parents=True)
    for i in range(n_png):
        cv2.imwrite(str(root / "videos" / sid / f"{sid}_idx={i}.png"), np.full((40, 40, 3), 20 * i, np.uint8))
    (root / "tactile").mkdir(exist_ok=True)
    (root / "tactile" / f"{sid}.pkl").write_bytes(pickle_bytes)
    (root / "info").mkdir(exist_ok=True)
    (root / "info" / f"{sid}.json").write_text(json.dumps({"id": sid, "class_id": 1}))


def _vtdexmanip_case(d: Path, bad_pickle: bytes | None = None, huge_png: bool = False) -> Result:
    root = d / "tree"
    _vtdexmanip_session(root, "s_01", 5, pickle.dumps([_grid() for _ in range(5)]))
    _vtdexmanip_session(root, "s_02", 5, bad_pickle if bad_pickle is not None else pickle.dumps([_grid(0.3)] * 5))
    frame = root / "videos" / "s_02" / "s_02_idx=2.png"
    if huge_png:
        frame.write_bytes(claiming(frame.read_bytes(), 30000, 30000))
    store = d / "store"
    res = vtdata("import-vtdexmanip", root, "--out", store, "--image-size", "32", "--no-progress")
    runs, v = [res], Verdict()
    rows = sessions(store)

    def row_of(sid: str) -> dict | None:  # source_path: the session's tactile pickle
        return next((r for r in rows if Path(r["source_path"]).stem == sid), None)

    good_row = row_of("s_01")
    if good_row is None or good_row["n_frames"] != 5:
        (v.problems if any("s_01" in line for line in res.lines()) else v.silent).append(
            f"the good session s_01 not stored whole ({good_row and good_row['n_frames']} frames)")
    bad_row = row_of("s_02")
    if bad_pickle is not None:
        errs = [line for line in res.errors() if "s_02.pkl" in line]
        if len(errs) != 1 or len(res.errors()) != 1:
            v.problems.append(f"{len(res.errors())} error lines ({len(errs)} name s_02.pkl), expected 1")
        if bad_row is not None:
            v.problems.append(f"s_02 was stored ({bad_row['n_frames']} frames), expected it to fail")
        expect = 1
    else:
        if bad_row is None:
            (v.problems if any("s_02" in line for line in res.lines()) else v.silent).append("s_02 not stored")
        else:
            got, c = bad_row["n_frames"], counted(bad_row)
            if got + c < 5:
                v.silent.append(f"s_02: {got} frames stored + {c} counted < 5 PNG frames")
            elif not any(frame.name in line for line in res.warnings()):
                v.problems.append(f"no warning names {frame.name}")
            else:
                v.notes.append(f"s_02: {got} of 5 frames stored, {c} counted")
        expect = 0
    validated(store, runs, v)
    return Result(runs, v, expect)


case(4, "VTDexManip pickle far larger than its frames (2 MB for 5)")(lambda d: _vtdexmanip_case(
    d, pickle.dumps([_grid() for _ in range(5)] + [[float(i) for i in range(200_000)]])))
case(4, "VTDexManip pickle declaring 20000 grids for 5 frames")(lambda d: _vtdexmanip_case(d, pickle.dumps([_grid()] * 20_000)))
case(4, "VTDexManip PNG frame declaring 30000x30000")(lambda d: _vtdexmanip_case(d, huge_png=True))


# 5. MCAP damage -----------------------------------------------------------------------------------------------------
_HEAD = struct.Struct("<BQ")
_FOOTER = 1 + 8 + 8 + 8 + 4


def rewrite(src: Path, dst: Path, crcs: bool, chunk_size: int = 16 * 1024) -> Path:
    """The same messages in small zstd chunks (the real mcap writer), with or without CRCs: the tests' helper."""
    from tests.test_readers import rechunk

    return rechunk(src, dst, chunk_size, crcs)


def chunk_indexes(path: Path) -> list:
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def flip(path: Path, at: int, mask: int = 0xFF) -> None:
    data = bytearray(path.read_bytes())
    data[at] ^= mask
    path.write_bytes(bytes(data))


def camera_messages(path: Path) -> int:
    """Camera messages the mcap library reads from the file's start (complete chunks of a truncated file)."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    topic = load_profile("glove-ros2").topic("camera")
    cams, n = set(), 0
    with open(path, "rb") as fh:
        try:
            for r in StreamReader(fh).records:
                if isinstance(r, Channel) and r.topic == topic:
                    cams.add(r.id)
                elif isinstance(r, Message) and r.channel_id in cams:
                    n += 1
        except Exception:  # noqa: BLE001 - the cut ends the read
            pass
    return n


def tactile_schema_offset(path: Path, where: str) -> int:
    """The offset of a byte of the Tactile schema's name or definition in the summary's copy."""
    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.reader import make_reader
    from mcap.records import Footer

    with open(path, "rb") as fh:
        tactile = next(s for s in make_reader(fh).get_summary().schemas.values() if s.name == "vtdex_msgs/msg/Tactile")
    data = path.read_bytes()
    at = len(data) - 8 - _FOOTER
    foot = Footer.read(ReadDataStream(io.BytesIO(data[at + _HEAD.size: at + _FOOTER])))
    records, pos = [], foot.summary_start
    while pos < at:
        opcode, length = _HEAD.unpack_from(data, pos)
        records.append((pos, opcode, length))
        pos += _HEAD.size + length
    start = [p for p, opcode, _ in records if opcode == Opcode.SCHEMA][tactile.id - 1]
    name_at = _HEAD.size + 2 + 4
    data_at = name_at + len(tactile.name) + 4 + len(tactile.encoding) + 4
    return start + (name_at + 5 if where == "name" else data_at + len(tactile.data) // 3)


@cached
def mcap_bases() -> dict:
    """A synthetic session rewritten with 16 KiB chunks, with and without CRCs, and a clean ingest's frames."""
    d = WORK / "mcap"
    truth = synth_session(d / "src", "mcap", seed=11, task="bottle_cap", cfg=SynthConfig(seconds=3.0, width=96, height=72))
    out = {}
    for kind in ("crc", "nocrc"):
        path = rewrite(Path(truth.path), d / f"{kind}.mcap", crcs=kind == "crc")
        r = ingest([path], d / f"store-{kind}")
        if r.rc != 0:
            raise RuntimeError(f"the intact {kind} file does not ingest: {r.err.strip()[:300]}")
        out[kind] = (path, stored(d / f"store-{kind}")[path.name]["n_frames"])
    return out


def _mcap_case(d: Path, kind: str, damage: Callable[[Path], None], expect_rc: int = 0, all_frames: bool = False,
               independent: bool = False) -> Result:
    base, n = mcap_bases()[kind]
    bad = d / "damaged.mcap"
    shutil.copy(base, bad)
    damage(bad)
    if independent:  # what the mcap library itself reads of the damaged file
        n = min(n, camera_messages(bad))
    g = good(0)
    store = d / "store"
    res = ingest([bad, *g], store)
    runs, v = [res], Verdict()
    if expect_rc == 1:
        check_ingest(res, store, runs, v, good=g, fail=(bad.name,))
    else:
        rows = check_ingest(res, store, runs, v, good=g, kept={bad: n}, warn=(bad.name,))
        row = rows.get(bad.name)
        if row is not None:
            if all_frames and row["n_frames"] < n:
                v.problems.append(f"{row['n_frames']} of {n} frames stored where the damage loses none")
            flags = [f for f in ("repaired", "truncated") if row[f]]
            if row["n_frames"] < mcap_bases()[kind][1] and not flags:
                v.problems.append("frames were lost and the session is flagged neither repaired nor truncated")
            v.notes.append(f"flags: {', '.join(flags) or 'none'}")
    return Result(runs, v, expect_rc)


def _opcode(p: Path) -> None:
    flip(p, chunk_indexes(p)[1].chunk_start_offset)


def _length_bit(mask: int, byte: int):
    def damage(p: Path) -> None:
        flip(p, chunk_indexes(p)[1].chunk_start_offset + 1 + byte, mask)
    return damage


def _uncompressed_size(p: Path) -> None:
    flip(p, chunk_indexes(p)[1].chunk_start_offset + 9 + 16 + 4, 0x01)


def _schema_byte(where: str, zero_crc: bool = False):
    def damage(p: Path) -> None:
        at = tactile_schema_offset(p, where)
        if zero_crc:
            data = bytearray(p.read_bytes())
            data[len(data) - 12: len(data) - 8] = b"\0\0\0\0"
            p.write_bytes(bytes(data))
        flip(p, at, 0x20)
    return damage


def _truncate(fraction: float | None = None, keep: int | None = None, cut_tail: int | None = None):
    def damage(p: Path) -> None:
        size = p.stat().st_size
        at = keep if keep is not None else size - cut_tail if cut_tail is not None else int(size * fraction)
        with open(p, "r+b") as fh:
            fh.truncate(at)
    return damage


case(5, "flipped chunk opcode (CRCs)")(lambda d: _mcap_case(d, "crc", _opcode, all_frames=True))
case(5, "flipped chunk opcode (no CRCs)")(lambda d: _mcap_case(d, "nocrc", _opcode))
case(5, "flipped chunk-length bit, +256 KiB (CRCs)")(lambda d: _mcap_case(d, "crc", _length_bit(0x04, 2), all_frames=True))
case(5, "flipped chunk-length bit, +1 byte (no CRCs)")(lambda d: _mcap_case(d, "nocrc", _length_bit(0x01, 0)))
case(5, "flipped bit in a chunk's uncompressed size (CRCs)")(lambda d: _mcap_case(d, "crc", _uncompressed_size, all_frames=True))
case(5, "flipped summary schema name byte (CRCs)")(lambda d: _mcap_case(d, "crc", _schema_byte("name"), all_frames=True))
case(5, "flipped summary schema definition byte (CRCs)")(
    lambda d: _mcap_case(d, "crc", _schema_byte("definition"), all_frames=True))
case(5, "flipped summary schema byte, summary CRC zeroed")(
    lambda d: _mcap_case(d, "crc", _schema_byte("definition", zero_crc=True), all_frames=True))
case(5, "truncated at 55%")(lambda d: _mcap_case(d, "crc", _truncate(0.55), independent=True))
case(5, "truncated at 20% (no CRCs)")(lambda d: _mcap_case(d, "nocrc", _truncate(0.2), independent=True))
case(5, "footer cut off (last 40 bytes)")(lambda d: _mcap_case(d, "crc", _truncate(cut_tail=40), independent=True))
case(5, "truncated to 100 bytes (nothing readable)")(lambda d: _mcap_case(d, "crc", _truncate(keep=100), expect_rc=1))


def _synth_damage_case(d: Path, damage: str) -> Result:
    """``vtdata synth --damage`` as a user would write it, ingested beside a good recording."""
    # 8 s at 640x480: several 1 MiB chunks, so that the damage leaves something readable
    made = vtdata("synth", "--out", d / "src", "--seconds", "8", "--size", "640x480", "--seed", "5", "--damage", damage)
    if made.rc != 0:
        raise NotMeasured(f"vtdata synth --damage {damage} failed: {made.err.strip()[:200]}")
    bad = next((d / "src").glob("*.mcap"))
    truth = json.loads(next((d / "src").glob("*.truth.json")).read_text())
    n = min(truth["frames_written"], camera_messages(bad)) if damage == "truncate" else truth["frames_written"]
    g = good(0)
    store = d / "store"
    res = ingest([bad, *g], store)
    runs, v = [res, made], Verdict()
    if n == 0:  # nothing readable is left: the recording fails alone
        check_ingest(res, store, runs, v, good=g, fail=(bad.name,))
        return Result(runs, v, 1)
    check_ingest(res, store, runs, v, good=g, kept={bad: n}, warn=(bad.name,))
    return Result(runs, v, 0)


case(5, "vtdata synth --damage truncate")(lambda d: _synth_damage_case(d, "truncate"))
case(5, "vtdata synth --damage corrupt-chunk")(lambda d: _synth_damage_case(d, "corrupt-chunk"))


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
        proc = Started(_ingest_argv([src], store, "--workers", "2", *small, size=224))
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


# 7. append at another --image-size --------------------------------------------------------------------------------
@cached
def store32() -> Path:
    store = WORK / "store32"
    r = ingest(list(good(0)), store)
    if r.rc != 0:
        raise RuntimeError(f"the 32 px store failed: {r.err.strip()[:200]}")
    return store


def _size_case(d: Path, size: int, sources: list[Path], *extra: str) -> Result:
    store = d / "store"
    shutil.copytree(store32(), store)
    before = digest(store)
    res = ingest(sources, store, *extra, size=size)
    v = Verdict()
    check_refused(res, store, before, v, must=("32x32", f"{size}x{size}", str(store)))
    return Result([res], v, 2)


case(7, "append a new recording at 48")(lambda d: _size_case(d, 48, list(good(1))))
case(7, "append a new recording at 16")(lambda d: _size_case(d, 16, list(good(1))))
case(7, "re-ingest the stored recording at 48")(lambda d: _size_case(d, 48, list(good(0))))
case(7, "append at 48 with --workers 2")(lambda d: _size_case(d, 48, list(good(1)), "--workers", "2"))


@case(7, "--force at 48 (rebuild, old store kept)")
def _force_size(d: Path) -> Result:
    store = d / "store"
    shutil.copytree(store32(), store)
    before = digest(store)
    g = {**good(0), **good(1)}
    res = ingest(list(g), store, "--force", size=48)
    runs, v = [res], Verdict()
    rows = stored(store)
    check_ingest(res, store, runs, v, good=g)
    if any(r["image_width"] != 48 for r in rows.values()):
        v.problems.append("the rebuilt store is not at 48 px")
    backup = store.with_name("store.bak-0")
    if digest(backup) != before:
        v.silent.append("the previous store was not kept unchanged at store.bak-0")
    else:
        validated(backup, runs, v)
    return Result(runs, v, 0)


# 8. validate --deep on tampered stores -----------------------------------------------------------------------------
@cached
def base_store() -> Path:
    src = WORK / "vsrc"
    paths = [frames_recording(src / f"rec{k}", [jpeg_noise(seed=10 * k + i) for i in range(10)]) for k in range(3)]
    store = WORK / "vstore"
    r = ingest(paths, store, "--val-fraction", "0.4")
    if r.rc != 0:
        raise RuntimeError(f"the store for class 8 failed: {r.err.strip()[:200]}")
    return store


def _manifest(store: Path) -> dict:
    return json.loads((store / MANIFEST).read_text())


def _resync(store: Path, name: str) -> None:
    """Write the manifest's size and sha256 of ``name`` again (as a careless repair would)."""
    doc = _manifest(store)
    data = (store / name).read_bytes()
    for entry in doc["tables"] + doc["shards"]:
        if entry["name"] == name:
            entry["bytes"], entry["sha256"] = len(data), hashlib.sha256(data).hexdigest()
    (store / MANIFEST).write_text(json.dumps(doc, indent=1, sort_keys=True))


def _table_part(store: Path, kind: str) -> str:
    return next(t["name"] for t in _manifest(store)["tables"] if t["kind"] == kind)


def _rewrite_parquet(store: Path, name: str, edit: Callable[[list[pa.Table], pa.Schema], list[pa.Table]]) -> None:
    pf = pq.ParquetFile(store / name)
    groups = edit([pf.read_row_group(g) for g in range(pf.num_row_groups)], pf.schema_arrow)
    with pq.ParquetWriter(store / name, pf.schema_arrow, compression="zstd") as w:
        for g in groups:
            w.write_table(g)


def t_jpeg_body(store: Path) -> str:
    name = _manifest(store)["shards"][0]["name"]
    rows = [r for r in pq.read_table(store / "tables" / "frames").to_pylist() if r["shard"] == name]
    r = rows[len(rows) // 2]
    data = bytearray((store / name).read_bytes())
    mid = r["image_offset"] + r["image_bytes"] * 2 // 3
    data[mid: mid + 24] = np.random.default_rng(0).integers(0, 256, 24, np.uint8).tobytes()
    (store / name).write_bytes(bytes(data))
    _resync(store, name)
    return name


def t_column_value(store: Path) -> str:
    name = _table_part(store, "frames")

    def edit(groups, schema):
        raw = groups[0]["tactile_raw"].to_pylist()
        raw[3] = [x + 1.0 for x in raw[3]]
        i = schema.get_field_index("tactile_raw")
        groups[0] = groups[0].set_column(i, schema.field(i), pa.array(raw, schema.field(i).type))
        return groups

    _rewrite_parquet(store, name, edit)
    _resync(store, name)
    return name


def t_column_pages(store: Path) -> str:
    name = _table_part(store, "frames")
    meta = pq.ParquetFile(store / name).metadata
    col = meta.row_group(0).column(meta.schema.to_arrow_schema().get_field_index("tactile_raw"))
    data = bytearray((store / name).read_bytes())
    start = col.data_page_offset + col.total_compressed_size // 2
    data[start: start + 16] = bytes(16)
    (store / name).write_bytes(bytes(data))
    _resync(store, name)
    return name


def t_frame_row_removed(store: Path) -> str:
    name = _table_part(store, "frames")
    _rewrite_parquet(store, name, lambda groups, schema: [groups[0].slice(0, groups[0].num_rows - 1), *groups[1:]])
    _resync(store, name)
    return name


def t_n_frames(store: Path) -> str:
    name = _table_part(store, "sessions")

    def edit(groups, schema):
        i = schema.get_field_index("n_frames")
        n = groups[0]["n_frames"].to_pylist()
        groups[0] = groups[0].set_column(i, schema.field(i), pa.array([x + 5 for x in n], schema.field(i).type))
        return groups

    _rewrite_parquet(store, name, edit)
    _resync(store, name)
    return name


def t_swapped_split(store: Path) -> str:
    doc = _manifest(store)
    shard = doc["shards"][0]
    shard["split"] = "val" if shard["split"] == "train" else "train"
    (store / MANIFEST).write_text(json.dumps(doc, indent=1, sort_keys=True))
    return shard["name"]


def t_unknown_kind(store: Path) -> str:
    doc = _manifest(store)
    doc["tables"][0]["kind"] = "gossip"
    (store / MANIFEST).write_text(json.dumps(doc))
    return "gossip"


def t_not_json(store: Path) -> str:
    (store / MANIFEST).write_bytes(b"{not json")
    return MANIFEST


def t_binary(store: Path) -> str:
    (store / MANIFEST).write_bytes(b"\x89\xff\x00binary")
    return MANIFEST


def t_stale_temp(store: Path) -> str:
    stale = store / f".{MANIFEST}.tmp-999999"
    stale.write_text("{}")
    t = (store / MANIFEST).stat().st_mtime - 60
    os.utime(stale, (t, t))
    return stale.name


def t_shard_deleted(store: Path) -> str:
    name = _manifest(store)["shards"][-1]["name"]
    (store / name).unlink()
    return name


def t_shard_truncated(store: Path) -> str:
    name = _manifest(store)["shards"][0]["name"]
    with open(store / name, "r+b") as fh:
        fh.truncate((store / name).stat().st_size // 2)
    return name


def t_mask_member(store: Path) -> str:
    """A JPEG body replaced by one of another size (header and all), checksum re-synced."""
    name = _manifest(store)["shards"][0]["name"]
    rows = [r for r in pq.read_table(store / "tables" / "frames").to_pylist() if r["shard"] == name]
    r = rows[1]
    other = jpeg_noise(99, 16, 16, quality=10)
    data = bytearray((store / name).read_bytes())
    if len(other) > r["image_bytes"]:
        raise NotMeasured("the replacement JPEG does not fit")
    data[r["image_offset"]: r["image_offset"] + len(other)] = other
    (store / name).write_bytes(bytes(data))
    _resync(store, name)
    return name


ALSO = {"sessions": ("sessions table",), "frames": ("frames table",)}
"""A table's part may also be named by its table (``sessions table says ...``)."""


def _validate_case(d: Path, tamper: Callable[[Path], str]) -> Result:
    store = d / "store"
    shutil.copytree(base_store(), store)
    part = tamper(store)
    names = [part, *ALSO.get(part.split("/")[1] if part.startswith("tables/") else "", ())]
    deep = vtdata("validate", "--deep", store)
    plain = vtdata("validate", store)
    v = Verdict()
    problems = [line.strip() for line in deep.lines() if line.strip().startswith("- ")]
    if deep.rc == 0:
        v.silent.append("validate --deep says ok")
    elif deep.rc == 1:
        if not problems:
            v.problems.append("no problem lines")
        elif not any(n in p for p in problems for n in names):
            v.problems.append(f"no problem line names {' or '.join(names)}")
        elif any("\n" in p for p in problems):
            v.problems.append("a problem spans lines")
        v.notes.append(f"{len(problems)} problem line(s); plain validate exit {plain.rc}")
    return Result([deep, plain], v, 1, first=problems[0] if problems else None)


for _case_name, _case_fn in [("damaged JPEG body, checksum re-synced", t_jpeg_body),
                   ("changed value in a non-key column, re-synced", t_column_value),
                   ("zeroed bytes in a column's pages, re-synced", t_column_pages),
                   ("a frames row removed, re-synced", t_frame_row_removed),
                   ("sessions.n_frames changed, re-synced", t_n_frames),
                   ("JPEG replaced by a smaller image, re-synced", t_mask_member),
                   ("swapped split in the manifest", t_swapped_split),
                   ("unknown table kind", t_unknown_kind),
                   ("manifest not JSON (text)", t_not_json),
                   ("manifest not JSON (binary)", t_binary),
                   ("stale temporary manifest", t_stale_temp),
                   ("a shard deleted", t_shard_deleted),
                   ("a shard truncated", t_shard_truncated)]:
    case(8, _case_name)(lambda d, fn=_case_fn: _validate_case(d, fn))


# 9. tampered vtmae checkpoints ---------------------------------------------------------------------------------------
TRAIN = ["--max-steps", "2", "--batch-size", "8", "--num-workers", "0", "--no-val", "--no-progress", "--device", "cpu"]
MODEL = ["--image-size", "32", "--patch-size", "8", "--embed-dim", "32", "--depth", "1", "--num-heads", "2",
         "--decoder-dim", "32", "--decoder-depth", "1", "--decoder-heads", "2"]


@cached
def mae_run() -> tuple[Path, Path]:
    """A real tiny run (``vtmae train``, 2 steps) on a store of the good recordings; (run, store)."""
    store = WORK / "goods-store"
    goods()
    out = WORK / "mae-run"
    if (out / "latest.json").exists():  # a kept --work folder
        return out, store
    r = vtmae("train", "--data", store, "--out", out, *TRAIN, *MODEL, timeout=300)
    if r.rc != 0:
        raise RuntimeError(f"vtmae train failed: {r.err.strip()[-300:]}")
    return out, store


def _ckpt(run_dir: Path) -> Path:
    return run_dir / json.loads((run_dir / "latest.json").read_text())["checkpoint"]


def _edit_json(path: Path, edit: Callable[[object], object]) -> None:
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))


def _safetensors(path: Path, edit: Callable[[dict], dict]) -> None:
    from safetensors.numpy import load_file, save_file

    save_file(edit(dict(load_file(str(path)))), str(path))


def _nan_token(sd: dict) -> dict:
    sd["ipl_token"] = np.full_like(sd["ipl_token"], np.nan)
    return sd


def _extra_tensor(sd: dict) -> dict:
    sd["surprise"] = np.zeros(3, np.float32)
    return sd


def _set_lr(value: float):
    def edit(doc):
        doc["optimizer"]["param_groups"][0]["lr"] = value
        return doc
    return edit


def _outside(rel: bool):
    def tamper(run_dir: Path) -> None:
        elsewhere = run_dir.parent / "elsewhere"
        shutil.copytree(_ckpt(run_dir), elsewhere)
        (run_dir / "latest.json").write_text(json.dumps({"checkpoint": "../elsewhere" if rel else str(elsewhere)}))
    return tamper


def _ckpt_case(d: Path, tamper: Callable[[Path], None], command: str, must: str) -> Result:
    source, store = mae_run()
    run_dir = d / "run"
    shutil.copytree(source, run_dir)
    tamper(run_dir)
    before = digest(run_dir)
    out = d / "h.parquet"
    if command == "encode":
        res = vtmae("encode", "--checkpoint", run_dir, "--data", store, "--out", out, "--no-progress")
    else:
        res = vtmae("train", "--data", store, "--out", run_dir, "--resume", *TRAIN[:1], "4", *TRAIN[2:])
    v = Verdict()
    lines = res.lines()
    if res.rc == 0:
        v.silent.append(f"vtmae {command} accepted the tampered checkpoint")
    else:
        if len(lines) != 1:
            v.problems.append(f"{len(lines)} stderr lines, expected 1")
        if not lines or must not in lines[0]:
            v.problems.append(f"the line does not name {must}")
        if out.exists():
            v.problems.append("an output file was written")
        if digest(run_dir) != before:
            v.problems.append("the run folder was changed")
        v.notes.append(f"{res.seconds:.1f} s")
    return Result([res], v, 2)


def _cfg(**changes):
    return lambda r: _edit_json(_ckpt(r) / "config.json", lambda doc: {**doc, **changes})


case(9, "config.json depth 100000 (encode)")(lambda d: _ckpt_case(d, _cfg(depth=100_000), "encode", "config.json"))
case(9, "config.json embed_dim 64: shapes mismatch (encode)")(
    lambda d: _ckpt_case(d, _cfg(embed_dim=64), "encode", "model.safetensors"))
case(9, "NaN weights (encode)")(
    lambda d: _ckpt_case(d, lambda r: _safetensors(_ckpt(r) / "model.safetensors", _nan_token), "encode", "model.safetensors"))
case(9, "an extra tensor (encode)")(
    lambda d: _ckpt_case(d, lambda r: _safetensors(_ckpt(r) / "model.safetensors", _extra_tensor), "encode", "model.safetensors"))
case(9, "model.safetensors garbage (encode)")(
    lambda d: _ckpt_case(d, lambda r: (_ckpt(r) / "model.safetensors").write_bytes(b"\xff" * 64), "encode", "model.safetensors"))
case(9, "config.json not JSON (encode)")(
    lambda d: _ckpt_case(d, lambda r: (_ckpt(r) / "config.json").write_text("{not json"), "encode", "config.json"))
case(9, "latest.json ../elsewhere (encode)")(lambda d: _ckpt_case(d, _outside(True), "encode", "latest.json"))
case(9, "latest.json absolute path outside (encode)")(lambda d: _ckpt_case(d, _outside(False), "encode", "latest.json"))
case(9, "latest.json [1] (encode)")(lambda d: _ckpt_case(d, lambda r: (r / "latest.json").write_text("[1]"), "encode", "latest.json"))
case(9, "state.json lr 1e9 (train --resume)")(
    lambda d: _ckpt_case(d, lambda r: _edit_json(_ckpt(r) / "state.json", _set_lr(1e9)), "train", "state.json"))
case(9, "state.json lr NaN (train --resume)")(
    lambda d: _ckpt_case(d, lambda r: _edit_json(_ckpt(r) / "state.json", _set_lr(float("nan"))), "train", "state.json"))
case(9, "config.json depth 100000 (train --resume)")(lambda d: _ckpt_case(d, _cfg(depth=100_000), "train", "config.json"))
case(9, "config.json embed_dim 64: shapes mismatch (train --resume)")(
    lambda d: _ckpt_case(d, _cfg(embed_dim=64), "train", "model.safetensors"))
case(9, "NaN weights (train --resume)")(
    lambda d: _ckpt_case(d, lambda r: _safetensors(_ckpt(r) / "model.safetensors", _nan_token), "train", "model.safetensors"))
case(9, "latest.json ../elsewhere (train --resume)")(lambda d: _ckpt_case(d, _outside(True), "train", "latest.json"))


import reliability_runs  # noqa: E402 (classes 10-14 of issue 33, in a module of their own: this one is long enough)

reliability_runs.register(sys.modules[__name__])


# -- controls: the harness measures what it means to ----------------------------------------------------------------
def controls() -> list[str]:
    """Untampered inputs through the same checks: each should pass (else the harness, not vtdex, is off)."""
    out = []
    d = fresh("controls")
    # the stamps harness on a well-stamped recording, and the validate harness on an untouched store
    with open_recording(d / "ok", "mcap") as rec:
        for k in range(40):
            rec.image(T0 + k * FRAME_NS, jpeg_level(5 + 6 * k), log_ns=T0 + 12_000_000 + k * FRAME_NS)
        tactile_around(rec, T0, T0 + 40 * FRAME_NS)
    r = ingest([rec.path], d / "store")
    row = stored(d / "store").get(Path(rec.path).name)
    out.append(f"well-stamped recording: exit {r.rc}, {row and row['n_frames']} of 40 frames, {len(r.warnings())} warnings")
    v = vtdata("validate", "--deep", base_store())
    out.append(f"validate --deep on the untouched class-8 store: exit {v.rc} ({v.out.strip()})")
    run_dir, store = mae_run()
    e = vtmae("encode", "--checkpoint", run_dir, "--data", store, "--out", d / "h.parquet", "--no-progress")
    out.append(f"vtmae encode of the intact run: exit {e.rc} ({(e.out.strip() or e.err.strip())[-80:]})")
    shutil.copytree(run_dir, d / "run")
    t = vtmae("train", "--data", store, "--out", d / "run", "--resume", *TRAIN[:1], "4", *TRAIN[2:])
    out.append(f"vtmae train --resume of the intact run: exit {t.rc} ({(t.out.strip() or t.err.strip()).splitlines()[-1][:80]})")
    base_n = {p.name: n for p, n in goods().items()}
    out.append(f"good recordings (clean ingest): {base_n}")
    _, n_crc = mcap_bases()["crc"]
    _, n_nocrc = mcap_bases()["nocrc"]
    out.append(f"class-5 base file: {n_crc} frames (CRCs), {n_nocrc} (no CRCs), mcap library counts "
               f"{camera_messages(mcap_bases()['crc'][0])} camera messages")
    return out


# -- main -------------------------------------------------------------------------------------------------------------
def first_line(text: str) -> str:
    line = next((line.strip() for line in text.splitlines() if line.strip()), "")
    return line if len(line) <= 160 else line[:157] + "..."


def main(argv: list[str] | None = None) -> int:
    global TIMEOUT, WORK
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default="", help="comma-separated class numbers (default: all)")
    ap.add_argument("--timeout", type=float, default=TIMEOUT, help="seconds before a command counts as a hang")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a new temporary one)")
    args = ap.parse_args(argv)
    TIMEOUT = args.timeout
    WORK = args.work or Path(tempfile.mkdtemp(prefix="vtdex-reliability-"))
    WORK.mkdir(parents=True, exist_ok=True)
    only = {int(c) for c in args.only.split(",") if c.strip()} or set(CLASSES)
    os.environ.setdefault("MUJOCO_GL", "egl")
    t_start = time.perf_counter()
    cases: list[Case] = []
    for cls, name, fn in REGISTRY:
        if cls not in only:
            continue
        d = fresh(f"{cls}-{len(cases):03d}")
        t = time.perf_counter()
        try:
            result = fn(d)
            outcome, detail = decide(result)
            main_run = result.runs[0]
            first = result.first or first_line(main_run.err)
            cases.append(Case(cls, name, outcome, main_run.rc, first, detail,
                              "\n".join(f"[{r.name} -> {r.rc}]\n{r.err.strip()}" for r in result.runs), time.perf_counter() - t))
        except NotMeasured as exc:
            cases.append(Case(cls, name, "not measured", None, "", str(exc), "", time.perf_counter() - t))
        except Exception:  # noqa: BLE001 - a harness failure is reported, never counted against vtdex
            cases.append(Case(cls, name, "not measured", None, "", "harness error: " + traceback.format_exc(limit=3),
                              "", time.perf_counter() - t))
        c = cases[-1]
        print(f"[{time.perf_counter() - t_start:6.1f} s] {c.cls} {c.name}: {c.outcome} ({c.seconds:.1f} s)",
              file=sys.stderr, flush=True)
    try:
        control_lines = controls() if only == set(CLASSES) else []
    except Exception:  # noqa: BLE001
        control_lines = ["controls failed: " + traceback.format_exc(limit=3)]
    wall = time.perf_counter() - t_start

    print(f"# Reliability (issue 17): {len(cases)} cases, wall time {wall:.0f} s, timeout {TIMEOUT:g} s\n")
    cols = ("tried", *OUTCOMES)
    print("| class | " + " | ".join(cols) + " |")
    print("|---|" + "---:|" * len(cols))
    totals = dict.fromkeys(cols, 0)
    for cls in sorted(only):
        mine = [c for c in cases if c.cls == cls]
        if not mine:
            continue
        n = {"tried": len(mine), **{o: sum(c.outcome == o for c in mine) for o in OUTCOMES}}
        for k in cols:
            totals[k] += n[k]
        print(f"| {cls} {CLASSES[cls]} | " + " | ".join(str(n[k]) for k in cols) + " |")
    print("| all | " + " | ".join(str(totals[k]) for k in cols) + " |")
    print("\n## Cases\n")
    print("| class | case | outcome | exit | first stderr line |")
    print("|---|---|---|---:|---|")
    for c in cases:
        rc = "-" if c.rc is None else str(c.rc)
        print(f"| {c.cls} | {c.name} | {c.outcome} | {rc} | {c.first.replace('|', '/')} |")
    bad = [c for c in cases if c.outcome != "clean"]
    if bad:
        print("\n## Not clean\n")
        for c in bad:
            print(f"### {c.cls} {c.name}: {c.outcome}\n\n{c.detail}\n")
            if c.stderr:
                shown = c.stderr.splitlines()
                if len(shown) > 24:  # a traceback: its start and its end
                    shown = [*shown[:6], f"... ({len(shown) - 18} lines)", *shown[-12:]]
                print("```\n" + "\n".join(shown) + "\n```\n")
    notes = [c for c in cases if c.outcome == "clean" and c.detail]
    if notes:
        print("\n## Notes on clean cases\n")
        for c in notes:
            print(f"- {c.cls} {c.name}: {c.detail}")
    if control_lines:
        print("\n## Controls (untampered inputs through the same harness)\n")
        for line in control_lines:
            print(f"- {line}")
    print(f"\nwall time {wall:.0f} s; work folder {WORK}{' (kept)' if args.keep else ' (removed)'}")
    if not args.keep:
        shutil.rmtree(WORK, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
