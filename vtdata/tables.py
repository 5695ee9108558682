"""Arrow schemas of the store's tables, built from ``schemas/tables/*.json`` (the data contract)."""

from __future__ import annotations

import functools
import re

import numpy as np
import pyarrow as pa

from vtdata.contract import load_json

TABLES = ("sessions", "frames", "streams")
_TYPE = re.compile(r"^(?P<base>[a-z0-9]+)(?:\[(?P<size>\d*)\])?$")
_BASE = {
    "string": pa.string(), "bool": pa.bool_(), "int32": pa.int32(), "int64": pa.int64(),
    "uint8": pa.uint8(), "float32": pa.float32(), "float64": pa.float64(), "binary": pa.binary(),
}


def arrow_type(spec: str) -> pa.DataType:
    """``float32`` -> float32, ``float32[]`` -> list<float32>, ``uint8[20]`` -> fixed_size_list<uint8, 20>."""
    m = _TYPE.match(spec)
    if not m or m["base"] not in _BASE:
        raise ValueError(f"bad field type {spec!r} in schemas/tables: expected one of {sorted(_BASE)}, optionally with [] or [N]")
    base = _BASE[m["base"]]
    if m["size"] is None:
        return base
    return pa.list_(base) if m["size"] == "" else pa.list_(base, int(m["size"]))


@functools.cache
def table_schema(name: str, version: int | None = None) -> pa.Schema:
    """The Arrow schema of table ``name`` as of store schema ``version`` (default: the current one).

    A field added in a later version carries ``"since": N`` in ``schemas/tables``; the schema of an
    earlier version is the current one without the fields added after it (fields are only ever added,
    nullable, so a store of an earlier version reads as the current schema with those columns null). A
    field that became nullable carries ``"nullable_since": N`` (its earlier parts hold no null), one whose
    type changed ``"type_until_N"`` (:func:`_type_at`)."""
    if name not in TABLES:
        raise KeyError(f"unknown table {name!r}; expected one of {', '.join(TABLES)}")
    doc = load_json("tables", f"{name}.json")
    current = int(doc["schema_version"])
    version = current if version is None else int(version)
    if not 1 <= version <= current:
        raise ValueError(f"table {name!r}: schema version {version} is not one of 1..{current} (a newer vtdex wrote it?)")
    fields = [pa.field(f["name"], arrow_type(_type_at(f, version)),
                       nullable=f["nullable"] and int(f.get("nullable_since", 1)) <= version, metadata={"doc": f["doc"]})
              for f in doc["fields"] if int(f.get("since", 1)) <= version]
    return pa.schema(fields, metadata={"vtdex.table": name, "vtdex.schema_version": str(version)})


def schema_known(schema: pa.Schema, kind: str, version: int) -> bool:
    """Whether ``schema`` (a table part's, metadata ignored) is table ``kind``'s at one of store schema versions
    1..``version`` (a store appended to after an upgrade holds parts of several)."""
    actual = schema.remove_metadata()
    return any(actual.equals(table_schema(kind, v).remove_metadata()) for v in range(1, version + 1))


def _type_at(field: dict, version: int) -> str:
    """A field's type in store schema ``version``: ``"type_until_N"`` gives its type up to version N (the
    tactile columns were fixed-size lists of 20 until 2; any layout's width since 3: readers cast the old
    parts, which Arrow does for fixed-size to variable lists)."""
    for key in sorted((k for k in field if k.startswith("type_until_")), key=lambda k: int(k.rsplit("_", 1)[1])):
        if version <= int(key.rsplit("_", 1)[1]):
            return field[key]
    return field["type"]


def schema_version(name: str) -> int:
    return int(load_json("tables", f"{name}.json")["schema_version"])


def store_schema_version() -> int:
    """The store schema version this vtdex writes: every table's ``schema_version`` (they move together)."""
    versions = {schema_version(t) for t in TABLES}
    if len(versions) != 1:
        raise ValueError(f"schemas/tables disagree on schema_version: {sorted(versions)}; bump all tables together")
    return versions.pop()


# pyarrow imports pandas on its first conversion of Python or numpy values (``pa.array``, ``pa.repeat``):
# 0.16 s at the start of every ingest. Columns built from buffers never touch it.
def numpy_column(values, type_: pa.DataType) -> pa.Array:
    """A primitive Arrow array over a 1-D numpy array's buffer (converted to ``type_``'s dtype)."""
    values = np.ascontiguousarray(values, dtype=type_.to_pandas_dtype())
    return pa.Array.from_buffers(type_, len(values), [None, pa.py_buffer(values)])


def list_column(values) -> pa.Array:
    """A list<float32> array with one list per row of a 2-D array."""
    values = np.ascontiguousarray(values, dtype=np.float32)
    width = values.shape[1] if values.ndim == 2 else 0
    offsets = np.arange(len(values) + 1, dtype=np.int32) * width
    return pa.ListArray.from_arrays(numpy_column(offsets, pa.int32()), numpy_column(values.reshape(-1), pa.float32()))


def repeated_string(value: str, n: int) -> pa.Array:
    """``value`` n times, as a string array."""
    raw = value.encode()
    offsets = np.arange(n + 1, dtype=np.int32) * len(raw)
    return pa.Array.from_buffers(pa.string(), n, [None, pa.py_buffer(offsets), pa.py_buffer(raw * n)])
