"""The one writer of JSON files (and of the JSON text the store uploads): :func:`write_json`, :func:`json_text`.

Strict by default, for what commands write for people and other programs (summaries, results): Python's
``json`` writes a NaN float as ``NaN``, which is not JSON: jq, JavaScript and most other parsers refuse
the file. A summary has NaN where a figure does not exist (no spread over one run, an AUROC of a pad that
never touches): it is written here as ``null``. The other writers pass their layout (``indent``,
``sort_keys``, ``newline``) and ``strict=False``, Python's ``json`` as it is, so that their files keep their
bytes: the store's manifest, checkpoints', policies' and runs' JSON, and the summaries written that way
before this module served them (``probe.json``, ``claims.json``, ``headroom.json``, ...). ``atomic``: a reader
sees the old file or the new one, never a part (the store's manifest, ``latest.json``, a pipeline's progress).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def json_text(obj: Any, *, indent: int | None = 1, sort_keys: bool = False, newline: bool = False,
              strict: bool = True, default: Callable[[Any], Any] | None = None) -> str:
    """``obj`` as JSON text. ``strict``: a NaN or infinite float is written as null and a value JSON has no
    type for as its ``default`` (``str`` unless given); otherwise Python's ``json`` (NaN as ``NaN``, such a
    value a TypeError unless ``default``). ``newline``: a trailing newline."""
    if strict:
        text = json.dumps(_finite(obj), indent=indent, sort_keys=sort_keys, default=default or str, allow_nan=False)
    else:
        text = json.dumps(obj, indent=indent, sort_keys=sort_keys, default=default)
    return text + "\n" if newline else text


def write_json(path: str | Path, obj: Any, *, indent: int | None = 1, sort_keys: bool = False, newline: bool = False,
               strict: bool = True, default: Callable[[Any], Any] | None = None, atomic: bool = False) -> None:
    """Write ``obj`` to ``path`` as :func:`json_text` gives it (UTF-8). ``atomic``: through a temporary
    name in the same folder (:func:`vtdata.store.files.atomic_write_bytes`: ``.NAME.tmp-PID``, synced,
    renamed into place)."""
    data = json_text(obj, indent=indent, sort_keys=sort_keys, newline=newline, strict=strict,
                     default=default).encode("utf-8")
    if atomic:
        from vtdata.store.files import atomic_write_bytes  # here: the store's modules import this one

        atomic_write_bytes(Path(path), data)
    else:
        Path(path).write_bytes(data)
