"""The store manifest: validated against ``schemas/manifest.schema.json``."""

from __future__ import annotations

import jsonschema

from vtdata.contract import load_json


class ManifestError(ValueError):
    pass


def validate_manifest(doc: dict, source: str = "manifest.json") -> None:
    """Raise :class:`ManifestError` naming the file, the field and what was expected."""
    validator = jsonschema.Draft202012Validator(load_json("manifest.schema.json"))
    errors = sorted(validator.iter_errors(doc), key=lambda e: list(e.absolute_path))
    if errors:
        lines = [f"{'/'.join(map(str, e.absolute_path)) or '<top>'}: {e.message}" for e in errors[:20]]
        raise ManifestError(f"{source}: {len(errors)} schema problem(s):\n  " + "\n  ".join(lines))
