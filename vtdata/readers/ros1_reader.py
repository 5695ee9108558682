"""ROS1 bags (v2.0, indexed), through rosbags' reader."""

from __future__ import annotations

import functools
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from vtdata.readers.source import MAX_RECORD_BYTES, RawMessage, Source, SourceError
from vtdata.readers.stamps import ros1_stamp
from vtdata.rosmsg import normalize_type


class Ros1Source(Source):
    """A ROS1 bag, format 2.0 with its index (rosbags reads only those)."""

    format = "ros1"

    def __init__(self, path: Path):
        super().__init__(path)
        reader = self._open()
        try:
            for conn in reader.connections:
                self.topics[conn.topic] = normalize_type(conn.msgtype)
                self.counts[conn.topic] = self.counts.get(conn.topic, 0) + conn.msgcount
            if sum(self.counts.values()):
                self.start_ns, self.end_ns = reader.start_time, reader.end_time - 1  # rosbags: last + 1
        finally:
            reader.close()
        self._opened()

    def _open(self) -> Any:
        from rosbags.highlevel import AnyReader

        try:
            reader = AnyReader([self.path])
            reader.open()
        except Exception as exc:  # noqa: BLE001 (rosbags raises several error types on bad bags)
            raise SourceError(
                f"{self.path}: cannot be read as a ROS1 bag v2.0 ({type(exc).__name__}: {exc}); only indexed bags "
                "are supported: a truncated or unfinished bag needs `rosbag reindex` first"
            ) from None
        return reader

    def _messages(self, topics: set[str] | None) -> Iterator[RawMessage]:
        reader = self._open()
        try:
            conns = [c for c in reader.connections if topics is None or c.topic in topics]
            if not conns:
                return
            done = 0
            peek = {c.id: starts_with_header(reader.typestore, c.msgtype) for c in conns}
            stream = reader.messages(connections=conns)
            while True:
                try:
                    conn, t, raw = next(stream)
                except StopIteration:
                    break
                except Exception as exc:  # noqa: BLE001 (rosbags' errors on a damaged chunk end its iterator)
                    self._stop_damaged(exc, sum(c.msgcount for c in conns) - done)
                    break
                if len(raw) > MAX_RECORD_BYTES:
                    raise SourceError(f"{self.path}: a message on {conn.topic} of {len(raw)} bytes exceeds the limit of {MAX_RECORD_BYTES}")
                done += 1
                yield RawMessage(conn.topic, int(t), functools.partial(reader.deserialize, raw, conn.msgtype),
                                 functools.partial(ros1_stamp, raw) if peek[conn.id] else None)
        finally:
            reader.close()


def starts_with_header(store: Any, msgtype: str) -> bool:
    """Whether a type's first field is a std_msgs Header (its stamp can then be read without decoding)."""
    try:
        fields = store.fielddefs[normalize_type(msgtype)][1]
    except (KeyError, AttributeError):
        return False
    return bool(fields) and fields[0][1][-1] in ("std_msgs/msg/Header", "std_msgs/Header")
