"""Past one machine, measured on this one: the loader from a local S3 endpoint against local disk, Ray
ingest against ``--workers``, and the per-session costs that docs/scale.md projects to paper scale.

1. Loader: one epoch of the train split (image + tactile, ``--num-workers`` loader workers) from the
   store on a moto S3 server on loopback (cold cache every round: every shard is fetched) and from the
   same store in a local folder, alternated, ``--rounds`` rounds. The server shares this machine's
   cores (and is a Python server, far slower than real object storage): its own CPU time per round is
   reported next to the ratio. Goal on real object storage: >= 0.8 x local.
2. Ingest: ``vtdata ingest --ray --workers 2`` (a local 2-CPU Ray cluster, started by each run) against
   ``vtdata ingest --workers 2``, alternated, from the same recordings into fresh local folders.
3. Costs per recorded second (ingest CPU seconds, store bytes, epoch read seconds), as JSON for the
   projection.

    python benchmarks/remote.py [--sessions 12 --seconds 6 --rounds 5] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import psutil  # noqa: E402

from benchmarks._common import BIN, spread  # noqa: E402
from benchmarks._s3server import S3Server  # noqa: E402
from vtdata.jsonio import write_json  # noqa: E402


def run(*args, env=None) -> float:
    """Wall seconds of a vtdata command (checked)."""
    t0 = time.perf_counter()
    subprocess.run([str(BIN / "vtdata"), *map(str, args)], check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, env={**os.environ, **(env or {})})
    return time.perf_counter() - t0


def epoch(store: str, num_workers: int, cache: Path | None) -> tuple[float, int]:
    """Seconds and frames of one epoch of the train split, in a fresh process (cold page cache aside)."""
    code = ("import sys, time, vtdata\n"
            "if __name__ == '__main__':\n"
            "    t0 = time.perf_counter()\n"
            f"    n = sum(len(b['tactile']) for b in vtdata.open({store!r}).torch(fields=('image', 'tactile'), "
            f"batch_size=32, num_workers={num_workers}))\n"
            "    print(time.perf_counter() - t0, n)\n")
    env = dict(os.environ)
    if cache is not None:
        shutil.rmtree(cache, ignore_errors=True)
        env["VTDATA_CACHE"] = str(cache)
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, env=env).stdout.split()
    return float(out[0]), int(out[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=12)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--image-size", type=int, default=112)
    ap.add_argument("--shard-mb", type=float, default=4.0)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--num-workers", type=int, default=0, help="loader workers (0: in the timed process, no worker start-up in the time)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-remote-"))
    server = S3Server()
    os.environ.update(server.env())
    result: dict = {"sessions": args.sessions, "seconds_each": args.seconds, "image_size": args.image_size}
    try:
        rec = work / "rec"
        run("synth", "--sessions", args.sessions, "--seconds", args.seconds, "--size", "320x240", "--seed", 3,
            "--no-segmentation", "--out", rec)
        opts = ["--image-size", args.image_size, "--shard-mb", args.shard_mb, "--val-fraction", "0", "--no-progress"]
        url = server.bucket("bench") + "/store"
        local = work / "local"
        t_upload = run("ingest", rec, "--out", url, *opts)
        t_local_ingest = run("ingest", rec, "--out", local, *opts)
        store_bytes = sum(p.stat().st_size for p in local.rglob("*") if p.is_file())
        server_proc = psutil.Process(server.proc.pid)

        # 1. loader: S3 vs local, alternated
        s3_t, local_t, server_cpu = [], [], []
        frames = 0
        for _ in range(args.rounds):
            c0 = sum(server_proc.cpu_times()[:2])
            t, frames = epoch(url, args.num_workers, work / "cache")
            server_cpu.append((sum(server_proc.cpu_times()[:2]) - c0) / t)
            s3_t.append(t)
            local_t.append(epoch(str(local), args.num_workers, None)[0])
        ratios = [lt / st for lt, st in zip(local_t, s3_t)]  # throughput S3 / local
        result["loader"] = {"frames": frames, "s3_s": s3_t, "local_s": local_t, "ratio_s3_over_local": ratios,
                            "server_cpu_share": server_cpu, "num_workers": args.num_workers}
        print(f"loader, {frames} frames, {args.num_workers} worker(s): S3 {spread(s3_t)} s, local {spread(local_t)} s")
        print(f"  throughput S3 / local: {spread(ratios)}; the S3 server's CPU per second of the S3 epoch: "
              f"{spread(server_cpu)} cores")

        # 2. ingest: --ray --workers 2 vs --workers 2, alternated
        ray_t, pool_t = [], []
        for k in range(args.rounds):
            ray_t.append(run("ingest", rec, "--out", work / f"ray{k}", *opts, "--ray", "--workers", 2))
            pool_t.append(run("ingest", rec, "--out", work / f"pool{k}", *opts, "--workers", 2))
            shutil.rmtree(work / f"ray{k}")
            shutil.rmtree(work / f"pool{k}")
        speed = [p / r for p, r in zip(pool_t, ray_t)]
        result["ingest"] = {"ray_s": ray_t, "workers2_s": pool_t, "speed_ray_over_workers2": speed}
        print(f"ingest {args.sessions} sessions: --ray --workers 2 {spread(ray_t)} s, --workers 2 {spread(pool_t)} s")
        print(f"  speed --ray / --workers 2: {spread(speed)}")

        # 3. per recorded second
        recorded = args.sessions * args.seconds
        result["per_recorded_second"] = {
            "ingest_s_one_process": t_local_ingest / recorded, "ingest_to_s3_s": t_upload / recorded,
            "store_bytes": store_bytes / recorded, "epoch_read_s_local": statistics.median(local_t) / recorded,
            "epoch_read_s_s3": statistics.median(s3_t) / recorded}
        print("per recorded second:", json.dumps({k: round(v, 4) for k, v in result["per_recorded_second"].items()}))
    finally:
        server.stop()
        shutil.rmtree(work, ignore_errors=True)
    if args.json:
        write_json(args.json, result, strict=False)


if __name__ == "__main__":
    main()
