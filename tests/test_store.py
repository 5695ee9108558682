"""vtdata.Writer: atomic, deterministic stores that validate; failures never corrupt what was written."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.records import session_record
from vtdata.store import Frame, Writer
from vtdata.store.record import SessionRecord
from vtdata.store.shard import npy_bytes, ustar_header
from vtdata.store.validate import validate_store
from vtdata.store.writer import STREAM_ROWS
from vtdata.tables import table_schema


def _frames(n: int, seed: int, side: int = 32):
    rng = np.random.default_rng(seed)
    for i in range(n):
        img = rng.integers(0, 255, (side, side, 3), dtype=np.uint8)
        tac = (rng.random(20) > 0.7).astype(np.uint8)
        raw = rng.random(20).astype(np.float32)
        yield Frame({"timestamp_ns": i * 33_000_000, "tactile": tac.tolist(), "tactile_raw": raw.tolist(), "task_id": 0},
                    {"jpg": cv2.imencode(".jpg", img)[1].tobytes(), "tactile.npy": npy_bytes(tac), "json": b"{}"})


def _broken(error: Exception):
    """Five good frames, then ``error`` (a decoder crashing mid-session)."""
    yield from _frames(5, 9)
    raise error


def _session(sid: str, split: str = "train", **overrides) -> SessionRecord:
    return session_record(sid, kind="sim", split=split, **overrides)


class _RowWith(SessionRecord):
    """A record whose row carries a column the schema lacks (a dataclass refuses an unknown field, so the
    writer's own check of the row is reached only through ``row()``)."""

    def __init__(self, record: SessionRecord, **extra):
        super().__init__(**record.row())
        self._extra = extra

    def row(self) -> dict:
        return dict(super().row(), **self._extra)


def _ids(k: int) -> list[str]:
    return [hashlib.sha256(str(i).encode()).hexdigest()[:16] for i in range(k)]


def _write(root, shard_bytes=40_000):
    with Writer(root, shard_bytes=shard_bytes) as w:
        for j, sid in enumerate(_ids(4)):
            w.add_session(_session(sid, "val" if j == 3 else "train"), _frames(30, j))


def _digest(root) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def test_store_validates_and_is_deterministic(tmp_path):
    _write(tmp_path / "a")
    _write(tmp_path / "b")
    assert validate_store(tmp_path / "a") == []
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    doc = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert doc["counts"]["frames"] == 120 and len(doc["sessions"]) == 4
    assert {s["split"] for s in doc["shards"]} == {"train", "val"}
    assert len([s for s in doc["shards"] if s["split"] == "train"]) >= 2  # shards close at the target size


def test_one_row_group_per_session_and_offsets_point_at_jpegs(tmp_path):
    _write(tmp_path, shard_bytes=10**9)
    parts = [pq.ParquetFile(f) for f in sorted((tmp_path / "tables" / "frames").glob("*.parquet"))]
    assert [p.num_row_groups for p in parts] == [3, 1]  # train (3 sessions) published, then val (1)
    for p in parts:
        ids = [p.read_row_group(i, columns=["session_id"]).column(0).unique().to_pylist() for i in range(p.num_row_groups)]
        assert all(len(i) == 1 for i in ids) and len({i[0] for i in ids}) == p.num_row_groups
    table = [r for p in parts for r in p.read().to_pylist()]
    for row in table[::17]:
        with open(tmp_path / row["shard"], "rb") as fh:
            fh.seek(row["image_offset"])
            data = fh.read(row["image_bytes"])
        assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (32, 32, 3)
    with tarfile.open(tmp_path / table[0]["shard"]) as tar:
        m = tar.getmembers()[0]
        assert m.mtime == 0 and "." not in m.name.split(".", 1)[0]


def test_failing_session_leaves_earlier_sessions_intact(tmp_path):
    ids = _ids(3)

    with pytest.raises(RuntimeError), Writer(tmp_path, shard_bytes=10**9) as w:
        w.add_session(_session(ids[0]), _frames(10, 0))
        w.close()  # publish the first session
        w.add_session(_session(ids[1]), _broken(RuntimeError("decoder crashed")))
    assert validate_store(tmp_path) == []
    doc = json.loads((tmp_path / "manifest.json").read_text())
    assert doc["sessions"] == [ids[0]] and doc["counts"]["frames"] == 10
    assert not list((tmp_path / "shards").glob(".*"))  # no temporary left behind


def test_rewind_keeps_the_shard_usable(tmp_path):
    ids = _ids(3)

    with Writer(tmp_path, shard_bytes=10**9) as w:
        w.add_session(_session(ids[0]), _frames(10, 0))
        with pytest.raises(ValueError):
            w.add_session(_session(ids[1]), _broken(ValueError("bad frame")))
        w.add_session(_session(ids[2]), _frames(7, 2))
    assert validate_store(tmp_path) == []
    doc = json.loads((tmp_path / "manifest.json").read_text())
    assert doc["sessions"] == [ids[0], ids[2]] and doc["counts"]["frames"] == 17


def _streams(sid: str, n: int) -> pa.Table:
    rng = np.random.default_rng(n)
    t = np.arange(n, dtype=np.int64) * 5_000_000
    return pa.table({"session_id": [sid] * n, "stream": ["tactile"] * n, "timestamp_ns": t, "stamp_ns": t + 7,
                     "values": list(rng.random((n, 20), dtype=np.float32))}, schema=table_schema("streams"))


def _staged_files(root) -> list:
    return list((root / "tables" / "streams").glob(".staged-*"))


def test_staged_streams_publish_the_same_bytes_as_streams_in_memory(tmp_path):
    ids = _ids(2)
    n = STREAM_ROWS * 2 + 1234  # several row groups per session
    for name, stage in (("memory", False), ("staged", True)):
        with Writer(tmp_path / name, shard_bytes=10**9) as w:
            for j, sid in enumerate(ids):
                streams = _streams(sid, n + j)
                w.add_session(_session(sid), _frames(5, j), w.stage_streams(streams) if stage else streams)
                assert len(_staged_files(tmp_path / name)) == (j + 1 if stage else 0)  # held until published
        assert _staged_files(tmp_path / name) == []
    assert _digest(tmp_path / "memory") == _digest(tmp_path / "staged")
    part = pq.ParquetFile(tmp_path / "staged" / "tables" / "streams" / "part-000000.parquet")
    sizes = [part.metadata.row_group(i).num_rows for i in range(part.num_row_groups)]
    assert sizes == [STREAM_ROWS, STREAM_ROWS, 1234, STREAM_ROWS, STREAM_ROWS, 1235]
    got = part.read()
    assert got.equals(pa.concat_tables([_streams(sid, n + j) for j, sid in enumerate(ids)]))


def test_staged_streams_of_a_failed_or_unused_session_are_removed(tmp_path):
    ids = _ids(2)

    with Writer(tmp_path, shard_bytes=10**9) as w:
        with pytest.raises(ValueError):
            w.add_session(_session(ids[0]), _broken(ValueError("bad frame")), w.stage_streams(_streams(ids[0], 100)))
        assert _staged_files(tmp_path) == []
        w.add_session(_session(ids[1]), _frames(3, 1), w.stage_streams(_streams(ids[1], 100)))
        w.stage_streams(_streams(ids[0], 50))  # planned, never added (the run stopped)
    assert _staged_files(tmp_path) == []
    assert validate_store(tmp_path) == []
    streams = pq.read_table(tmp_path / "tables" / "streams" / "part-000000.parquet")
    assert streams.num_rows == 100 and set(streams["session_id"].to_pylist()) == {ids[1]}


def test_ctrl_c_while_a_session_is_recorded_leaves_no_samples_of_it(tmp_path, monkeypatch):
    """A KeyboardInterrupt after a session's last sample but before the writer records it (building its
    frames table) must not leave that session's samples in a shard that close() then publishes."""
    import vtdata.store.writer as writer_module

    ids = _ids(2)
    with pytest.raises(KeyboardInterrupt), Writer(tmp_path, shard_bytes=10**9) as w:
        w.add_session(_session(ids[0]), _frames(10, 0))

        def interrupted(self):
            raise KeyboardInterrupt

        monkeypatch.setattr(writer_module.FrameRows, "table", interrupted)
        w.add_session(_session(ids[1]), _frames(10, 1))
    assert validate_store(tmp_path) == []  # reports samples of sessions the manifest does not list
    assert json.loads((tmp_path / "manifest.json").read_text())["sessions"] == [ids[0]]


def test_a_failed_publish_leaves_the_previous_store_and_no_temporaries(tmp_path, monkeypatch):
    ids = _ids(2)
    with Writer(tmp_path, shard_bytes=10**9) as w:
        w.add_session(_session(ids[0]), _frames(4, 0))
    before = _digest(tmp_path)

    def disk_full(self, kind, part, tables):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Writer, "_write_table", disk_full)
    with pytest.raises(OSError, match="No space"), Writer(tmp_path, shard_bytes=10**9) as w:
        w.add_session(_session(ids[1]), _frames(4, 1), w.stage_streams(_streams(ids[1], 10)))
    assert validate_store(tmp_path) == []
    assert not list(tmp_path.rglob(".*.tmp*"))
    after = _digest(tmp_path)
    assert {k: v for k, v in after.items() if k in before} == before  # what was published is untouched


