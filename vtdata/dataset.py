"""``vtdata.open``: one way to read stores, for PyTorch, pandas and Jupyter.

A :class:`Dataset` spans one store or several (a glove store plus DAgger rounds). Tables are read
through pyarrow datasets with filters pushed down (one row group per session), images by random
access through the frames' shard offsets, and training samples stream from the WebDataset shards.
"""

from __future__ import annotations

import functools
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from vtdata.images import decode_rgb
from vtdata.layout import store_layout_of
from vtdata.names import BadName, check_session_ids
from vtdata.store import remote
from vtdata.store.copy import local_file
from vtdata.store.manifest import MANIFEST, load_manifest
from vtdata.store.reader import SessionFrames, ShardFiles, StatsIndex, session_locations, shard_sources
from vtdata.store.remote import is_url, store_root
from vtdata.tables import table_schema

FILTER_KEYS = {"split": "split", "task": "task_id", "session": "session_id", "round": "round"}


class StoreError(ValueError):
    pass


@dataclass(frozen=True)
class Store:
    """One store: a folder, or a URL on object storage (:mod:`vtdata.store.remote`)."""

    root: Path | str
    manifest: dict

    def files(self, kind: str) -> list[str]:
        """Local paths of the ``kind`` table's parts (a remote store's are fetched into the cache)."""
        return [str(local_file(self.root, t)) for t in self.manifest["tables"] if t["kind"] == kind]

    def shards(self, split: str | None = None) -> list[dict]:
        """The manifest's shard entries with their ``path`` (a URL for a remote store)."""
        return [dict(s, path=self.path(s["name"])) for s in self.manifest["shards"] if split in (None, s["split"])]

    def path(self, name: str) -> str:
        return remote.join(self.root, name)


