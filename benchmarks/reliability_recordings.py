"""Reliability classes 1, 3 and 4: what a recording holds. 1 session info of the wrong shape (each such
recording fails alone, the good ones beside it are stored, a rerun stores nothing twice); 3 camera stamps
(zero, equal, reversed, stepping back, jumping ahead: every frame stored or counted, stored times strictly
increasing); 4 hostile sizes (image headers declaring huge frames, a billion-laughs ``metadata.yaml``,
VTDexManip pickles and PNGs far larger than their frames: refused by name before anything is decoded).
"""

from __future__ import annotations

import json
import pickle
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from benchmarks._hostile import FRAME_NS, LAUGHS, T0, claiming, frames_recording, jpeg_noise
from benchmarks.reliability_checks import check_ingest, counted, frame_stamps, sessions, stored, validated
from benchmarks.reliability_harness import NotMeasured, Result, Verdict, case, ingest, vtdata
from benchmarks.reliability_inputs import NO_INFO, good, jpeg_level, meta_recording, png_zeros, tactile_around
from vtdata.recording import open_recording
from vtdata.synth import SynthConfig, synth_session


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
