"""Rows of a session as Arrow tables, checked against the schemas: the frames rows made columnar as they
come (:class:`FrameRows`) and the one-row ``sessions`` table (:func:`session_table`, :class:`RowError`)."""

from __future__ import annotations

import pyarrow as pa

from vtdata.tables import table_schema

_ROWS_PER_CHUNK = 4096


class FrameRows:
    """Frames rows made columnar as they come, ``_ROWS_PER_CHUNK`` at a time: Python rows of a long
    session cost ~1 KB each."""

    def __init__(self) -> None:
        self._rows: list[dict] = []
        self._chunks: list[pa.Table] = []

    def append(self, row: dict) -> None:
        self._rows.append(row)
        if len(self._rows) == _ROWS_PER_CHUNK:
            self._flush()

    def _flush(self) -> None:
        self._chunks.append(pa.Table.from_pylist(self._rows, table_schema("frames")))
        self._rows = []

    def table(self) -> pa.Table:
        self._flush()
        return pa.concat_tables(self._chunks)


class RowError(ValueError):
    """A session's row does not fit the ``sessions`` schema (a value of the wrong type, a null where
    the column allows none): that session is not written, the others are."""


def session_table(row: dict, sid: str) -> pa.Table:
    """``row`` as a one-row ``sessions`` table, or :class:`RowError` naming the column that does not fit."""
    schema = table_schema("sessions")
    for f in schema:
        if row.get(f.name) is None and not f.nullable:
            raise RowError(f"session {sid}: sessions.{f.name} is null; the column needs a {f.type} value")
    try:
        return pa.Table.from_pylist([row], schema)
    except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError) as exc:
        for f in schema:
            try:
                pa.array([row.get(f.name)], f.type)
            except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError):
                raise RowError(f"session {sid}: sessions.{f.name} needs a {f.type} value, got {type(row[f.name]).__name__} "
                               f"{row[f.name]!r:.60}") from None
        raise RowError(f"session {sid}: its row does not fit the sessions schema: {exc}") from None
