"""The backend-neutral part of a recording source: stats, errors, role filtering, payload extraction.

Backends (:mod:`.mcap_reader`, :mod:`.rosbags_reader`) only list topics/counts and stream
:class:`RawMessage` tuples whose ``decode`` is called lazily, so filtering by topic costs no decoding
and a message that fails to decode is counted and skipped instead of ending the read.
"""

from __future__ import annotations

import copy
import hashlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from vtdata.readers.payload import PayloadError, extract
from vtdata.readers.records import Image, Origin, Record

#: Largest single record (message, chunk, row) a reader will allocate; a larger one is refused.
MAX_RECORD_BYTES = 512 * 2**20
#: Warnings kept per source (the rest are counted in one closing line).
MAX_WARNINGS = 50


class SourceError(Exception):
    """A recording cannot be read; the message names the file and what was expected/found."""


@dataclass
class ReadStats:
    truncated: bool = False
    repaired: bool = False
    messages_lost: int = 0
    chunks_skipped: int = 0
    undecodable: int = 0
    warnings: list[str] = field(default_factory=list)
    _dropped_warnings: int = field(default=0, repr=False)

    def warn(self, text: str) -> None:
        """Add a warning once; beyond MAX_WARNINGS only count them."""
        if text in self.warnings:
            return
        if len(self.warnings) < MAX_WARNINGS:
            self.warnings.append(text)
        else:
            self._dropped_warnings += 1
            more = f"... and {self._dropped_warnings} more warnings"
            if self.warnings[-1].startswith("... and "):
                self.warnings[-1] = more
            else:
                self.warnings.append(more)


class RawMessage(NamedTuple):
    """A message not yet decoded: ``decode()`` raises when the bytes cannot be deserialised."""

    topic: str
    log_ns: int
    decode: Callable[[], Any]
    stamp: Callable[[], int] | None = None  # the header stamp without decoding (types that start with a Header)


@dataclass
class TopicScan:
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None

    def add(self, t: int) -> None:
        self.count += 1
        self.first_ns = t if self.first_ns is None else min(self.first_ns, t)
        self.last_ns = t if self.last_ns is None else max(self.last_ns, t)

    @property
    def rate_hz(self) -> float | None:
        if self.count < 2 or not self.last_ns or self.last_ns == self.first_ns:
            return None
        return (self.count - 1) * 1e9 / (self.last_ns - self.first_ns)


class Source:
    """One recording (a file or a rosbag2 directory). Subclasses implement :meth:`_messages`."""

    format: str = ""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.topics: dict[str, str] = {}
        self.counts: dict[str, int] = {}
        self.stats = ReadStats()
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self._baseline = ReadStats()  # what opening found; every read starts from it

    # -- what a backend provides ------------------------------------------------------------------
    def files(self) -> list[Path]:
        """The files holding the data (sha256 covers exactly these, sorted)."""
        return [self.path]

    def _messages(self, topics: set[str] | None) -> Iterator[RawMessage]:
        """Messages of ``topics`` (all when None) in file/arrival order, updating ``self.stats``."""
        raise NotImplementedError

    # -- shared API -------------------------------------------------------------------------------
    def sha256(self) -> str:
        h = hashlib.sha256()
        for f in sorted(self.files()):
            with open(f, "rb") as fh:
                while block := fh.read(1 << 20):
                    h.update(block)
        return h.hexdigest()

    def duration_ns(self) -> int:
        if self.start_ns is None or self.end_ns is None:
            return 0
        return max(0, int(self.end_ns - self.start_ns))

    def _opened(self, baseline: ReadStats | None = None) -> None:
        """Called by backends at the end of opening: ``baseline`` (default: the stats so far) is what
        every read starts from, so a read re-derives damage without counting it twice."""
        if not sum(self.counts.values()):
            for stats in {id(s): s for s in (self.stats, baseline) if s is not None}.values():
                stats.warn(f"{self.path}: the recording holds no messages (topics: {', '.join(sorted(self.topics)) or 'none'})")
        self._baseline = copy.deepcopy(self.stats if baseline is None else baseline)

    def _restart_stats(self) -> None:
        for name, value in vars(copy.deepcopy(self._baseline)).items():
            setattr(self.stats, name, value)

    def read(self, roles: Mapping[str, str], stamps_only: frozenset[str] = frozenset()) -> Iterator[Record]:
        """Records of the given roles ({role: topic}), streamed in file/arrival order.

        Roles in ``stamps_only`` yield records without a payload, their stamps read from the bytes
        where the backend can (no decoding)."""
        by_topic: dict[str, list[str]] = {}
        for role, topic in roles.items():
            if topic not in self.topics:
                raise SourceError(
                    f"{self.path}: role {role!r} asks for topic {topic!r}, which this recording does not have; "
                    f"topics: {', '.join(sorted(self.topics)) or 'none'}"
                )
            by_topic.setdefault(topic, []).append(role)
        return self._read(by_topic, {t for t, rs in by_topic.items() if set(rs) <= stamps_only})

    def _read(self, by_topic: dict[str, list[str]], peek: set[str]) -> Iterator[Record]:
        self._restart_stats()
        index: dict[str, int] = {}  # each message's position on its topic, for naming it later
        for raw in self._messages(set(by_topic)):
            index[raw.topic] = index.get(raw.topic, -1) + 1
            if raw.stamp is not None and raw.topic in peek:
                try:
                    stamp = raw.stamp()
                except (ValueError, IndexError, TypeError) as exc:
                    self.stats.undecodable += 1
                    self.stats.warn(f"{self.path}: a message on {raw.topic} has no readable header ({exc}); skipped")
                    continue
                for role in by_topic[raw.topic]:
                    yield Record(role, raw.topic, int(raw.log_ns), stamp, None)
                continue
            try:
                msg = raw.decode()
            except Exception as exc:  # noqa: BLE001 (every deserialiser fails its own way)
                self.stats.undecodable += 1
                self.stats.warn(f"{self.path}: a message on {raw.topic} does not decode ({type(exc).__name__}: {exc}); skipped")
                continue
            for role in by_topic[raw.topic]:
                try:
                    payload, stamp = extract(role, msg)
                except PayloadError as exc:
                    self.stats.undecodable += 1
                    self.stats.warn(f"{self.path}: {raw.topic}: {exc}; skipped")
                    continue
                if type(payload) is Image:
                    payload.origin = Origin(self.path, raw.topic, index[raw.topic],
                                            int(raw.log_ns) if stamp is None else stamp, self.stats.warn)
                yield Record(role, raw.topic, int(raw.log_ns), stamp, payload)

    def _stop_damaged(self, exc: BaseException, remaining: int, where: Path | None = None) -> None:
        """A backend's iterator died on damaged data: count what it did not deliver as lost."""
        self.stats.messages_lost += max(0, remaining)
        self.stats.warn(f"{where or self.path}: damaged data ends the read ({type(exc).__name__}: {exc}); "
                        f"{max(0, remaining)} messages of the requested topics not read")

    def scan(self) -> dict[str, TopicScan]:
        """Walk every message without decoding: per-topic count and first/last log time (fills stats)."""
        self._restart_stats()
        out = {t: TopicScan() for t in self.topics}
        for raw in self._messages(None):
            out.setdefault(raw.topic, TopicScan()).add(int(raw.log_ns))
        return out

    def close(self) -> None:
        """Release temporary files (decompressed bags); reading again after close is not supported."""

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.format} {self.path} {sum(self.counts.values())} messages>"
