"""Pass 1's small streams: a recording's camera stamps and its tactile, joint and action messages read into
compact columns, one :class:`Stream` per role (:func:`collect`), invalid messages dropped and counted.

Compact columns: a Python int or small array per message would cost ~10x the bytes on long sessions.
"""

from __future__ import annotations

import dataclasses
import json
from array import array
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from vtdata.ingest.options import IngestOptions
from vtdata.layout import Layout
from vtdata.readers.payload import PayloadError, get, values_at
from vtdata.readers.records import Tactile

ROLES = ("camera", "tactile", "joints", "actions", "session_info", "camera_info")
"""The roles pass 1 reads (camera: stamps only)."""


class Rows:
    """Append-only float32 rows of a fixed width, stored in numpy blocks."""

    def __init__(self, width: int, block: int = 8192):
        self.width, self.block = width, block
        self._blocks: list[np.ndarray] = []
        self._n = 0

    def append(self, row: np.ndarray) -> None:
        if self._n % self.block == 0:
            self._blocks.append(np.empty((self.block, self.width), np.float32))
        self._blocks[-1][self._n % self.block] = row
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def array(self) -> np.ndarray:
        if not self._blocks:
            return np.zeros((0, self.width), np.float32)
        return np.concatenate(self._blocks)[: self._n]


def _stamp(rec) -> int:
    return rec.stamp_ns if rec.stamp_ns is not None else rec.log_ns


class Stream:
    """One role's messages in arrival order: the stamp (header stamp, else log time), the log time, whether
    the message had a header stamp and, for a stream of values, a float32 row of :attr:`width` values."""

    def __init__(self, width: int | None = None) -> None:
        self.stamp, self.log, self.header = array("q"), array("q"), array("b")
        self.rows: Rows | None = None if width is None else Rows(width)

    @property
    def width(self) -> int | None:
        """The values per message (None: no values yet, or a stream of stamps only)."""
        return None if self.rows is None else self.rows.width

    def start(self, width: int) -> None:
        """Take rows of ``width`` values from now on (streams whose first message sets the width)."""
        self.rows = Rows(width)

    def add(self, rec, row: np.ndarray | None = None) -> bool:
        """Append ``rec``'s times (and ``row``); False, appending nothing, when ``row`` is not :attr:`width` long."""
        if row is not None:
            if self.rows is None or row.shape != (self.rows.width,):
                return False
            self.rows.append(row)
        self.stamp.append(_stamp(rec))
        self.log.append(rec.log_ns)
        self.header.append(rec.stamp_ns is not None)
        return True

    def __len__(self) -> int:
        return len(self.stamp)

    def finite(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, int]:
        """(stamps, log times, rows, how many rows were dropped) as arrays, without the rows holding NaN/inf;
        rows None for a stream without values."""
        stamp, log = np.asarray(self.stamp, np.int64), np.asarray(self.log, np.int64)
        if self.rows is None:
            return stamp, log, None, 0
        v = self.rows.array()
        ok = np.isfinite(v).all(axis=1)
        if ok.all():
            return stamp, log, v, 0
        return stamp[ok], log[ok], v[ok], int((~ok).sum())


@dataclass
class Collected:
    """What :func:`collect` read: a stream per role, the session info and camera info, the roles lost."""

    camera: Stream
    tactile: Stream
    joints: Stream
    actions: Stream
    session_info: dict = field(default_factory=dict)
    session_info_topic: str | None = None
    camera_info: dict | None = None
    roles_lost: list[str] = field(default_factory=list)


def tactile_fields(opts: IngestOptions) -> tuple[str, ...]:
    """The profile's tactile field paths (empty: the message's raw/data array)."""
    if not opts.profile:
        return ()
    from vtdata.profiles import load_profile

    role = load_profile(opts.profile).roles.get("tactile")
    return role.fields if role else ()