def open(paths: str | Path | Sequence[str | Path]) -> Dataset:  # noqa: A001 (vtdata.open reads like builtins' open)
    """A :class:`Dataset` over one store or several."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    stores, seen = [], set()
    for p in paths:
        root = store_root(p)
        key = root if is_url(root) else root.resolve()
        if key in seen:
            continue  # the same store twice would count its sessions twice
        seen.add(key)
        manifest = load_manifest(root)
        if manifest is None:
            raise StoreError(f"{root}: no {MANIFEST} here; not a vtdex store (make one with `vtdata ingest`)")
        stores.append(Store(root, manifest))
    if not stores:
        raise StoreError("vtdata.open: no store given")
    return Dataset(stores)


class Dataset:
    def __init__(self, stores: list[Store]):
        self.stores = stores
        self.layout = store_layout_of(stores[0].manifest)
        self._shards = ShardFiles()

    # -- tables --------------------------------------------------------------------------------------
    def _dataset(self, kind: str) -> pads.Dataset | None:
        files = [f for s in self.stores for f in s.files(kind)]
        if not files:
            return None
        return pads.dataset(files, schema=table_schema(kind), format="parquet")

    @functools.cached_property
    def sessions(self) -> pd.DataFrame:
        """One row per session over all stores, with the store it lives in."""
        parts = []
        for s in self.stores:
            files = s.files("sessions")
            if files:
                t = pa.concat_tables([pq.read_table(f, schema=table_schema("sessions")) for f in files])
                _check_ids(t["session_id"], f"{s.root}: sessions table")
                t = t.to_pandas()
                t["store"] = str(s.root)
                parts.append(t)
        if not parts:
            return pd.DataFrame(columns=[*table_schema("sessions").names, "store"])
        df = pd.concat(parts, ignore_index=True)
        return df.set_index("session_id", drop=False)

    def frames(self, columns: Sequence[str] | None = None, filter: dict | None = None, pandas: bool = False):  # noqa: A002
        """The frames table (no image bytes), filtered by ``split``, ``task`` (name or id), ``session``,
        ``source`` (source path) or ``round``. A pyarrow Table, or pandas with ``pandas=True``."""
        ds = self._dataset("frames")
        if ds is None:
            table = table_schema("frames").empty_table()
        else:
            table = ds.to_table(columns=list(columns) if columns else None, filter=self._expression(filter or {}))
            if "session_id" in table.column_names:
                _check_ids(table["session_id"], f"{self}: frames table")
        return table.to_pandas() if pandas else table

    def iter_frames(self, columns: Sequence[str] | None = None, filter: dict | None = None, batch_size: int = 65536):  # noqa: A002
        """Record batches of the frames table: bounded memory however large the store."""
        ds = self._dataset("frames")
        if ds is not None:
            yield from ds.to_batches(columns=list(columns) if columns else None, filter=self._expression(filter or {}),
                                     batch_size=batch_size)

    def _expression(self, filter: dict):  # noqa: A002
        expr = None
        for key, value in filter.items():
            if key == "source":
                ids = self.sessions.loc[self.sessions.source_path.isin(_as_list(value)), "session_id"].tolist()
                key, value = "session", ids
            if key == "task":
                from vtdata.tasks import task_info

                value = [task_info(v).id if isinstance(v, str) else int(v) for v in _as_list(value)]
            if key not in FILTER_KEYS:
                raise KeyError(f"unknown frame filter {key!r}; expected one of {', '.join([*FILTER_KEYS, 'source'])}")
            e = pc.field(FILTER_KEYS[key]).isin(_as_list(value))
            expr = e if expr is None else expr & e
        return expr

    def stream(self, session: str, name: str = "tactile") -> tuple[np.ndarray, np.ndarray]:
        """A full-rate stream of one session: (timestamps_ns on the camera clock, values[n, d])."""
        ds = self._dataset("streams")
        if ds is None:
            raise KeyError(f"no streams in {self}")
        t = ds.to_table(columns=["timestamp_ns", "values"],
                        filter=(pc.field("session_id") == session) & (pc.field("stream") == name))
        if t.num_rows == 0:
            self._session_row(session)
            names = pc.unique(ds.to_table(columns=["stream"], filter=pc.field("session_id") == session)["stream"])
            valid = ", ".join(repr(n) for n in sorted(names.to_pylist())) or "none"
            raise KeyError(f"session {session} has no stream {name!r}; its streams: {valid}")
        values = t["values"].combine_chunks()
        width = len(values[0]) if len(values) else 0
        return t["timestamp_ns"].to_numpy(), np.asarray(values.flatten(), np.float32).reshape(-1, width)

    # -- random access -------------------------------------------------------------------------------
    def _session_row(self, session: str) -> pd.Series:
        if session not in self.sessions.index:
            raise KeyError(f"unknown session {session!r}; this dataset has {len(self.sessions)} sessions")
        return self.sessions.loc[session]

    @functools.cache  # noqa: B019 (a dataset lives as long as its caches should)
    def _frames_index(self, root: str) -> StatsIndex:
        """The frames row groups of the store at ``root`` by session (from the Parquet statistics)."""
        return StatsIndex(self._store(root).files("frames"), "session_id")

    def _store(self, root: str) -> Store:
        return next(s for s in self.stores if str(s.root) == root)

    def session_frames(self, session: str) -> SessionFrames:
        """Where one session's frames are (shards, offsets, keys) and their ``has_mask`` column, in frame
        order; reads only that session's row group, never the whole table (cached)."""
        return self._locations(session)

    @functools.cache  # noqa: B019
    def _locations(self, session: str) -> SessionFrames:
        root = str(self._session_row(session)["store"])
        return session_locations(self._store(root), self._frames_index(root), session, columns=["has_mask"])

    def image_bytes(self, session: str, index: int) -> bytes:
        """The stored JPEG of frame ``index`` of ``session``."""
        loc = self._locations(session)
        loc.check(session, index)
        if loc.size[index] == 0:
            raise KeyError(f"session {session} frame {index} was stored without an image (a store without camera)")
        return self._shards.read(loc.paths[loc.shard[index]], loc.offset[index], loc.size[index])

    def member_bytes(self, session: str, index: int, ext: str) -> bytes | None:
        """Shard member ``ext`` (``mask.png``, ``tactile.npy``, ...) of frame ``index``; None if it has none."""
        loc = self._locations(session)
        loc.check(session, index)
        return self._shards.member(loc.paths[loc.shard[index]], f"{loc.keys[index]}.{ext}")

    def image(self, session: str, index: int, camera: str | None = None) -> np.ndarray:
        """Frame ``index`` of ``session`` as RGB uint8 (H, W, 3), read directly at its shard offset. With
        ``camera`` (a profile's ``camera_NAME`` role): that camera's picture of the frame -- RGB uint8, or
        for a depth camera its values (uint16 or float32, (H, W))."""
        where = f"session {session} frame {index}"
        if camera is None:
            return decode_rgb(self.image_bytes(session, index), where=where)
        if (jpg := self.member_bytes(session, index, f"{camera}.jpg")) is not None:
            return decode_rgb(jpg, where=f"{where} camera {camera}")
        if (npy := self.member_bytes(session, index, f"{camera}.npy")) is not None:
            return np.load(io.BytesIO(npy), allow_pickle=False)
        raise KeyError(f"{where} has no picture of camera {camera!r} (none within tolerance, or no such camera: "
                       "the profile's camera_NAME roles name them)")

    # -- summaries -----------------------------------------------------------------------------------
    def stats(self, task: str | int | None = None) -> dict:
        """Frames, durations, per-sensor activation frequency and contact-segment durations per sensor;
        over the sessions of one ``task`` (name or id) when given."""
        n_sensors = len(self.layout)
        active = np.zeros(n_sensors)
        total = 0
        segments: list[list[float]] = [[] for _ in range(n_sensors)]
        sessions = self.sessions
        if task is not None:
            from vtdata.tasks import task_info

            tid = task_info(task).id if isinstance(task, str) else int(task)
            sessions = sessions[sessions.task_id.astype("Int64") == tid]
        for sid in sessions.session_id:
            f = self.frames(columns=["timestamp_ns", "tactile"], filter={"session": [sid]})
            if f.num_rows == 0:
                continue
            t = f["timestamp_ns"].to_numpy()
            if n_sensors == 0 or f["tactile"].null_count == f.num_rows:  # a store or session without touch
                total += len(t)
                continue
            tac = np.asarray(f["tactile"].combine_chunks().flatten(), np.uint8).reshape(-1, n_sensors)
            active += tac.sum(axis=0)
            total += len(t)
            dt = np.median(np.diff(t)) / 1e9 if len(t) > 1 else 0.0
            for k in range(n_sensors):
                segments[k].extend((_runs(tac[:, k]) * dt).tolist())
        dur = sessions.duration_s.astype(float) if len(sessions) else pd.Series(dtype=float)
        return {
            "sessions": len(sessions), "frames": int(total),
            "duration_s": float(dur.sum()), "session_duration_s": dur.describe().to_dict(),
            "activation_frequency": pd.Series(active / max(total, 1), index=self.layout.names),
            "contact_segments_s": {name: np.asarray(seg) for name, seg in zip(self.layout.names, segments)},
        }

    def __len__(self) -> int:
        return sum(s.manifest.get("counts", {}).get("frames", 0) for s in self.stores)

    def __repr__(self) -> str:
        roots = ", ".join(str(s.root) for s in self.stores)
        return f"Dataset({roots}: {len(self.sessions)} sessions, {len(self)} frames)"

    def close(self) -> None:
        """Close the shard files kept open for random access."""
        self._shards.close()

    # -- training --------------------------------------------------------------------------------------
    def torch(self, split: str = "train", **kwargs):
        """A PyTorch-ready iterable over ``split`` (see :func:`vtdata.loader.make_loader`)."""
        from vtdata.loader import make_loader

        sources = shard_sources(self.stores, split)
        if not sources:
            raise StoreError(f"{self}: no shards in split {split!r}")
        return make_loader(sources, **kwargs)

    # -- views -----------------------------------------------------------------------------------------
    def _repr_html_(self) -> str:
        from vtdata.display import dataset_html

        return dataset_html(self)

    def session(self, session_id: str):
        """A :class:`vtdata.display.SessionView` of one session (HTML in Jupyter, text elsewhere)."""
        from vtdata.display import SessionView

        return SessionView(self, session_id)


def _check_ids(ids, where: str) -> None:
    """Session ids name files (attention figures, exports): a store is refused whole if one is not valid."""
    try:
        check_session_ids(ids, where)
    except BadName as e:
        raise StoreError(f"{e} (a damaged or tampered store: nothing is read from it)") from None


def _runs(x: np.ndarray) -> np.ndarray:
    """Lengths of runs of ones."""
    padded = np.concatenate([[0], x.astype(np.int8), [0]])
    d = np.diff(padded)
    return np.flatnonzero(d == -1) - np.flatnonzero(d == 1)


def _as_list(value) -> list:
    return list(value) if isinstance(value, (list, tuple, set, np.ndarray, pd.Series)) else [value]

