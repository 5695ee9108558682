"""How sessions get their split (train or val): a seeded hash of a key, so that the same seed gives the
same assignment whatever else the store holds. Ingest splits by session (:func:`split_for`);
``vtdata resplit`` by session, task or subject (:func:`assign_splits`)."""

from __future__ import annotations

import hashlib
from collections.abc import Collection, Mapping

SPLIT_BY = ("session", "task", "subject")
"""What ``vtdata resplit --by`` keeps together: a session, every session of a task, of a subject."""


def split_hash(seed: int, key: str) -> float:
    """The hash of ``seed:key`` as a number in [0, 1)."""
    return int(hashlib.sha256(f"{seed}:{key}".encode()).hexdigest()[:8], 16) / 2**32


def split_for(session_id: str, seed: int, val_fraction: float, others: Collection[str] = (), last: bool = False,
              fixed: str | None = None) -> str:
    """Seeded hash split: a session is never split, and the same seed gives the same assignment; ``fixed``
    (``--split``) puts the session there instead.

    A session is val when the hash of ``seed:session_id`` falls below ``val_fraction``. A small store could
    draw no val session at all (4 sessions at 0.25: about one store in three), so when ``val_fraction > 0``,
    the run's ``last`` recording goes to val if none of ``others`` (the splits of the sessions already in
    the store and of those assigned before it in the same run; only whether there is one and whether one
    is val counts) is val but there is one: a store of two or more sessions then has a val session. A hash
    split that has a val session is never changed, and deterministic inputs give deterministic splits.
    A session keeps the split it was stored with on later appends (ingest skips stored sessions, and the
    split is in its shard and rows); so a promotion only ever adds a val session. If the run's last
    recording is already stored or fails, the next run that adds a session makes up for it.
    """
    if fixed is not None:
        return fixed
    if split_hash(seed, session_id) < val_fraction or (last and val_fraction > 0 and others and "val" not in others):
        return "val"
    return "train"


def assign_splits(keys: Mapping[str, str], seed: int, val_fraction: float) -> dict[str, str]:
    """The split of each session of ``keys`` (session id -> its group's key: itself, its task, its
    subject): a group is val when :func:`split_hash` of ``seed`` and its key falls below ``val_fraction``.
    With ``val_fraction > 0`` and two or more groups, and no group drawn val, the group of the lowest hash
    goes to val (as ingest's promotion does: a store of two groups or more then has a val split); with
    every group drawn val, the group of the highest hash stays train."""
    groups = sorted(set(keys.values()), key=lambda k: (split_hash(seed, k), k))
    val = {k for k in groups if split_hash(seed, k) < val_fraction}
    if val_fraction > 0 and len(groups) >= 2 and not val:
        val = {groups[0]}
    if len(groups) >= 2 and len(val) == len(groups):
        val.discard(groups[-1])
    return {sid: "val" if key in val else "train" for sid, key in keys.items()}