def test_appending_and_refusing_duplicates(tmp_path):
    ids = _ids(2)
    with Writer(tmp_path) as w:
        w.add_session(_session(ids[0]), _frames(4, 0))
    with Writer(tmp_path) as w:
        assert w.has_session(ids[0])
        with pytest.raises(ValueError, match="already in"):
            w.add_session(_session(ids[0]), _frames(4, 0))
        w.add_session(_session(ids[1]), _frames(4, 1))
    assert validate_store(tmp_path) == []
    assert json.loads((tmp_path / "manifest.json").read_text())["counts"]["frames"] == 8


def test_validate_reports_corruption(tmp_path):
    _write(tmp_path)
    shard = next((tmp_path / "shards").glob("train-*.tar"))
    data = bytearray(shard.read_bytes())
    data[1000] ^= 0xFF
    shard.write_bytes(bytes(data))
    (tmp_path / "tables" / "sessions").joinpath("part-000000.parquet").unlink()
    problems = validate_store(tmp_path)
    assert any("sha256" in p and shard.name in p for p in problems)
    assert any("missing" in p and "sessions/part-000000" in p for p in problems)


def test_stale_temporaries_of_a_killed_run_are_removed(tmp_path):
    _write(tmp_path)
    stale = tmp_path / "shards" / ".train-000009.tar.tmp"
    stale.write_bytes(b"half a shard")
    with Writer(tmp_path):
        pass
    assert not stale.exists() and validate_store(tmp_path) == []


