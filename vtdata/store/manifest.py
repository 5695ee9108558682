"""The store manifest: its name, schema version, validation against ``schemas/manifest.schema.json``,
loading and the empty document a new store starts from. Readers and the writer both use this module."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema

from vtdata.contract import load_json
from vtdata.tables import store_schema_version

MANIFEST = "manifest.json"
SCHEMA_VERSION = store_schema_version()
"""The version this vtdex writes (``schemas/tables``); stores of every earlier version stay readable."""


class ManifestError(ValueError):
    pass


def validate_manifest(doc: dict, source: str = MANIFEST) -> None:
    """Raise :class:`ManifestError` naming the file, the field and what was expected."""
    validator = jsonschema.Draft202012Validator(load_json("manifest.schema.json"))
    errors = sorted(validator.iter_errors(doc), key=lambda e: list(e.absolute_path))
    if errors:
        lines = [f"{'/'.join(map(str, e.absolute_path)) or '<top>'}: {e.message}" for e in errors[:20]]
        raise ManifestError(f"{source}: {len(errors)} schema problem(s):\n  " + "\n  ".join(lines))


def load_manifest(root: str | Path) -> dict | None:
    """The validated manifest of the store at ``root``; None when there is none (not a store yet)."""
    path = Path(root) / MANIFEST
    if not path.exists():
        return None
    with open(path, encoding="utf-8") as fh:
        doc = json.load(fh)
    validate_manifest(doc, source=str(path))
    if doc["schema_version"] > SCHEMA_VERSION:
        raise ManifestError(f"{path}: store schema version {doc['schema_version']} is newer than this vtdex reads "
                            f"({SCHEMA_VERSION}); upgrade vtdex to read it")
    return doc


def empty_manifest(layout: str, created_by: str, image_size: tuple[int, int] | None) -> dict:
    doc = {"format": "vtdex-store", "schema_version": SCHEMA_VERSION, "layout": layout, "created_by": created_by,
           "sessions": [], "tables": [], "shards": [], "counts": {"sessions": 0, "frames": 0}}
    if image_size:
        doc["image_size"] = list(image_size)
    return doc
