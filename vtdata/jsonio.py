"""Strict JSON for what commands write for people and other programs (summaries, results).

Python's ``json`` writes a NaN float as ``NaN``, which is not JSON: jq, JavaScript and most other parsers
refuse the file. A summary has NaN where a figure does not exist (no spread over one run, an AUROC of a
pad that never touches): it is written here as ``null``.
"""

from __future__ import annotations

import json
import math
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


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as strict JSON: a NaN or infinite float (no spread over one run, say) is written as null,
    never as ``NaN``, which JSON parsers other than Python's refuse."""
    Path(path).write_text(json.dumps(_finite(obj), indent=1, default=str, allow_nan=False), encoding="utf-8")
