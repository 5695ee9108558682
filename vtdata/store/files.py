"""Small file helpers shared by the store: atomic replace, streaming sha256 (names: :mod:`vtdata.names`)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from vtdata.jsonio import json_text, write_json

STORE_JSON = {"indent": 1, "sort_keys": True, "newline": True, "strict": False}
"""How the store writes a JSON document (:mod:`vtdata.jsonio`'s options): manifests locally and on object
storage alike."""


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary name, fsync, rename into place: readers see the old or the new file."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def json_bytes(doc: dict) -> bytes:
    """A JSON document as the store writes it (:data:`STORE_JSON`), to upload."""
    return json_text(doc, **STORE_JSON).encode()


def atomic_write_json(path: Path, doc: dict) -> None:
    write_json(path, doc, **STORE_JSON, atomic=True)
