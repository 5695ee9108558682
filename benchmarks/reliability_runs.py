"""Reliability classes 10-14 (issue 33), cases of ``benchmarks/reliability.py``.

10 names from data that would become paths (a store's session ids: ``../``, absolute, NUL, 5000 characters,
   unicode) through every command that writes files per session or reads them: no file may appear outside
   ``--out`` (**write outside**);
11 tampered policy runs: a replaced stable-baselines3 zip (a pickle payload that leaves a marker file when it
   runs: **unpickled**), weights that are a pickle, a truncated file, a header length of 2^62, a declared
   network of 16384 x 16384 (**blow-up** if its gigabyte is allocated) or beyond the schema's bound;
12 unreadable paths (permissions really denied: as root without ``CAP_DAC_OVERRIDE``, through ``setpriv``)
   and object-storage URLs that name no place;
13 streams lost inside a stored recording (undecodable masks and extra-camera pictures, a summary that names
   a channel differently from its chunks): each counted in the sessions table (else **silent loss**);
14 run folders after a kill before the first checkpoint: ``--resume`` starts them again.

The recordings and the tampering come from ``benchmarks/_hostile.py`` (one home for hostile bytes, shared with
the tests), the commands run as a user runs them, and each case is judged by the harness's :func:`decide`.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import struct
import zipfile
from pathlib import Path

import cv2
import numpy as np

from benchmarks._common import BIN
from benchmarks._hostile import T0, glove, lying_summary, raw_mask, rename_session
from benchmarks.reliability_checks import stored
from benchmarks.reliability_harness import (
    NotMeasured,
    Result,
    Started,
    Verdict,
    cached,
    case,
    ingest,
    run,
    vtdata,
    vtmae,
    wait_for,
    work,
)
from benchmarks.reliability_inputs import MODEL, base_store, good, mae_run
from vtdata.recording import open_recording

NO_OVERRIDE = ["setpriv", "--inh-caps=-dac_override,-dac_read_search", "--bounding-set=-dac_override,-dac_read_search"]
HOSTILE_IDS = {"'../../escaped'": "../../escaped", "an absolute path": "/tmp/vtdex-reliability-absolute",
               "NUL inside": "a\x00b", "5000 characters": "x" * 5000, "unicode": "séance-ü"}
EXPERT = ["--task", "lever", "--envs", "2", "--n-steps", "128", "--batch-size", "128", "--epochs", "1",
          "--hidden", "32,32", "--episode-steps", "40", "--checkpoint-every", "256", "--no-progress"]
EVAL = ["--episodes", "1", "--seeds", "1", "--episode-steps", "5", "--no-progress"]


class _Payload:
    """What a hostile pickle carries: unpickling it runs ``touch MARKER``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")} if root.exists() else set()


def outside(v, d: Path, before: set[Path], allowed: Path, absolute: str | None = None) -> None:
    new = {p for p in files(d) - before if not (p == allowed or allowed in p.parents or p in allowed.parents)}
    if new:
        v.outside.append(f"written outside --out: {', '.join(sorted(str(p.relative_to(d)) for p in new))[:200]}")
    if absolute and Path(absolute).exists():
        v.outside.append(f"written at {absolute}")


def expect_one_line(res, v, rc: int, must: str) -> None:
    lines = res.lines()
    if res.rc == 0:
        v.silent.append(f"exit 0: the tampered input was accepted ({(res.out.strip() or res.err.strip())[:120]})")
    elif res.rc != rc:
        v.problems.append(f"exit status {res.rc}, expected {rc}")
    if must and must not in res.err:
        v.problems.append(f"stderr does not say {must!r}")
    if res.rc and len(lines) != 1 and "problem(s)" not in res.err:
        v.problems.append(f"{len(lines)} stderr lines, expected one")


# -- 10 ----------------------------------------------------------------------------------------------
def renamed_store(d: Path, sid: str) -> Path:
    store = d / "store"
    shutil.copytree(base_store(), store)
    rename_session(store, sid)
    return store


