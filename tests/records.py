"""Sessions rows for tests that write stores with ``vtdata.Writer`` directly."""

from __future__ import annotations

from vtdata.store.record import SessionRecord


def session_record(session_id: str, **overrides) -> SessionRecord:
    """A writer-made session (:meth:`SessionRecord.written`: no source, nothing dropped, split ``train``) of
    kind ``glove``, 1 s, 32 x 32 images and no world; ``overrides`` replace any field."""
    return SessionRecord.written(**{"session_id": session_id, "kind": "glove", "source_path": "x", "layout": "glove20",
                                    "end_ns": 1, "duration_s": 1.0, "image_height": 32, "image_width": 32,
                                    "options": "{}", "world": None, **overrides})