def collect(source, roles: dict[str, str], layout: Layout, opts: IngestOptions, counts: dict,
            warnings: list[str]) -> Collected:
    """Read every message of :data:`ROLES` (camera: stamps only) into its stream. A tactile message of the
    wrong length, a joint state of another length than the first one's names, an action of another length
    than the first action's (or none) is dropped and counted in ``counts`` (``tactile_wrong_length``,
    ``joints_bad``, ``actions_bad``), with a warning the first time where the report says why."""
    n = len(layout)
    out = Collected(Stream(), Stream(n), Stream(), Stream())
    wanted = {r: t for r, t in roles.items() if r in ROLES}
    fields = tactile_fields(opts)
    if fields and "tactile" in wanted:  # values from named fields of any message type: read the message itself
        wanted["tactile_fields"] = wanted.pop("tactile")
    seen: Counter = Counter()  # messages read per role (valid or not): a role with none read is lost
    for rec in source.read(wanted, stamps_only=frozenset({"camera"})):
        seen[rec.role] += 1
        if rec.role == "tactile_fields":
            try:
                values = values_at(rec.payload, fields)
            except (PayloadError, TypeError, ValueError) as exc:
                if counts["tactile_wrong_length"] == 0:
                    warnings.append(f"{source.path}: topic {rec.topic}: the profile's tactile fields cannot be read "
                                    f"({exc}); such messages are dropped")
                counts["tactile_wrong_length"] += 1
                continue
            rec = dataclasses.replace(rec, role="tactile", payload=Tactile(values, None))
        if rec.role == "camera":
            out.camera.add(rec)
        elif rec.role == "tactile":
            v = np.asarray(rec.payload.values, dtype=np.float32)
            if not out.tactile.add(rec, v):  # NaN/inf rows are dropped later, all at once (Stream.finite)
                if counts["tactile_wrong_length"] == 0:
                    warnings.append(f"{source.path}: topic {rec.topic}: tactile array of length {v.size}, expected {n} "
                                    f"(layout {layout.id}); such messages are dropped")
                counts["tactile_wrong_length"] += 1
        elif rec.role == "joints":
            if out.joints.width is None:
                out.joints.start(len(rec.payload.names))
            if not out.joints.add(rec, np.asarray(rec.payload.position, dtype=np.float32)):
                counts["joints_bad"] += 1
        elif rec.role == "actions":  # the decoded message: JointState (position) or Float32MultiArray (data)
            try:
                a = np.asarray(get(rec.payload, "position", "data"), dtype=np.float32).reshape(-1)
            except (PayloadError, TypeError, ValueError):
                a = np.zeros(0, np.float32)
            if out.actions.width is None and a.size:
                out.actions.start(a.size)
            if not out.actions.add(rec, a):
                if counts["actions_bad"] == 0:
                    warnings.append(f"{source.path}: topic {rec.topic}: an action of {a.size} values, expected "
                                    f"{out.actions.width or 'at least one'}; such messages are dropped")
                counts["actions_bad"] += 1
        elif rec.role == "session_info":
            try:
                out.session_info, out.session_info_topic = json.loads(rec.payload), rec.topic
            except (TypeError, json.JSONDecodeError):
                warnings.append(f"{source.path}: topic {rec.topic}: session info is not JSON; ignored")
        elif rec.role == "camera_info":
            out.camera_info = {"width": rec.payload.width, "height": rec.payload.height,
                               "k": list(map(float, rec.payload.k))}
    out.roles_lost = roles_lost(source, wanted, seen, warnings)
    return out


def roles_lost(source, wanted: dict[str, str], seen: Counter, warnings: list[str]) -> list[str]:
    """The roles whose topic the recording lists with messages of which pass 1 read none (a summary that
    names a channel differently from its chunks, every payload undecodable...), each with a warning: the
    session is stored without them, and the run's exit status says so."""
    lost = []
    for role, topic in wanted.items():
        listed = int(source.counts.get(topic, 0) or 0)
        if listed and not seen[role]:
            name = "tactile" if role == "tactile_fields" else role
            lost.append(name)
            warnings.append(f"{source.path}: topic {topic} ({name}): the recording lists {listed} messages but none "
                            f"could be read; the session is stored without its {name}")
    return sorted(lost)