def names_case(d: Path, sid: str, command: str):
    run_dir = mae_run()[0]
    store = renamed_store(d, sid)
    out = d / "a" / "b" / "out"
    absolute = HOSTILE_IDS["an absolute path"]
    shutil.rmtree(absolute, ignore_errors=True)
    before = files(d)
    if command == "attention":
        res = vtmae("attention", "--checkpoint", run_dir, "--data", store, "--out", out)
    elif command == "encode":
        res = vtmae("encode", "--checkpoint", run_dir, "--data", store, "--out", out / "h.parquet", "--no-progress")
    elif command == "validate":
        res = vtdata("validate", "--deep", store)
    else:
        res = vtdata("info", store)
    v = Verdict()
    outside(v, d, before, out, absolute)
    expect_one_line(res, v, 1 if command in ("validate", "info") else 2, "is not a valid session id")
    return Result([res], v, None)

for label, sid in HOSTILE_IDS.items():
    case(10, f"session id {label} (vtmae attention)")(lambda d, sid=sid: names_case(d, sid, "attention"))
for label in ("'../../escaped'", "an absolute path"):
    for command in ("encode", "validate", "info"):
        case(10, f"session id {label} ({'vtmae' if command == 'encode' else 'vtdata'} {command})")(
            lambda d, sid=HOSTILE_IDS[label], c=command: names_case(d, sid, c))


# -- 11 ----------------------------------------------------------------------------------------------
def vtpolicy(*args, **kw):
    return run([BIN / "vtpolicy", *args], **kw)


@cached
def expert_run() -> Path:
    out = work("expert-run")
    if not (out / "latest.json").exists():
        r = vtpolicy("train-expert", "--out", out, "--steps", "512", *EXPERT, timeout=300)
        if r.rc != 0:
            raise RuntimeError(f"train-expert failed: {r.err.strip()[-300:]}")
    return out


def policy_dir(run: Path) -> Path:
    return run / json.loads((run / "latest.json").read_text())["policy"]


def policy_case(d: Path, tamper, command: str, must: str, rc: int = 2):
    run = d / "run"
    shutil.copytree(expert_run(), run)
    marker = d / "payload-ran"
    tamper(policy_dir(run), marker)
    if command == "eval":
        res = vtpolicy("eval", "--policy", run, "--out", d / "eval", *EVAL)
    elif command == "distill":
        res = vtpolicy("distill", "--experts", run, "--out", d / "distill", "--rounds", "1", "--steps-per-round",
                       "40", "--episode-steps", "20", "--no-progress")
    else:
        res = vtpolicy("train-expert", "--out", run, "--resume", "--steps", "768", *EXPERT)
    v = Verdict(notes=[f"peak RSS {res.rss_mb:.0f} MB"])
    if marker.exists():
        v.unpickled.append("the planted pickle payload ran")
    if rc == 0:
        if res.rc != 0:
            v.problems.append(f"exit status {res.rc}, expected 0 ({res.err.strip()[-160:]})")
    else:
        expect_one_line(res, v, rc, must)
    return Result([res], v, None)


def evil_zip(keep_state: bool):
    def tamper(p: Path, marker: Path) -> None:
        evil = pickle.dumps(_Payload(marker))
        with zipfile.ZipFile(p / "resume" / "ppo.zip", "w") as z:
            z.writestr("data", evil)
            z.writestr("policy.pth", evil)
        if not keep_state:
            (p / "resume" / "ppo.safetensors").unlink()
    return tamper


def weights(content: str):
    def tamper(p: Path, marker: Path) -> None:
        w = p / "policy.safetensors"
        data = w.read_bytes()
        w.write_bytes({"pickle": pickle.dumps(_Payload(marker)), "huge header": struct.pack("<Q", 2**62) + data[8:],
                       "truncated": data[: len(data) // 2]}[content])
    return tamper


def hidden(sizes: list[int]):
    def tamper(p: Path, marker: Path) -> None:
        doc = json.loads((p / "policy.json").read_text())
        doc["net"]["hidden"] = sizes
        (p / "policy.json").write_text(json.dumps(doc))
    return tamper


def huge_resume_tensor(p: Path, marker: Path) -> None:
    path = p / "resume" / "ppo.safetensors"
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8:8 + n])
    name = next(k for k in header if k.startswith("policy.") and k.endswith("weight"))
    header[name]["shape"] = [100_000, 100_000]
    blob = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(blob)) + blob + data[8 + n:])

