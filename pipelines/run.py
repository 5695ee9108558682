"""Run an end-to-end pipeline config: a list of vtdex CLI steps with ``{variables}``.

    python pipelines/run.py pipelines/quickstart.toml [--set out=DIR] [--from STEP] [--dry-run]

Each step is one ``vtdata`` / ``vtmae`` / ``vtpolicy`` command, run in order, each in its own process. The
run stops at the first failing step, says which, and exits non-zero; what earlier steps wrote stays
(ingest skips sessions already stored, training resumes with ``--resume``), so ``--from STEP``
continues a run.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ENTRY = {"vtdata": "vtdata.cli", "vtmae": "vtmae.cli", "vtpolicy": "vtpolicy.cli"}


def load(path: Path, overrides: list[str]) -> dict:
    with open(path, "rb") as fh:
        cfg = tomllib.load(fh)
    variables = dict(cfg.get("vars", {}))
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected NAME=VALUE")
        variables[key] = value
    steps = []
    for i, step in enumerate(cfg.get("steps", [])):
        if "name" not in step or "run" not in step or step["run"][0] not in ENTRY:
            raise SystemExit(f"{path}: step {i} needs a name and a run list starting with one of {', '.join(ENTRY)}")
        try:
            argv = [str(a).format(**variables) for a in step["run"]]
        except KeyError as exc:
            raise SystemExit(f"{path}: step {step['name']!r} uses an undefined variable {exc}") from None
        steps.append({"name": step["name"], "argv": argv, "about": step.get("about", "")})
    return {"name": cfg.get("name", path.stem), "description": cfg.get("description", ""), "steps": steps}


def run_step(argv: list[str]) -> int:
    """One step in its own process: a crash stays in its step, and no OpenGL context or thread pool of
    one step (MuJoCo rendering, OpenCV, torch) is inherited by the next one's data-loader workers."""
    return subprocess.run([sys.executable, "-m", ENTRY[argv[0]], *argv[1:]]).returncode


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", type=Path)
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="override a variable")
    p.add_argument("--from", dest="start", help="start at this step (earlier outputs are reused)")
    p.add_argument("--dry-run", action="store_true", help="print the commands only")
    args = p.parse_args(argv)
    cfg = load(args.config, args.set)
    steps = cfg["steps"]
    if args.start:
        names = [s["name"] for s in steps]
        if args.start not in names:
            raise SystemExit(f"--from {args.start!r}: no such step; steps: {', '.join(names)}")
        steps = steps[names.index(args.start):]
    print(f"pipeline {cfg['name']}: {cfg['description']}", flush=True)
    t0 = time.perf_counter()
    for k, step in enumerate(steps, 1):
        print(f"\n[{k}/{len(steps)}] {step['name']}: {' '.join(step['argv'])}", flush=True)
        if args.dry_run:
            continue
        t = time.perf_counter()
        rc = run_step(step["argv"])
        if rc != 0:
            print(f"\npipeline {cfg['name']}: step {step['name']!r} failed (exit {rc}); earlier outputs are kept. "
                  f"Fix it and continue with --from {step['name']}", file=sys.stderr)
            return rc
        print(f"[{k}/{len(steps)}] {step['name']} done in {time.perf_counter() - t:.1f} s", flush=True)
    print(f"\npipeline {cfg['name']} finished in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