@pytest.mark.parametrize("name,size", [("k_000001.jpg", 0), ("abcdef0123456789_000042.tactile_raw.npy", 208),
                                       ("x" * 100, 5), ("é.json", 8**11 - 1), ("dir/" + "a" * 100, 3)])
def test_patched_ustar_headers_equal_tarfiles(name, size):
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode, info.uname, info.gname = size, 0, 0o444, "", ""
    assert ustar_header(name, size) == info.tobuf(tarfile.USTAR_FORMAT, "utf-8", "surrogateescape")


@pytest.mark.parametrize("array", [np.zeros(20, np.uint8), np.arange(24, dtype=np.float32), np.ones((3, 4)), np.array(2.5)])
def test_npy_bytes_equal_numpy_save(array):
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    assert npy_bytes(array) == buf.getvalue() and npy_bytes(array) == buf.getvalue()  # cached header too


FIXTURES = Path(__file__).resolve().parent / "fixtures"


def test_every_earlier_schema_version_stays_readable_validatable_and_appendable(tmp_path):
    import shutil

    import vtdata
    from vtdata.store.manifest import SCHEMA_VERSION

    kept = sorted(FIXTURES.glob("store_v*"))
    assert [p.name for p in kept] == [f"store_v{v}" for v in range(1, SCHEMA_VERSION)]  # one per earlier version
    old = FIXTURES / "store_v1"
    assert json.loads((old / "manifest.json").read_text())["schema_version"] == 1
    assert validate_store(old) == []
    ds = vtdata.open(old)
    f = ds.frames(pandas=True)
    assert len(f) == 30 and f.h_ipl.isna().all() and f.state.isna().all()  # columns added in v2 read as null
    assert ds.sessions["seed"].isna().all() and ds.image(ds.sessions.session_id.iloc[0], 3).shape == (24, 24, 3)
    assert next(iter(ds.torch("train", fields=("image", "tactile"), batch_size=5)))["image"].shape == (5, 3, 24, 24)
    ds.close()
    v2 = vtdata.open(FIXTURES / "store_v2")
    assert validate_store(FIXTURES / "store_v2") == [] and len(v2) == 41
    assert v2.sessions["frames_stamp_fallback"].isna().all()  # added in v3: null in a v2 store
    assert v2.sessions["seed"].notna().sum() == 1 and v2.frames(pandas=True).h_ipl.notna().sum() == 6
    assert next(iter(v2.torch("train", fields=("image", "tactile"), batch_size=4)))["tactile"].shape == (4, 20)
    v3 = vtdata.open(FIXTURES / "store_v3")
    assert validate_store(FIXTURES / "store_v3", deep=True) == [] and len(v3) == 15
    assert v3.sessions["masks_dropped"].isna().all() and v3.sessions["roles_lost"].isna().all()  # added in v4
    assert v3.sessions["frames_stamp_fallback"].tolist() == [0, 0]
    assert next(iter(v3.torch("train", fields=("image", "tactile"), batch_size=3)))["image"].shape == (3, 3, 24, 24)
    v4 = vtdata.open(FIXTURES / "store_v4")  # two synth sessions (visible world), ingested before schema 5
    assert validate_store(FIXTURES / "store_v4", deep=True) == [] and len(v4) == 18
    assert v4.sessions["world"].isna().all() and v4.sessions["masks_dropped"].tolist() == [0, 0]  # world added in v5
    assert next(iter(v4.torch("val", fields=("image", "tactile"), batch_size=3)))["tactile"].shape == (3, 20)
    # appending writes current parts next to the old ones; the store takes the current version and validates
    for version in range(1, SCHEMA_VERSION):
        store = tmp_path / f"old{version}"
        shutil.copytree(FIXTURES / f"store_v{version}", store)
        with Writer(store, shard_bytes=10**6) as w:
            w.add_session(_session(_ids(9)[-1], seed=5, success=True, image_height=24, image_width=24), _frames(4, 1, 24))
        doc = json.loads((store / "manifest.json").read_text())
        assert doc["schema_version"] == SCHEMA_VERSION and validate_store(store) == [], version
        s = vtdata.open(store).sessions
        assert s["seed"].notna().sum() == (2 if version == 2 else 1)  # only the v2 fixture holds a seed of its own


