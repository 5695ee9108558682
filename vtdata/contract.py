"""Locate and load the data contract in ``schemas/``.

The contract (tactile layouts, table schemas, the manifest schema, recording profiles, message
definitions) is data, not Python: every package reads it from here so there is one source of truth.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path
from typing import Any

_ENV = "VTDEX_SCHEMAS"


@functools.cache
def schemas_dir() -> Path:
    """The ``schemas/`` folder: ``$VTDEX_SCHEMAS``, the source checkout, or the installed copy."""
    candidates = []
    if os.environ.get(_ENV):
        candidates.append(Path(os.environ[_ENV]))
    candidates.append(Path(__file__).resolve().parent.parent / "schemas")
    candidates.append(Path(sys.prefix) / "share" / "vtdex" / "schemas")
    for path in candidates:
        if (path / "layouts").is_dir():
            return path
    raise FileNotFoundError(
        f"vtdex data contract not found; looked in {', '.join(map(str, candidates))} (set ${_ENV})"
    )


def schema_path(*parts: str) -> Path:
    path = schemas_dir().joinpath(*parts)
    if not path.exists():
        raise FileNotFoundError(f"schema file {path} does not exist")
    return path


@functools.cache
def load_json(*parts: str) -> Any:
    """Parsed JSON of ``schemas/<parts>`` (cached; treat the result as read-only)."""
    with open(schema_path(*parts), encoding="utf-8") as fh:
        return json.load(fh)


@functools.cache
def validator(name: str):
    """A JSON Schema (Draft 2020-12) validator for ``schemas/<name>`` (cached).

    jsonschema is imported here, without ``rfc3987_syntax``: where that optional package is installed
    (Jupyter's ``jsonschema[format-nongpl]`` brings it), jsonschema imports it to offer an "iri" format
    check, and its import compiles a grammar: 4.4 s of 4.9 in every process that opened a store or ran a
    ``vtdata`` command (measured on the 2-core machine). Our schemas use no "iri" format, and formats
    are not checked unless asked. The block lasts only for jsonschema's own import: a later
    ``import rfc3987_syntax`` works as usual.
    """
    if "jsonschema" not in sys.modules and "rfc3987_syntax" not in sys.modules:
        sys.modules["rfc3987_syntax"] = None  # type: ignore[assignment]  (import raises ImportError)
        try:
            import jsonschema
        finally:
            if sys.modules.get("rfc3987_syntax", 0) is None:
                del sys.modules["rfc3987_syntax"]
    import jsonschema

    return jsonschema.Draft202012Validator(load_json(name))
