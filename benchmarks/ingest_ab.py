"""Ingest of the glove benchmark by two commits of vtdex, alternated in one run: throughput and what
they store.

Each round ingests the same synthetic glove recordings (``vtdata synth``, 640x480 by default) once with
the old commit's code (a git worktree put first on ``PYTHONPATH``) and once with this checkout's, each in
a fresh process, and times the ingest call alone. Reports the median and spread of the speed ratio
new / old, then compares the two stores: image bytes (every shard member), frames and streams values.
A column that is new, or whose type changed in a schema bump, is named rather than compared.

    python benchmarks/ingest_ab.py --old ca49f67 [--sessions 4 --seconds 20 --rounds 5]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._common import spread  # noqa: E402

TIMED = """
import json, sys, time
from pathlib import Path
import vtdata
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest
t0 = time.perf_counter()
report = ingest([Path(sys.argv[1])], Path(sys.argv[2]), IngestOptions(image_size=int(sys.argv[3])), progress=False)
print(json.dumps({"s": time.perf_counter() - t0, "failed": report.failed, "code": vtdata.__file__}))
"""


def timed(code_root: Path, rec: Path, store: Path, image_size: int) -> float:
    env = {"PYTHONPATH": str(code_root), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1", "HOME": str(Path.home())}
    out = subprocess.run([sys.executable, "-c", TIMED, str(rec), str(store), str(image_size)], check=True,
                         capture_output=True, text=True, env=env, cwd=code_root).stdout
    doc = json.loads(out.strip().splitlines()[-1])
    if not doc["code"].startswith(str(code_root)) or doc["failed"]:
        raise RuntimeError(f"the run did not use {code_root} or failed: {doc}")
    return doc["s"]


def members(store: Path) -> dict[str, bytes]:
    out = {}
    for shard in sorted((store / "shards").glob("*.tar")):
        with tarfile.open(shard) as tar:
            for m in tar:
                out[m.name] = tar.extractfile(m).read()
    return out


def table(store: Path, kind: str):
    import pyarrow as pa
    import pyarrow.parquet as pq

    parts = [pq.read_table(p) for p in sorted((store / "tables" / kind).glob("*.parquet"))]
    return pa.concat_tables(parts, promote_options="permissive") if parts else None


def compare(old: Path, new: Path) -> list[str]:
    lines = []
    a, b = members(old), members(new)
    lines.append(f"shard members: {len(a)} old, {len(b)} new, {'all bytes equal' if a == b else 'DIFFER'}")
    for kind in ("frames", "streams"):
        ta, tb = table(old, kind), table(new, kind)
        same, other, added = [], [], [c for c in tb.column_names if c not in ta.column_names]
        for c in ta.column_names:
            (same if ta[c].to_pylist() == tb[c].to_pylist() else other).append(c)
        typed = [c for c in ta.column_names if ta.schema.field(c).type != tb.schema.field(c).type]
        lines.append(f"{kind}: {ta.num_rows} rows old, {tb.num_rows} new; values equal in {len(same)} columns"
                     f"{'; DIFFER in ' + ', '.join(other) if other else ''}{'; new columns ' + ', '.join(added) if added else ''}"
                     f"{'; type changed (values compared) ' + ', '.join(typed) if typed else ''}")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", required=True, help="the commit to compare with")
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=20)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-ab-"))
    old_tree = work / "old"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(old_tree), args.old], check=True)
    try:
        rec = work / "rec"
        subprocess.run([sys.executable, "-m", "vtdata.cli", "synth", "--sessions", str(args.sessions), "--seconds",
                        str(args.seconds), "--size", args.size, "--seed", "0", "--no-segmentation", "--out", str(rec)],
                       check=True, stdout=subprocess.DEVNULL)
        t_old, t_new = [], []
        for k in range(args.rounds):
            for name, tree, times in (("old", old_tree, t_old), ("new", ROOT, t_new)):
                store = work / f"{name}{k}"
                times.append(timed(tree, rec, store, args.image_size))
                if k < args.rounds - 1:
                    shutil.rmtree(store)
        ratio = [o / n for o, n in zip(t_old, t_new)]  # speed new / old
        frames = sum(1 for _ in (work / f"new{args.rounds - 1}" / "shards").glob("*.tar"))
        print(f"ingest of {args.sessions} x {args.seconds:g} s at {args.size} -> {args.image_size} px, {args.rounds} "
              f"alternated rounds ({frames} shards):")
        print(f"  old {args.old}: {spread(t_old)} s; new: {spread(t_new)} s; speed new / old {spread(ratio)}")
        for line in compare(work / f"old{args.rounds - 1}", work / f"new{args.rounds - 1}"):
            print("  " + line)
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old_tree)], check=False)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