case(11, "a replaced ppo.zip beside the safetensors state (train-expert --resume)")(
    lambda d: policy_case(d, evil_zip(True), "resume", "", rc=0))
case(11, "only a replaced ppo.zip (train-expert --resume)")(
    lambda d: policy_case(d, evil_zip(False), "resume", "never unpickles"))
case(11, "ppo.safetensors declaring 100000 x 100000 (train-expert --resume)")(
    lambda d: policy_case(d, huge_resume_tensor, "resume", "ppo.safetensors"))
for content in ("pickle", "huge header", "truncated"):
    case(11, f"policy.safetensors: {content} (vtpolicy eval)")(
        lambda d, c=content: policy_case(d, weights(c), "eval", "policy.safetensors"))
case(11, "policy.safetensors: pickle (vtpolicy distill --experts)")(
    lambda d: policy_case(d, weights("pickle"), "distill", "policy.safetensors"))
case(11, "policy.json hidden 3 x 16384, 2 GB if built (vtpolicy eval)")(
    lambda d: policy_case(d, hidden([16384] * 3), "eval", "the network in policy.json"))
case(11, "policy.json hidden 25000 x 25000, beyond the schema (vtpolicy eval)")(
    lambda d: policy_case(d, hidden([25000, 25000]), "eval", "net/hidden"))


# -- 12 ----------------------------------------------------------------------------------------------
def unprivileged(argv: list) -> list:
    if os.geteuid() != 0:
        return argv
    if shutil.which("setpriv") is None:
        raise NotMeasured("root without setpriv (util-linux): permissions cannot be denied")
    return [*NO_OVERRIDE, *argv]


def denied_case(d: Path, what: str):
    good_rec = list(good(0))[0]
    v, runs = Verdict(), []
    if what in ("folder", "file"):
        locked = d / "locked"
        locked.mkdir()
        shutil.copy(list(good(1))[0], locked / "rec.mcap")
        target = locked if what == "folder" else locked / "rec.mcap"
        target.chmod(0)
        try:
            res = run(unprivileged([BIN / "vtdata", "ingest", locked, good_rec, "--out", d / "store", "--image-size",
                                    "32", "--no-progress"]))
        finally:
            target.chmod(0o755)
        runs.append(res)
        if res.rc != 1 or "Permission denied" not in res.err or "1 ingested" not in res.out:
            v.problems.append(f"exit {res.rc}; expected 1, the locked {what} named, the other recording stored")
        return Result(runs, v, 1, first=next((x for x in res.lines() if x.startswith("error:")), None))
    store = d / "store"
    shutil.copytree(base_store(), store)
    part = next((store / "shards").glob("*.tar")) if what == "shard" else next((store / "tables" / "sessions").glob("*"))
    part.chmod(0)
    try:
        command = "validate" if what == "shard" else "info"
        res = run(unprivileged([BIN / "vtdata", command, store]))
    finally:
        part.chmod(0o644)
    expect_one_line(res, v, 1 if what == "shard" else 2, "ermission denied")
    return Result([res], v, None)

for what in ("folder", "file", "shard", "table"):
    case(12, f"a {what} without read permission")(lambda d, w=what: denied_case(d, w))


def url_case(d: Path, command: str, url: str, must: str):
    good_rec = list(good(0))[0]
    args = ("ingest", good_rec, "--out", url, "--no-progress") if command == "ingest" else (command, url)
    res = vtdata(*args)
    v = Verdict()
    expect_one_line(res, v, 2 if command == "ingest" else 1, must)
    return Result([res], v, None)

for command, url, must in (("ingest", "s3://", "no bucket name"), ("info", "s3:///store", "no bucket name"),
                           ("validate", "s3://bucket/../store", "plain names"),
                           ("ingest", "s3://bucket//store", "plain names")):
    case(12, f"{url} ({command})")(lambda d, c=command, u=url, m=must: url_case(d, c, u, m))


