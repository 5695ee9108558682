"""``latest.json``: how a run folder (vtmae training, PPO experts, distillation) names its newest complete
checkpoint, written and read here only.

The file is one JSON object ``{key: path relative to the run}`` (``checkpoint`` for vtmae runs, ``policy``
for vtpolicy runs), replaced atomically after the checkpoint it names is complete, so a kill at any moment
leaves the previous one named. Reading it never follows a name out of the run folder.
"""

from __future__ import annotations

import json
from pathlib import Path

from vtdata.jsonio import write_json

LATEST = "latest.json"


def mark_latest(run: str | Path, target: str | Path, key: str) -> None:
    """Name ``target`` (a folder inside ``run``) as the run's newest checkpoint, atomically."""
    run = Path(run)
    write_json(run / LATEST, {key: str(Path(target).relative_to(run))}, indent=None, strict=False, atomic=True)


def read_latest(run: str | Path, key: str, marker: str, error: type[Exception]) -> Path | None:
    """The folder ``run/latest.json`` names under ``key`` (resolved), checked to lie inside the run and to
    hold ``marker``; None when the run has no ``latest.json``. Anything else raises ``error`` with one line."""
    run = Path(run)
    path = run / LATEST
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise error(f"{path}: not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise error(f"{path}: expected a JSON object, found {type(doc).__name__}")
    name = doc.get(key)
    if not isinstance(name, str):
        raise error(f"{path}: expected a JSON object with a {key!r} entry (a path inside the run)")
    target = (run / name).resolve()
    if run.resolve() not in target.parents:
        raise error(f"{path} names {name!r}, which is outside the run folder")
    if not (target / marker).is_file():
        raise error(f"{path} names {name!r}, which has no {marker}")
    return target


def named(run: str | Path) -> str | None:
    """What ``run/latest.json`` names under any key (for tools that only check it is there), None if unreadable."""
    try:
        doc = json.loads((Path(run) / LATEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict):
        return None
    value = doc.get("checkpoint") or doc.get("policy")
    return value if isinstance(value, str) else None
