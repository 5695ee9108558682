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

The harness is in ``reliability_harness.py`` (commands, outcomes, the case registry), ``reliability_checks.py``
(what is checked after a run) and ``reliability_inputs.py`` (inputs several classes share); the cases of each
family of hostile inputs in their own module: ``reliability_recordings.py`` (classes 1, 3, 4),
``reliability_locks.py`` (2), ``reliability_mcap.py`` (5), ``reliability_sources.py`` (6),
``reliability_stores.py`` (7, 8), ``reliability_checkpoints.py`` (9), ``reliability_runs.py`` (10-14). Hostile
bytes that the tests use too are in ``_hostile.py``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks.* as the tests import them

from benchmarks import (  # noqa: F401 (a class's module registers its cases when imported)
    reliability_checkpoints,
    reliability_locks,
    reliability_recordings,
    reliability_runs,
    reliability_sources,
    reliability_stores,
)
from benchmarks._hostile import FRAME_NS, T0
from benchmarks.reliability_checks import stored
from benchmarks.reliability_harness import (
    CLASSES,
    OUTCOMES,
    REGISTRY,
    TIMEOUT,
    Case,
    NotMeasured,
    configure,
    decide,
    fresh,
    ingest,
    vtdata,
    vtmae,
)
from benchmarks.reliability_inputs import TRAIN, base_store, goods, jpeg_level, mae_run, tactile_around
from benchmarks.reliability_mcap import camera_messages, mcap_bases
from vtdata.recording import open_recording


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
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default="", help="comma-separated class numbers (default: all)")
    ap.add_argument("--timeout", type=float, default=TIMEOUT, help="seconds before a command counts as a hang")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a new temporary one)")
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="vtdex-reliability-"))
    work.mkdir(parents=True, exist_ok=True)
    configure(args.timeout, work)
    only = {int(c) for c in args.only.split(",") if c.strip()} or set(CLASSES)
    os.environ.setdefault("MUJOCO_GL", "egl")
    t_start = time.perf_counter()
    cases: list[Case] = []
    for cls, name, fn in sorted(REGISTRY, key=lambda r: r[0]):  # by class; within one, as its module lists them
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

    print(f"# Reliability (issue 17): {len(cases)} cases, wall time {wall:.0f} s, timeout {args.timeout:g} s\n")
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
    print(f"\nwall time {wall:.0f} s; work folder {work}{' (kept)' if args.keep else ' (removed)'}")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
