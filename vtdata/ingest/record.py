"""A session's ``sessions`` row as a typed record, shared by ingest and the importers.

The fields are the columns of ``schemas/tables/sessions.json`` but ``n_frames`` (the writer counts the
frames it wrote). :meth:`SessionRecord.row` takes the column names from the schema, so a column the
record lacks fails at the first session written; ``tests/test_ingest_record.py`` holds the fields equal
to the schema's columns, names, types and nullability.

A producer fills the record in two steps: what the first pass knows when it is made, and what only the
frames' pass knows (decode drops, the readers' recovery, for the importer the time span) once the frame
generator has returned its :class:`~vtdata.ingest.frames.FrameCounts`. :meth:`~vtdata.Writer.add_session`
calls :meth:`row` after the frames are exhausted, so the second step happens before the row is taken.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from vtdata.tables import table_schema

WRITER_COLUMNS = ("n_frames",)
"""``sessions`` columns that the writer fills in, not the record."""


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
    image_height: int
    image_width: int
    options: str
    seed: int | None = None
    success: bool | None = None

    def row(self) -> dict:
        """The ``sessions`` row, without the writer's columns."""
        return {name: getattr(self, name) for name in record_columns()}


def record_columns() -> list[str]:
    """The ``sessions`` columns a record carries, in schema order."""
    return [name for name in table_schema("sessions").names if name not in WRITER_COLUMNS]


def record_fields() -> list[str]:
    return [f.name for f in dataclasses.fields(SessionRecord)]
