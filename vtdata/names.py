"""Where names from data become paths: session ids, topics, object and camera names.

A store is input like any recording: a session id in its tables may be ``../x``, an absolute path, hold NUL
or run to kilobytes. Two rules, one home:

* **Session ids** follow the contract's pattern (``schemas/manifest.schema.json``, ``sessions``: 16 hex
  digits): :func:`check_session_ids` refuses any other where a store's tables are read (``vtdata.open``,
  ``vtdata validate``; the manifest is checked by its schema) and :func:`check_session_id` where a session
  is written (``Writer.add_session``), naming the store and the id.
* **Any name that becomes part of a file path** (a session's folder of attention figures, an object's
  video) goes through :func:`path_name`: the name itself when it is already plain, otherwise a sanitised
  form with a hash of the original, so it can never leave its folder and two names never share a path.
"""

from __future__ import annotations

import functools
import hashlib
import re

from vtdata.contract import load_json

_UNSAFE = re.compile(r"[^A-Za-z0-9_\-]+")
_PLAIN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]*$")


class BadName(ValueError):
    """A name from data that the contract does not allow."""


@functools.cache
def session_id_pattern() -> str:
    """The pattern every session id follows: the manifest schema's (16 hex digits of the source's sha256)."""
    return load_json("manifest.schema.json")["properties"]["sessions"]["items"]["pattern"]


@functools.cache
def _session_re() -> re.Pattern:
    return re.compile(session_id_pattern())


def _show(name) -> str:
    text = repr(name)
    return text if len(text) <= 60 else text[:57] + "..."


def check_session_id(sid, where: str) -> str:
    """``sid`` if it matches the contract's session-id pattern, else a one-line :class:`BadName`."""
    if not isinstance(sid, str) or not _session_re().fullmatch(sid):
        raise BadName(f"{where}: session id {_show(sid)} is not a valid session id (expected "
                         f"{session_id_pattern()}; ids name files)")
    return sid


def check_session_ids(ids, where: str) -> None:
    """Every id of ``ids`` (a pyarrow array or a sequence) valid, or a :class:`BadName` naming the first."""
    import pyarrow as pa
    import pyarrow.compute as pc

    arr = ids if isinstance(ids, (pa.Array, pa.ChunkedArray)) else pa.array(list(ids), pa.string())
    if len(arr) == 0:
        return
    unique = pc.unique(arr)
    ok = pc.match_substring_regex(unique, session_id_pattern())
    if unique.null_count or not pc.all(ok).as_py():
        bad = next(v for v, good in zip(unique.to_pylist(), ok.to_pylist()) if not good)
        check_session_id(bad, where)


def safe_name(text: str, max_len: int = 64) -> str:
    """A file-name-safe token: no separators, no dots, no '..' (lossy: see :func:`path_name`)."""
    out = _UNSAFE.sub("-", text).strip("-")[:max_len]
    return out or "unnamed"


def path_name(name: str, max_len: int = 64) -> str:
    """The file-name form of a name from data: ``name`` itself when plain (letters, digits, '_', '-', at
    most ``max_len``), else its :func:`safe_name` with 8 hex digits of its sha256 appended. Never a
    separator, a dot, NUL or an absolute path; two names share a result only if their hashes collide."""
    name = str(name)
    if len(name) <= max_len and _PLAIN.match(name):
        return name
    digest = hashlib.sha256(name.encode("utf-8", "surrogatepass")).hexdigest()[:8]
    return f"{safe_name(name, max(max_len - 9, 1))}-{digest}"
