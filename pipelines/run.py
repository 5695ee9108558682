"""Run an end-to-end pipeline config: a list of vtdex CLI steps with ``{variables}``.

    python pipelines/run.py pipelines/quickstart.toml [--set out=DIR] [--only STEP] [--from STEP]
                            [--force STEP]... [--dry-run]

Each step is one ``vtdata`` / ``vtmae`` / ``vtpolicy`` command (or ``python`` with a script or ``-c``), run
in order, each in its own process. The run stops at the first failing step, says which, and exits non-zero.

Running a config again is cheap and destroys nothing: steps that are done are skipped, and the log says for
every step whether it runs or is skipped, and why. A step is done when
  - this runner recorded that it finished (exit 0) with the same command line (the records: the config's
    ``state`` path, by default ``{out}/pipeline-NAME.json``, NAME the config's name; a config without an
    ``out`` variable or a ``state`` keeps none, and its steps always run), and
  - its outputs are still in place: the step's ``outputs = [...]`` in the config, by default the value of
    its ``--out``. A store (manifest.json) must hold every file its manifest lists, at the listed size
    (``vtdata validate`` checks their checksums too); a run folder (latest.json) the checkpoint or policy
    latest.json names; any other folder must not be empty; a file must exist.
  A step without outputs (``vtdata validate``, ``vtdata info``: it checks or reports) is done when it
  finished before and no step with outputs before it ran in this invocation.
A step that is not done runs as written; if it would continue a started training run (``vtmae train``,
``vtpolicy train-expert`` into a folder with latest.json, the command having neither --resume nor
--overwrite), it gets --resume: an interrupted run continues. (``vtdata ingest`` skips the sessions it
stored, ``vtpolicy distill`` reuses its finished rounds.) A step that runs loses its record until it
finishes again.

  --only STEP   run just this step (repeatable), even if it is done (then as written).
  --from STEP   leave out the steps before STEP; run STEP even if it is done, later steps as usual.
  --force STEP  run this step even if it is done (repeatable), from scratch where its command can:
                ``vtdata ingest`` gets --force (the store is moved aside to STORE.bak-N first), ``vtmae
                train``, ``vtpolicy train-expert`` and ``vtpolicy distill`` get --overwrite (each replaces
                only a run of its own kind). Other commands run as written (they rewrite their outputs).
  --dry-run     say what would run or be skipped, and the commands; run nothing, record nothing.

A config's ``[[results]]`` (``path``, ``about``) are listed at the end: where its pictures and tables are.

The runner does not know which step reads which: a step skipped after an earlier one ran again may hold
outputs made from the old ones. The log notes it; --force that step as well.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from vtdata import latest
from vtdata.jsonio import write_json
from vtdata.latest import LATEST

ENTRY = {"vtdata": "vtdata.cli", "vtmae": "vtmae.cli", "vtpolicy": "vtpolicy.cli", "python": None}
REDO = {("vtdata", "ingest"): "--force", ("vtmae", "train"): "--overwrite",
        ("vtpolicy", "train-expert"): "--overwrite", ("vtpolicy", "distill"): "--overwrite"}
"""What --force adds to a command so that it starts afresh instead of appending or refusing."""
RESUME = {("vtmae", "train"): "--resume", ("vtpolicy", "train-expert"): "--resume"}
"""What continues a started run of these commands (one whose folder has latest.json)."""


@dataclass
class Step:
    name: str
    argv: list[str]
    outputs: list[Path]
    about: str = ""

    @property
    def tool(self) -> tuple[str, str]:
        return self.argv[0], self.argv[1] if len(self.argv) > 1 else ""


def _flag_value(argv: list[str], flag: str) -> str | None:
    for i, a in enumerate(argv):
        if a == flag and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith(flag + "="):
            return a[len(flag) + 1:]
    return None


def load(path: Path, overrides: list[str]) -> dict:
    with open(path, "rb") as fh:
        cfg = tomllib.load(fh)
    variables = dict(cfg.get("vars", {}))
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected NAME=VALUE")
        variables[key] = value

    def fill(text: str, what: str) -> str:
        try:
            return str(text).format(**variables)
        except KeyError as exc:
            raise SystemExit(f"{path}: {what} uses an undefined variable {exc}") from None

    steps, names = [], set()
    for i, step in enumerate(cfg.get("steps", [])):
        if "name" not in step or not step.get("run") or step["run"][0] not in ENTRY:
            raise SystemExit(f"{path}: step {i} needs a name and a run list starting with one of {', '.join(ENTRY)}")
        if step["name"] in names:
            raise SystemExit(f"{path}: two steps are named {step['name']!r}")
        names.add(step["name"])
        argv = [fill(a, f"step {step['name']!r}") for a in step["run"]]
        if "outputs" in step:
            outputs = [Path(fill(o, f"step {step['name']!r}")) for o in step["outputs"]]
        else:
            out = _flag_value(argv, "--out")
            outputs = [Path(out)] if out else []
        steps.append(Step(step["name"], argv, outputs, step.get("about", "")))
    name = cfg.get("name", path.stem)
    if "state" in cfg:
        state = Path(fill(cfg["state"], "state"))
    else:
        state = Path(variables["out"]) / f"pipeline-{name}.json" if "out" in variables else None
    results = [(fill(r["path"], "results"), r.get("about", "")) for r in cfg.get("results", [])]
    return {"name": name, "description": cfg.get("description", ""), "steps": steps, "state": state,
            "results": results}


# -- what is done ------------------------------------------------------------------------------------------
class State:
    """The steps this runner saw finish: ``{"steps": {name: {"argv", "finished", "seconds"}}}`` in one JSON
    file, replaced atomically after every change. Each change is applied to the file as it is then, under
    a lock, so runners of the same config side by side (e.g. ``--only`` lanes over independent steps)
    keep each other's records."""

    def __init__(self, path: Path | None):
        self.path = path
        self.steps = self._read()

    def _read(self) -> dict:
        if self.path is None or not self.path.is_file():
            return {}
        try:
            return dict(json.loads(self.path.read_text(encoding="utf-8"))["steps"])
        except (ValueError, KeyError, TypeError) as exc:
            print(f"warning: {self.path} is unreadable ({exc}); every step counts as not done", file=sys.stderr)
            return {}

    def get(self, name: str) -> dict | None:
        return self.steps.get(name)

    def drop(self, name: str) -> None:
        if name in self.steps:
            self._change(name, None)

    def finished(self, step: Step, seconds: float) -> None:
        self._change(step.name, {"argv": step.argv, "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
                                 "seconds": round(seconds, 1)})

    def _change(self, name: str, record: dict | None) -> None:
        def apply() -> None:
            if record is None:
                self.steps.pop(name, None)
            else:
                self.steps[name] = record

        if self.path is None:
            return apply()
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path.with_name(self.path.name + ".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            self.steps = self._read()
            apply()
            write_json(self.path, {"steps": self.steps}, strict=False, atomic=True)


def output_problem(path: Path) -> str | None:
    """Why ``path`` is not a complete output (None: it is); cheap, reads no data."""
    if not path.exists():
        return f"{path} is missing"
    if not path.is_dir():
        return None
    from vtdata.store.manifest import MANIFEST

    if (path / MANIFEST).is_file():
        return _store_problem(path)
    if (path / LATEST).is_file():
        named = latest.named(path)
        if named is None:
            return f"{path / LATEST} is unreadable"
        if not (path / named).exists():
            return f"{path / LATEST} names {named}, which is missing"
        return None
    if not any(path.iterdir()):
        return f"{path} is empty"
    return None


def _store_problem(root: Path) -> str | None:
    from vtdata.store.manifest import load_manifest  # the one reader of manifests (schema, version)

    try:
        doc = load_manifest(root)
    except Exception as exc:  # noqa: BLE001 (any reason a manifest does not load makes the store incomplete)
        return f"{root}: {str(exc).splitlines()[0]}"
    for entry in doc["tables"] + doc["shards"]:
        f = root / entry["name"]
        if not f.is_file():
            return f"{root}: {entry['name']} is listed in the manifest but missing"
        if f.stat().st_size != entry["bytes"]:
            return f"{root}: {entry['name']} has {f.stat().st_size} bytes, the manifest says {entry['bytes']}"
    return None


@dataclass
class Decision:
    run: bool
    why: str
    argv: list[str] = field(default_factory=list)  # the command to run (the step's, maybe with a flag added)


def decide(step: Step, record: dict | None, tracked: bool, ran_before: list[str], forced: bool,
           chosen: str | None) -> Decision:
    """Run or skip ``step``, and why. ``ran_before``: the steps with outputs that ran earlier in this
    invocation; ``chosen``: "--only" or "--from" when the user named this step there."""
    argv = list(step.argv)
    if forced:
        flag = REDO.get(step.tool)
        if flag and flag not in argv:
            return Decision(True, f"--force: from scratch ({flag})", [*argv, flag])
        return Decision(True, "--force", argv)
    if not tracked:
        why = "this config keeps no record of finished steps (no `out` variable nor `state`)"
    elif record is None:
        why = "no record that it finished"
    elif record.get("argv") != step.argv:
        why = "its command changed since it finished"
    elif problems := [p for o in step.outputs if (p := output_problem(o))]:
        why = problems[0]
    elif not step.outputs and ran_before:
        why = f"it writes nothing and checks what steps before it made; {ran_before[-1]} ran now"
    elif chosen:
        return Decision(True, f"{chosen} {step.name} (it was done; it runs as written)", argv)
    else:
        when = f"done {record.get('finished', '?')} in {record.get('seconds', '?')} s"
        where = f"; {', '.join(map(str, step.outputs))} in place" if step.outputs else ""
        stale = (f" (note: {', '.join(ran_before)} ran now, after it: its outputs may be out of date; "
                 f"--force {step.name} redoes it)") if ran_before and step.outputs else ""
        return Decision(False, when + where + stale)
    if chosen:
        why = f"{chosen} {step.name}; {why}"
    flag = RESUME.get(step.tool)
    out = _flag_value(argv, "--out")
    if flag and out and (Path(out) / LATEST).is_file() and not {"--resume", "--overwrite"} & set(argv):
        return Decision(True, f"{why}; continues the run in {out} ({flag})", [*argv, flag])
    return Decision(True, why, argv)


def run_step(argv: list[str]) -> int:
    """One step in its own process: a crash stays in its step, and no OpenGL context or thread pool of
    one step (MuJoCo rendering, OpenCV, torch) is inherited by the next one's data-loader workers."""
    module = ENTRY[argv[0]]
    cmd = [sys.executable, *argv[1:]] if module is None else [sys.executable, "-m", module, *argv[1:]]
    return subprocess.run(cmd).returncode


def _names(values: list[str], steps: list[Step], flag: str) -> list[str]:
    known = [s.name for s in steps]
    for v in values:
        if v not in known:
            raise SystemExit(f"{flag} {v!r}: no such step; steps: {', '.join(known)}")
    return values


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", type=Path)
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="override a variable")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--only", action="append", default=[], metavar="STEP",
                       help="run just this step, even if done (repeatable)")
    which.add_argument("--from", dest="start", metavar="STEP",
                       help="leave out the steps before STEP; run STEP even if done")
    p.add_argument("--force", action="append", default=[], metavar="STEP",
                   help="run this step even if done, from scratch where its command can (repeatable)")
    p.add_argument("--dry-run", action="store_true", help="say what would run or be skipped; run nothing")
    args = p.parse_args(argv)
    cfg = load(args.config, args.set)
    steps: list[Step] = cfg["steps"]
    only = _names(args.only, steps, "--only")
    forced = _names(args.force, steps, "--force")
    names = [s.name for s in steps]
    first = names.index(_names([args.start], steps, "--from")[0]) if args.start else 0
    if only and (outside := [f for f in forced if f not in only]):
        raise SystemExit(f"--force {outside[0]!r}: not among the --only steps ({', '.join(only)})")
    if args.start and (before := [f for f in forced if names.index(f) < first]):
        raise SystemExit(f"--force {before[0]!r}: it comes before --from {args.start!r}")
    state = State(cfg["state"])
    print(f"pipeline {cfg['name']}: {cfg['description']}", flush=True)
    if cfg["state"] is not None:
        print(f"finished steps are recorded in {cfg['state']}", flush=True)
    t0, ran, skipped = time.perf_counter(), [], []
    for k, step in enumerate(steps, 1):
        head = f"[{k}/{len(steps)}] {step.name}"
        if (only and step.name not in only) or k - 1 < first:
            print(f"\n{head}: left out ({'--only ' + ', '.join(only) if only else '--from ' + args.start})", flush=True)
            continue
        chosen = "--only" if step.name in only else "--from" if args.start == step.name else None
        d = decide(step, state.get(step.name), state.path is not None, [r.name for r in ran if r.outputs],
                   step.name in forced, chosen)
        verb = ("would run" if d.run else "would be skipped") if args.dry_run else ("runs" if d.run else "skipped")
        print(f"\n{head}: {verb}: {d.why}", flush=True)
        if not d.run:
            skipped.append(step.name)
            continue
        print(f"  {shlex.join(d.argv)}", flush=True)
        ran.append(step)
        if args.dry_run:
            continue
        state.drop(step.name)  # its old outputs are being replaced: not done until it finishes again
        t = time.perf_counter()
        rc = run_step(d.argv)
        if rc != 0:
            print(f"\npipeline {cfg['name']}: step {step.name!r} failed (exit {rc}); the steps done so far are "
                  f"kept. Fix it and run the same command again: the steps done are skipped", file=sys.stderr)
            return rc
        state.finished(step, time.perf_counter() - t)
        print(f"{head} done in {time.perf_counter() - t:.1f} s", flush=True)
    what = "would run" if args.dry_run else "ran"
    print(f"\npipeline {cfg['name']}: {len(ran)} step(s) {what}, {len(skipped)} skipped as done"
          + ("" if args.dry_run else f", in {time.perf_counter() - t0:.1f} s"))
    if cfg["results"] and not args.dry_run:
        print("where to look:")
        for path, about in cfg["results"]:
            print(f"  {path}{'' if Path(path).exists() else ' (missing)'}" + (f"  {about}" if about else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