def test_a_store_of_a_newer_version_is_refused_by_name(tmp_path):
    import shutil

    import vtdata
    from vtdata.store.manifest import ManifestError

    store = tmp_path / "new"
    shutil.copytree(FIXTURES / "store_v1", store)
    doc = json.loads((store / "manifest.json").read_text())
    doc["schema_version"] = 99
    (store / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(ManifestError, match="schema version 99 is newer"):
        vtdata.open(store)
    assert "newer than this vtdex" in validate_store(store)[0]


def test_unknown_row_keys_are_an_error_not_dropped(tmp_path):
    bad_frames = (Frame(dict(f.row, tactlie=[0] * 20), f.members) for f in _frames(3, 0))
    with Writer(tmp_path / "s") as w:
        with pytest.raises(ValueError, match=r"frame 0: unknown frames field\(s\) \['tactlie'\]"):
            w.add_session(_session(_ids(1)[0]), bad_frames)
        with pytest.raises(ValueError, match=r"unknown sessions field\(s\) \['sucess'\]"):
            w.add_session(_RowWith(_session(_ids(2)[1]), sucess=True), _frames(2, 0))
        w.add_session(_session(_ids(3)[2]), _frames(2, 0))  # the writer goes on after refusing
        with pytest.raises(TypeError, match="takes a vtdata.store.record.SessionRecord, not dict"):
            w.add_session(_session(_ids(4)[3]).row(), _frames(2, 0))
    assert validate_store(tmp_path / "s") == []


def test_samples_without_an_image_store_and_read(tmp_path):
    import vtdata

    def frames():
        for i in range(6):
            tac = np.full(20, i % 2, np.uint8)
            yield Frame({"timestamp_ns": i, "tactile": tac.tolist(), "tactile_raw": [0.0] * 20, "state": [float(i)] * 14},
                        {"tactile.npy": npy_bytes(tac)})

    with Writer(tmp_path / "s") as w:
        w.add_session(_session(_ids(1)[0], image_height=0, image_width=0), frames())
    assert validate_store(tmp_path / "s") == []
    ds = vtdata.open(tmp_path / "s")
    b = next(iter(ds.torch("train", fields=("state", "tactile"), batch_size=6, shuffle_buffer=0)))
    assert b["state"][:, 0].tolist() == [0, 1, 2, 3, 4, 5] and b["tactile"][:, 0].tolist() == [0, 1, 0, 1, 0, 1]
    sid = ds.sessions.session_id.iloc[0]
    with pytest.raises(KeyError, match="stored without an image"):
        ds.image(sid, 0)
    with pytest.raises(ValueError, match="stored without an image"):
        next(iter(ds.torch("train", fields=("image",), batch_size=2)))
    with Writer(tmp_path / "e") as w, pytest.raises(ValueError, match="at least one member"):
        w.add_session(_session(_ids(2)[1]), [Frame({"timestamp_ns": 0, "tactile": [0] * 20, "tactile_raw": [0.0] * 20}, {})])
