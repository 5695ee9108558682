"""The typed session record and the frame generator's counts, shared by ingest and the importer."""

from __future__ import annotations

import dataclasses
import json
import typing

import numpy as np
import pyarrow as pa
import pytest

from vtdata.ingest.frames import Aligned, FrameCounts, Returning, frames_of
from vtdata.store.record import WRITER_COLUMNS, SessionRecord, record_columns
from vtdata.tables import table_schema

_PYTHON = {pa.string(): str, pa.bool_(): bool, pa.int32(): int, pa.int64(): int, pa.float64(): float}


def test_the_record_has_every_sessions_column_with_its_type():
    """A column added to schemas/tables/sessions.json fails here until the record has it (and the
    producers fill it in)."""
    schema = table_schema("sessions")
    hints = typing.get_type_hints(SessionRecord)
    fields = [f.name for f in dataclasses.fields(SessionRecord)]
    assert fields == record_columns() == [n for n in schema.names if n not in WRITER_COLUMNS]
    for f in schema:
        if f.name in WRITER_COLUMNS:
            continue
        expected = _PYTHON[f.type] | None if f.nullable else _PYTHON[f.type]
        assert hints[f.name] == expected, f"SessionRecord.{f.name}: {hints[f.name]}, the schema says {f.type} nullable={f.nullable}"


def _record(**kw) -> SessionRecord:
    values = {f.name: None for f in dataclasses.fields(SessionRecord)}
    values.update(kw)
    return SessionRecord(**values)


def test_row_is_one_sessions_row_in_schema_order():
    row = _record(session_id="s", split="train").row()
    assert list(row) == record_columns()
    table = pa.Table.from_pylist([{**row, "n_frames": 0}], table_schema("sessions"))
    assert table.num_rows == 1 and table["session_id"][0].as_py() == "s"


def test_row_fails_for_a_column_the_record_lacks(monkeypatch):
    import vtdata.store.record as record_module

    grown = table_schema("sessions").append(pa.field("new_column", pa.int64()))
    monkeypatch.setattr(record_module, "table_schema", lambda name: grown)
    with pytest.raises(AttributeError, match="new_column"):
        _record(session_id="s").row()


def test_frames_of_returns_its_counts():
    n = 5
    aligned = Aligned(np.arange(n, dtype=np.int64) * 10 + 100, np.full((n, 20), 0.5, np.float32),
                      np.ones((n, 20), np.uint8), None)
    encoded = [(0, None, None, None), (1, b"j1", None, None), (2, None, None, None), (3, b"j3", b"m3", b"o3"),
               (4, None, None, None)]
    frames = Returning(frames_of(encoded, aligned, "sid", 2))
    out = list(frames)
    assert frames.value == FrameCounts(written=2, dropped_decode=3, first_ns=110, last_ns=130)
    assert [f.row["timestamp_ns"] for f in out] == [110, 130]
    assert json.loads(out[1].members["json"]) == {"session_id": "sid", "frame_index": 1, "timestamp_ns": 130, "task_id": 2}
    assert sorted(out[1].members) == ["jpg", "json", "mask.png", "orig.jpg", "tactile.npy", "tactile_raw.npy"]
    assert out[1].row["has_mask"] and not out[0].row["has_mask"] and out[0].row["proprio"] is None
    none = Returning(frames_of([(0, None, None, None)], aligned, "sid", None))
    assert list(none) == [] and none.value == FrameCounts(0, 1, None, None)
    unmasked = Returning(frames_of([(0, b"j0", b"", None), (1, b"j1", b"m1", None)], aligned, "sid", None))
    out = list(unmasked)  # b"": a mask recorded but not stored (images.MASK_DROPPED)
    assert unmasked.value.masks_dropped == 1 and [f.row["has_mask"] for f in out] == [False, True]
    assert "mask.png" not in out[0].members
