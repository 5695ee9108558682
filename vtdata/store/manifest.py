"""The store manifest: its name, schema version, validation against ``schemas/manifest.schema.json``,
loading and the empty document a new store starts from. Readers and the writer both use this module."""

from __future__ import annotations

import json
from pathlib import Path

from vtdata.contract import validator
from vtdata.store import remote
from vtdata.store.remote import is_url
from vtdata.tables import TABLES, store_schema_version

MANIFEST = "manifest.json"
SCHEMA_VERSION = store_schema_version()
"""The version this vtdex writes (``schemas/tables``); stores of every earlier version stay readable."""


class ManifestError(ValueError):
    """A manifest that cannot be used; the message names the file (one line, or one per schema problem)."""

    def lines(self) -> list[str]:
        """The message as one line per problem, each naming the file."""
        first, *rest = str(self).splitlines()
        source = first.split(": ", 1)[0]
        return [first] + [f"{source}: {line.strip()}" for line in rest]


def validate_manifest(doc: dict, source: str = MANIFEST) -> None:
    """Raise :class:`ManifestError` naming the file, the field and what was expected. Beyond the JSON
    Schema: every table's ``kind`` is one of the store's tables (``schemas/tables``)."""
    errors = sorted(validator("manifest.schema.json").iter_errors(doc), key=lambda e: list(e.absolute_path))
    if errors:
        lines = [f"{'/'.join(map(str, e.absolute_path)) or '<top>'}: {e.message}" for e in errors[:20]]
        raise ManifestError(f"{source}: {len(errors)} schema problem(s):\n  " + "\n  ".join(lines))
    for i, entry in enumerate(doc["tables"]):
        if entry.get("kind") not in TABLES:
            what = "no kind" if "kind" not in entry else f"unknown table kind {entry['kind']!r}"[:120]
            raise ManifestError(f"{source}: tables/{i} ({entry['name']}): {what}; expected one of {', '.join(TABLES)}")


def read_manifest(path: str | Path) -> dict:
    """The JSON document of a manifest file, unvalidated; :class:`ManifestError` in one line naming the
    file when it is not JSON (``OSError`` when it cannot be read, FileNotFoundError included)."""
    if is_url(path):
        data = remote.cat(str(path))
    else:
        path = Path(path)
        data = path.read_bytes()
    return parse_manifest(data, path)


def parse_manifest(data: bytes, path) -> dict:
    """:func:`read_manifest` of bytes read from ``path``."""
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ManifestError(f"{path}: not valid JSON, so not a manifest ({type(exc).__name__}: {exc}); the store cannot be read "
                            "(`vtdata validate` lists what else is wrong)") from None
    except RecursionError:
        raise ManifestError(f"{path}: not a manifest (JSON nested too deeply)") from None


def stale_temporaries(root: str | Path) -> list[Path]:
    """Temporary manifests (``.manifest.json.tmp-<pid>``, :func:`vtdata.store.files.atomic_write_bytes`)
    older than the store's manifest: left by a run killed while it replaced the manifest, never read;
    ``vtdata validate`` reports them (delete them). A newer one may be a live run's and is not listed."""
    root = Path(root)
    try:
        current = (root / MANIFEST).stat().st_mtime_ns
    except OSError:
        return []
    out = []
    for tmp in sorted(root.glob(f".{MANIFEST}.tmp-*")):
        try:
            if tmp.is_file() and tmp.stat().st_mtime_ns < current:
                out.append(tmp)
        except OSError:
            continue  # removed meanwhile
    return out


def load_manifest(root: str | Path) -> dict | None:
    """The validated manifest of the store at ``root`` (a folder or a URL); None when there is none (not
    a store yet)."""
    if is_url(root):
        path = remote.join(root, MANIFEST)
        data = remote.read_optional(path)
        if data is None:
            return None
        doc = parse_manifest(data, path)
    else:
        path = Path(root) / MANIFEST
        if not path.exists():
            return None
        doc = read_manifest(path)
    validate_manifest(doc, source=str(path))
    if doc["schema_version"] > SCHEMA_VERSION:
        raise ManifestError(f"{path}: store schema version {doc['schema_version']} is newer than this vtdex reads "
                            f"({SCHEMA_VERSION}); upgrade vtdex to read it")
    return doc


def empty_manifest(layout: str, created_by: str, image_size: tuple[int, int] | None, layout_doc: dict | None = None) -> dict:
    doc = {"format": "vtdex-store", "schema_version": SCHEMA_VERSION, "layout": layout, "created_by": created_by,
           "sessions": [], "tables": [], "shards": [], "counts": {"sessions": 0, "frames": 0}}
    if layout_doc:
        doc["layout_doc"] = layout_doc
    if image_size:
        doc["image_size"] = list(image_size)
    return doc
