"""Ingest throughput against the floor in the same run, parallel speed-up, and peak memory.

Floor: the minimum work for the same frames in a tight loop: read every message the store needs once
(camera, tactile and joint messages, decoded by the same readers), decode each JPEG, resize and
re-encode it. (Any ingest must deserialise every tactile and joint message once; a camera-only floor
is reported as well.) Targets: ingest (1 worker) >= 0.85 x floor; --workers 2 on >= 4 sessions
>= 1.6 x one worker; peak RSS of a 30-minute session (54k frames, 360k tactile samples) <= 1 GB and
about the same as a 5-minute one (the ingest streams; it never holds a session's images).

    python benchmarks/ingest.py [--sessions 4 --seconds 20 --size 640x480] [--memory] [--long-minutes 30]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2

from vtdata.images import ImageFitter
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest
from vtdata.profiles import detect
from vtdata.readers import find_sources, open_source


def synth(out: Path, sessions: int, seconds: float, size: str, seed: int = 0) -> Path:
    if not (out / "done.json").exists():
        subprocess.run([sys.executable, "-m", "vtdata.cli", "synth", "--sessions", str(sessions), "--seconds",
                        str(seconds), "--size", size, "--seed", str(seed), "--out", str(out), "--no-segmentation"],
                       check=True, stdout=subprocess.DEVNULL)
        (out / "done.json").write_text("{}")
    return out


def floor(src: Path, image_size: int, roles_read: tuple[str, ...] = ("camera", "tactile", "joints")) -> tuple[float, int]:
    """Frames/s of one read of the needed messages + decode + center-crop + resize + encode, nothing else."""
    t0, n = time.perf_counter(), 0
    for path in find_sources([src]):
        source = open_source(path)
        roles = detect(source.topics)
        fitter = ImageFitter(image_size, "center")  # the same decode-to-size the ingest uses
        for rec in source.read({r: roles[r] for r in roles_read if r in roles}):
            if rec.role == "camera":
                cv2.imencode(".jpg", fitter(rec.payload), [cv2.IMWRITE_JPEG_QUALITY, 90])
                n += 1
    return n / (time.perf_counter() - t0), n


def timed_ingest(src: Path, workers: int, image_size: int) -> tuple[float, int]:
    store = Path(tempfile.mkdtemp(prefix="bench-store-"))
    try:
        t0 = time.perf_counter()
        report = ingest([src], store / "s", IngestOptions(image_size=image_size), workers=workers, progress=False)
        dt = time.perf_counter() - t0
        frames = sum(o.frames for o in report.outcomes)
        return frames / dt, frames
    finally:
        shutil.rmtree(store, ignore_errors=True)


def peak_rss_mb(src: Path, image_size: int) -> float:
    """Peak RSS of a separate `vtdata ingest` process (children's maxrss, in MB)."""
    store = Path(tempfile.mkdtemp(prefix="bench-mem-"))
    code = ("import resource, sys; from vtdata.cli import main; rc = main(sys.argv[1:]); "
            "print('MAXRSS', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); sys.exit(rc)")
    try:
        res = subprocess.run([sys.executable, "-c", code, "ingest", str(src), "--out", str(store / "s"), "--image-size",
                              str(image_size), "--no-progress"], capture_output=True, text=True, check=True)
        line = next(ln for ln in res.stdout.splitlines() if ln.startswith("MAXRSS"))
        return int(line.split()[1]) / 1024
    finally:
        shutil.rmtree(store, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sessions", type=int, default=4)
    p.add_argument("--seconds", type=float, default=20)
    p.add_argument("--size", default="640x480")
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--rounds", type=int, default=5, help="floor / 1 worker / 2 workers rounds, alternated; the median "
                   "ratio and the spread (min-max) over the rounds are reported (an odd number: the median is a round)")
    p.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "vtdex-bench")
    p.add_argument("--memory", action="store_true", help="also measure peak RSS for a long and a 5-minute session")
    p.add_argument("--long-minutes", type=float, default=30)
    p.add_argument("--memory-size", default="160x120", help="frame size of the long sessions (synth time)")
    args = p.parse_args(argv)
    if args.rounds < 1:
        p.error("--rounds must be >= 1")

    src = synth(args.cache / f"thr-{args.sessions}x{args.seconds}-{args.size}", args.sessions, args.seconds, args.size)
    warm = synth(args.cache / "warm-1x2-160x120", 1, 2, "160x120", seed=3)
    floor(warm, args.image_size)
    timed_ingest(warm, 1, args.image_size)  # imports, fork server and first-use set-up: once per process, not per frame
    timed_ingest(warm, 2, args.image_size)
    rounds = []
    for _ in range(args.rounds):  # alternated, so drift in the machine's speed hits every side alike
        floor_fps, n = floor(src, args.image_size)
        camera_fps, _ = floor(src, args.image_size, ("camera",))
        one_fps, n1 = timed_ingest(src, 1, args.image_size)
        two_fps, n2 = timed_ingest(src, 2, args.image_size)
        rounds.append({"floor_fps": round(floor_fps, 1), "camera_only_floor_fps": round(camera_fps, 1),
                       "ratio_1w_vs_camera_only_floor": round(one_fps / camera_fps, 3), "ingest_1w_fps": round(one_fps, 1), "ingest_2w_fps": round(two_fps, 1),
                       "ratio_1w_vs_floor": round(one_fps / floor_fps, 3), "ratio_2w_vs_1w": round(two_fps / one_fps, 3)})
    out = {"frames": n, "rounds": rounds}
    for key in ("ratio_1w_vs_floor", "ratio_2w_vs_1w"):
        values = [r[key] for r in rounds]
        out[key] = round(statistics.median(values), 3)
        out[f"{key}_range"] = [min(values), max(values)]
    print(f"frames {n} (ingested {n1}, {n2}); per round: " + "; ".join(
        f"floor {r['floor_fps']} fps, 1 worker {r['ingest_1w_fps']} ({r['ratio_1w_vs_floor']} x floor), "
        f"2 workers {r['ingest_2w_fps']} ({r['ratio_2w_vs_1w']} x 1 worker)" for r in rounds))

    def spread(key: str) -> str:
        low, high = out[f"{key}_range"]
        return f"{out[key]} (range {low}-{high})"

    print(f"median of {len(rounds)} rounds: 1 worker {spread('ratio_1w_vs_floor')} x floor (target >= 0.85); "
          f"2 workers {spread('ratio_2w_vs_1w')} x 1 worker (target >= 1.6)")
    if args.memory:
        for minutes in (5, args.long_minutes):
            msrc = synth(args.cache / f"mem-{minutes}min-{args.memory_size}", 1, minutes * 60, args.memory_size, seed=9)
            rss = peak_rss_mb(msrc, args.image_size)
            out[f"peak_rss_mb_{minutes:g}min"] = round(rss, 1)
            print(f"peak RSS, {minutes:g}-minute session: {rss:.0f} MB (target <= 1024)")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