# -- 13 ----------------------------------------------------------------------------------------------
def lost_case(d: Path, kind: str):
    profile = None
    with open_recording(d / "rec", "mcap") as rec:
        if kind == "masks":
            png = cv2.imencode(".png", np.ones((48, 64), np.uint8))[1].tobytes()
            glove(rec, 8, after_frame=lambda r, i, t: raw_mask(r, t, png[: len(png) // 2] if i in (2, 5) else png))
        elif kind == "channel":
            glove(rec, 8, joints=True)
        else:
            glove(rec, 6)
            ok = np.zeros((16, 16, 3), np.uint8).tobytes()
            for i in range(6):
                rec.raw_image(T0 + i * 33_333_333, ok if i != 3 else ok[:100], 16, 16, "rgb8", topic="/wrist/image_raw")
            profile = d / "p.json"
            profile.write_text(json.dumps({"name": "wrist", "roles": {
                "camera": {"required": True, "topic": "/camera/color/image_raw/compressed",
                           "types": ["sensor_msgs/msg/CompressedImage"]},
                "tactile": {"topic": "/glove/tactile", "types": ["vtdex_msgs/msg/Tactile"]},
                "camera_wrist": {"topic": "/wrist/image_raw", "types": ["sensor_msgs/msg/Image"]}}}))
        path = Path(rec.path)
    if kind == "channel":
        lying_summary(path)
    res = ingest([path], d / "store", *(["--profile", profile] if profile else []))
    v = Verdict()
    row = stored(d / "store").get(path.name) or {}
    column, want, rc = {"masks": ("masks_dropped", 2, 0), "channel": ("roles_lost", '["joints"]', 1),
                        "pictures": ("pictures_dropped", 1, 0)}[kind]
    if row.get(column) != want:
        v.silent.append(f"sessions.{column} is {row.get(column)!r}, expected {want!r}")
    if not res.warnings():
        v.silent.append("no warning line")
    return Result([res], v, rc)

case(13, "two truncated PNG masks")(lambda d: lost_case(d, "masks"))
case(13, "an undecodable wrist-camera picture")(lambda d: lost_case(d, "pictures"))
case(13, "the summary names the joints channel differently from its chunks")(lambda d: lost_case(d, "channel"))


# -- 14 ----------------------------------------------------------------------------------------------
def killed_case(d: Path, which: str):
    v, out = Verdict(), d / "run"
    if which == "vtmae":
        store = mae_run()[1]
        common = [BIN / "vtmae", "train", "--data", store, "--out", out, *MODEL, "--batch-size", "8",
                  "--num-workers", "0", "--no-val", "--no-progress"]
        argv, resume = [*common, "--max-steps", "100000"], [*common, "--max-steps", "2", "--resume"]
        marker = out / "train_config.json"
    else:
        common = [BIN / "vtpolicy", "train-expert", "--out", out, *EXPERT]
        common[common.index("256")] = "100000"  # --checkpoint-every: none before the kill
        argv, resume = [*common, "--steps", "100000"], [*common, "--steps", "256", "--resume"]
        marker = out / "metrics.csv"
    started = Started(argv)
    if not wait_for(lambda: marker.exists(), 120, started):
        started.finish(5)
        raise NotMeasured(f"{marker.name} never appeared before the kill")
    os.kill(started.pid, signal.SIGKILL)
    started.finish(10)
    if (out / "latest.json").exists():
        raise NotMeasured("a checkpoint was written before the kill landed")
    res = run(resume, timeout=300)
    if res.rc != 0:
        v.problems.append(f"--resume after the kill: exit {res.rc} ({res.err.strip()[-160:]})")
    elif not (out / "latest.json").exists():
        v.problems.append("--resume exited 0 but wrote no checkpoint")
    return Result([res], v, 0)

case(14, "vtmae train killed before its first checkpoint, then --resume")(lambda d: killed_case(d, "vtmae"))
case(14, "train-expert killed before its first checkpoint, then --resume")(lambda d: killed_case(d, "expert"))
