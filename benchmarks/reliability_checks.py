"""What the reliability harness checks after a run: a store's sessions and frames as stored, what the
frames lost were counted as, a ``vtdata validate`` that must pass, the lines an ingest must print (one error
per bad recording, a warning naming each damaged one), and a refused run's store left unchanged.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from benchmarks.reliability_harness import Res, Verdict, vtdata
from vtdata.store.lock import LOCK
from vtdata.store.manifest import MANIFEST

PY_WARNING = re.compile(r"\.py:\d+: \w*Warning: ")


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

