"""A session's ``sessions`` row as a typed record: the one input of the writer, made by ingest, the importers
and DAgger's rounds (here in the store layer, which every producer imports).

The fields are the columns of ``schemas/tables/sessions.json`` but ``n_frames`` (the writer counts the
frames it wrote). :meth:`SessionRecord.row` takes the column names from the schema, so a column the
record lacks fails at the first session written; ``tests/test_ingest_record.py`` holds the fields equal
to the schema's columns, names, types and nullability.

A producer fills the record in two steps: what the first pass knows when it is made, and what only the
frames' pass knows (decode drops, the readers' recovery, for the importer the time span) once the frame
generator has returned its :class:`~vtdata.ingest.frames.FrameCounts`. :meth:`~vtdata.Writer.add_session`
calls :meth:`row` after the frames are exhausted, so the second step happens before the row is taken.

A recording's session info (JSON) fills in some of the columns (:data:`SESSION_INFO_COLUMNS`);
:func:`check_session_info` holds it to their types in the schema when the recording is read, so a
value of the wrong shape fails that recording with one line instead of the store's publishing.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import pyarrow as pa

from vtdata.tables import table_schema

WRITER_COLUMNS = ("n_frames",)
"""``sessions`` columns that the writer fills in, not the record."""

SESSION_INFO_COLUMNS = ("kind", "task", "subject", "object", "world")
"""``sessions`` columns that ingest takes from a recording's session info (its keys of these names);
their types and nullability are the schema's."""


@dataclass(kw_only=True)
class SessionRecord:
    """One ``sessions`` row (see ``schemas/tables/sessions.json`` for each field's meaning)."""

    session_id: str
    kind: str
    source_path: str
    source_sha256: str
    source_format: str
    profile: str
    topics: str | None
    task: str | None
    task_id: int | None
    subject: str | None
    object: str | None
    layout: str
    calibration: str | None
    camera_info: str | None
    split: str
    round: int | None = None
    truncated: bool = False  # after pass 2 (the readers' recovery)
    repaired: bool = False  # after pass 2
    start_ns: int
    end_ns: int
    duration_s: float
    n_tactile: int
    n_joints: int
    frames_dropped_decode: int = 0  # after pass 2
    frames_dropped_sync: int
    messages_dropped: int
    messages_lost: int = 0  # after pass 2
    messages_reordered: int
    tactile_gap_max_ns: int
    clock_offset_ns: int
    frames_stamp_fallback: int | None = None
    frames_stamp_nudged: int | None = None
    masks_dropped: int | None = None  # after pass 2
    pictures_dropped: int | None = None
    roles_lost: str | None = None
    image_height: int
    image_width: int
    options: str
    seed: int | None = None
    success: bool | None = None
    world: str | None = None

    def row(self) -> dict:
        """The ``sessions`` row, without the writer's columns."""
        return {name: getattr(self, name) for name in record_columns()}

    @classmethod
    def written(cls, **fields) -> SessionRecord:
        """A session that a program writes itself instead of reading a recording (DAgger's rounds, the
        benchmarks' stores): :data:`WRITTEN_DEFAULTS` (no source file, a clock from 0, nothing read so
        nothing dropped, split ``train``, world ``sim``) under ``fields``, which give the rest (``session_id``,
        ``kind``, ``source_path``, ``layout``, ``end_ns``, ``duration_s``, the image size, ``options``) and may
        replace any default."""
        return cls(**{**WRITTEN_DEFAULTS, **fields})

    @classmethod
    def from_row(cls, row: dict) -> SessionRecord:
        """The record of a stored ``sessions`` row (:func:`vtdata.store.copy.session_parts`); the writer's
        columns are dropped (the writer counts them again)."""
        return cls(**{name: value for name, value in row.items() if name not in WRITER_COLUMNS})


WRITTEN_DEFAULTS = {"source_sha256": "0" * 64, "source_format": "writer", "profile": "none", "topics": None,
                    "task": None, "task_id": None, "subject": None, "object": None, "calibration": None,
                    "camera_info": None, "split": "train", "start_ns": 0, "n_tactile": 0, "n_joints": 0,
                    "frames_dropped_sync": 0, "messages_dropped": 0, "messages_reordered": 0,
                    "tactile_gap_max_ns": 0, "clock_offset_ns": 0, "world": "sim"}
"""The fields of :meth:`SessionRecord.written` that a writer-made session need not give."""


def record_columns() -> list[str]:
    """The ``sessions`` columns a record carries, in schema order."""
    return [name for name in table_schema("sessions").names if name not in WRITER_COLUMNS]


def _json_kind(value) -> str:
    """What a parsed JSON value is, in JSON's words, with (the start of) the value."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        kind = "a boolean"
    elif isinstance(value, (int, float)):
        kind = "a number"
    elif isinstance(value, str):
        kind = "a string"
    else:
        kind = "an array" if isinstance(value, list) else "an object"
    text = json.dumps(value)
    return f"{kind} ({text if len(text) <= 60 else text[:57] + '...'})"


def _fits(value, type_: pa.DataType) -> bool:
    if pa.types.is_string(type_):
        return isinstance(value, str)
    if pa.types.is_boolean(type_):
        return isinstance(value, bool)
    if pa.types.is_integer(type_):
        bits = type_.bit_width - (1 if pa.types.is_signed_integer(type_) else 0)
        return isinstance(value, int) and not isinstance(value, bool) and (
            -(1 << bits) <= value < (1 << bits) if pa.types.is_signed_integer(type_) else 0 <= value < (1 << bits))
    if pa.types.is_floating(type_):
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return False


def world_of(info: dict) -> str | None:
    """The ``world`` column of a recording whose session info is ``info``: its own ``world`` key; else
    ``visible`` for a ``vtdata synth`` session (written before the key existed, when the visible world
    was the only one), ``sim`` for a simulated one (``kind`` sim: ``vtpolicy demos``), null for a real
    recording."""
    if "world" in info:
        return info["world"]
    if info.get("generator") == "vtdata.synth":
        return "visible"
    return "sim" if info.get("kind") == "sim" else None


_TYPE_WORDS = {"string": "a string", "bool": "a boolean", "double": "a number", "float": "a number"}


def check_session_info(info, where: str) -> None:
    """Raise ValueError (one line, starting with ``where``) unless ``info``, a recording's parsed session
    info, is a JSON object whose keys in :data:`SESSION_INFO_COLUMNS` hold values of their ``sessions``
    column's type (null only where the column is nullable). Other keys are the recording's own."""
    if not isinstance(info, dict):
        raise ValueError(f"{where}: expected a JSON object, got {_json_kind(info)}")
    schema = table_schema("sessions")
    for name in SESSION_INFO_COLUMNS:
        if name not in info:
            continue
        f, value = schema.field(name), info[name]
        if value is None and f.nullable or value is not None and _fits(value, f.type):
            continue
        want = _TYPE_WORDS.get(str(f.type), f"an integer ({f.type})" if pa.types.is_integer(f.type) else str(f.type))
        raise ValueError(f"{where}: {name!r} must be {want}{' or null' if f.nullable else ''} (sessions.{name}), "
                         f"got {_json_kind(value)}")
