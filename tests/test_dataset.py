"""vtdata.open: tables, streams, random-access images, stats, and the PyTorch loader (DDP-safe)."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import webdataset as wds

import vtdata
from tests.records import session_record
from vtdata.dataset import StoreError
from vtdata.ingest.options import IngestOptions
from vtdata.ingest.run import ingest
from vtdata.loader import assign_shards
from vtdata.synth import SynthConfig, synth_session


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    cfg = SynthConfig(seconds=2, width=128, height=96, world="visible")  # these shards' sizes are the tests' premise
    for k in range(5):
        synth_session(root / "src" / f"s{k}", "mcap", seed=60 + k, task=["faucet", "lever"][k % 2], cfg=cfg)
    synth_session(root / "src2" / "t0", "ros1", seed=70, task="bottle_cap", cfg=cfg)
    opts = IngestOptions(image_size=48, shard_bytes=60_000, val_fraction=0.3, split_seed=1)
    ingest([root / "src"], root / "a", opts, progress=False)
    ingest([root / "src2"], root / "b", opts, progress=False)
    return root / "a", root / "b"


def test_open_refuses_what_is_not_a_store(tmp_path):
    with pytest.raises(StoreError, match="not a vtdex store"):
        vtdata.open(tmp_path)


def test_sessions_and_frames_over_several_stores(stores):
    ds = vtdata.open(list(stores))
    assert len(ds.sessions) == 6 and set(ds.sessions.store) == {str(s) for s in stores}
    frames = ds.frames()
    assert frames.num_rows == len(ds) == ds.sessions.n_frames.sum()
    lever = ds.frames(columns=["session_id", "task_id"], filter={"task": "lever"}, pandas=True)
    assert set(lever.task_id) == {2} and len(lever) == ds.sessions[ds.sessions.task == "lever"].n_frames.sum()
    val = ds.frames(columns=["split"], filter={"split": "val"}, pandas=True)
    assert len(val) == ds.sessions[ds.sessions.split == "val"].n_frames.sum() > 0
    one = ds.sessions.iloc[2]
    by_source = ds.frames(columns=["session_id"], filter={"source": one.source_path}, pandas=True)
    assert set(by_source.session_id) == {one.session_id}
    with pytest.raises(KeyError, match="unknown frame filter"):
        ds.frames(filter={"colour": "red"})


def test_stream_is_full_rate_and_sorted(stores):
    ds = vtdata.open(stores[0])
    sid = ds.sessions.session_id.iloc[0]
    t, v = ds.stream(sid, "tactile")
    assert v.shape == (ds.sessions.loc[sid].n_tactile, 20) and np.all(np.diff(t) > 0)
    assert 180 < 1e9 / np.median(np.diff(t)) < 220  # 200 Hz
    tj, vj = ds.stream(sid, "joints")
    assert vj.shape[1] == 24
    with pytest.raises(KeyError, match="unknown session"):
        ds.stream("0" * 16, "tactile")


def test_an_unknown_stream_is_refused_with_the_sessions_streams(stores):
    ds = vtdata.open(stores[0])
    sid = ds.sessions.session_id.iloc[0]
    with pytest.raises(KeyError, match=r"has no stream 'tactle'; its streams: 'joints', 'tactile'"):
        ds.stream(sid, "tactle")


def test_a_small_store_gets_a_val_session_and_keeps_its_splits_on_append(stores, tmp_path):
    """4 sessions at --val-fraction 0.25, with a split seed whose hash puts all four in train: the last one
    goes to val; a fifth session appended later leaves the four as they are."""
    from vtdata.store.split import split_for

    known = vtdata.open(stores[0]).sessions.sort_values("source_path")
    sources, ids = list(known.source_path), list(known.session_id)
    seed = next(s for s in range(1000) if all(split_for(i, s, 0.25) == "train" for i in ids[:4]))
    opts = IngestOptions(image_size=48, shard_bytes=60_000, val_fraction=0.25, split_seed=seed)
    ingest(sources[:4], tmp_path / "small", opts, progress=False)
    first = vtdata.open(tmp_path / "small").sessions.split.to_dict()
    assert sorted(first.values()) == ["train", "train", "train", "val"] and first[ids[3]] == "val"
    assert vtdata.open(tmp_path / "small").frames(filter={"split": "val"}).num_rows > 0
    ingest(sources[4:], tmp_path / "small", opts, progress=False)
    after = vtdata.open(tmp_path / "small").sessions.split.to_dict()
    assert {k: after[k] for k in first} == first and after[ids[4]] == split_for(ids[4], seed, 0.25)


def test_the_val_promotion_needs_another_session_and_a_val_fraction():
    from vtdata.store.split import split_for

    sid = next(f"{k:016x}" for k in range(1000) if split_for(f"{k:016x}", 0, 0.25) == "train")
    assert split_for(sid, 0, 0.25, [], last=True) == "train"  # a store of one session
    assert split_for(sid, 0, 0.25, ["train"], last=False) == "train"  # more recordings follow in this run
    assert split_for(sid, 0, 0.25, ["train", "val"], last=True) == "train"  # the store has a val session
    assert split_for(sid, 0, 0.0, ["train"], last=True) == "train"  # no val split asked for
    assert split_for(sid, 0, 0.25, ["train"], last=True) == "val"


def test_image_random_access_matches_the_shard_sample(stores):
    ds = vtdata.open(stores[0])
    sid = ds.sessions.session_id.iloc[1]
    frames = ds.frames(columns=["key", "shard", "frame_index"], filter={"session": sid}, pandas=True)
    row = frames.iloc[len(frames) // 2]
    sample = next(s for s in wds.WebDataset(str(stores[0] / row.shard), shardshuffle=False) if s["__key__"] == row.key)
    assert ds.image_bytes(sid, int(row.frame_index)) == sample["jpg"]
    img = ds.image(sid, int(row.frame_index))
    assert img.shape == (48, 48, 3) and img.dtype == np.uint8
    with pytest.raises(IndexError):
        ds.image(sid, len(frames))


def test_stats_agree_with_the_frames(stores):
    ds = vtdata.open(stores[0])
    st = ds.stats()
    tac = np.stack(ds.frames(columns=["tactile"], pandas=True).tactile.to_numpy())
    np.testing.assert_allclose(st["activation_frequency"].to_numpy(), tac.mean(axis=0))
    assert st["frames"] == len(tac) and st["sessions"] == 5
    seg = st["contact_segments_s"]["ff_distal"]
    assert len(seg) > 0 and np.all(seg > 0)
    # the segments of a sensor add up to its active frames times the frame interval
    assert seg.sum() == pytest.approx(tac[:, 9].sum() / 30, rel=0.1)


def _keys(loader) -> list[str]:
    return [k for b in loader for k in b["key"]]


def test_torch_batches_fields_and_formats(stores):
    ds = vtdata.open(stores[0])
    loader = ds.torch("train", fields=("image", "tactile", "proprio", "mask", "key", "task_id"), batch_size=4, seed=3)
    batch = next(iter(loader))
    assert batch["image"].shape == (4, 3, 48, 48) and batch["image"].dtype == torch.uint8
    assert batch["tactile"].shape == (4, 20) and set(batch["tactile"].unique().tolist()) <= {0.0, 1.0}
    assert batch["proprio"].shape == (4, 24) and batch["mask"].shape == (4, 48, 48)
    assert batch["task_id"].tolist()[0] in (1, 2) and len(batch["key"]) == 4
    raw = next(iter(ds.torch("train", fields=("image", "tactile"), batch_size=4, tactile="raw",
                             image_size=32)))
    assert raw["image"].dtype == torch.uint8 and raw["image"].shape == (4, 3, 32, 32)
    assert raw["tactile"].max() < 3.0 and not set(raw["tactile"].unique().tolist()) <= {0.0, 1.0}


def test_torch_is_deterministic_per_seed_and_epoch(stores):
    ds = vtdata.open(stores[0])

    def make(seed):
        return ds.torch("train", fields=("key",), batch_size=4, seed=seed, num_workers=2, shuffle_buffer=50)

    a, b = make(5), make(5)
    assert _keys(a) == _keys(b)
    first = _keys(a)
    a.set_epoch(1)
    assert _keys(a) != first and sorted(set(_keys(a))) != []
    assert _keys(make(6)) != first


def test_every_rank_gets_the_same_number_of_batches_on_uneven_shards(stores):
    ds = vtdata.open(stores[0])
    shards = [s for st in ds.stores for s in st.shards("train")]
    assert len({s["samples"] for s in shards}) > 1  # uneven on purpose
    counts = []
    for rank in range(3):
        loader = ds.torch("train", fields=("key",), batch_size=4, seed=0)
        loader.dataset.rank, loader.dataset.world = rank, 3
        per_rank = (sum(s["samples"] for s in shards) // (3 * 4))
        loader.dataset.batches_per_worker = per_rank
        counts.append(sum(1 for _ in loader))
    assert counts == [per_rank] * 3


def test_shard_assignment_covers_all_shards_once_per_epoch():
    for n_shards, slots in [(7, 3), (2, 4), (12, 4)]:
        dealt = [assign_shards(n_shards, seed=1, epoch=0, slot=s, n_slots=slots) for s in range(slots)]
        assert all(dealt)
        if n_shards >= slots:
            assert sorted(i for d in dealt for i in d) == list(range(n_shards))
    assert assign_shards(9, 1, 0, 0, 2) != assign_shards(9, 1, 1, 0, 2)


def _ddp_worker(rank: int, world: int, init: str, store: str, out: str) -> None:
    torch.distributed.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    ds = vtdata.open(store)
    loader = ds.torch("train", fields=("key",), batch_size=3, seed=0, num_workers=1)
    n = sum(1 for _ in loader)
    torch.distributed.barrier()  # a rank with fewer batches would hang here or in an all-reduce
    t = torch.tensor([n])
    torch.distributed.all_reduce(t)
    with open(f"{out}.{rank}", "w") as fh:
        json.dump({"batches": n, "sum": int(t.item()), "len": len(loader)}, fh)
    torch.distributed.destroy_process_group()


def test_real_ddp_ranks_get_equal_batches(stores, tmp_path):
    out = str(tmp_path / "r")
    torch.multiprocessing.spawn(_ddp_worker, args=(2, f"file://{tmp_path}/init", str(stores[0]), out), nprocs=2, join=True)
    a, b = (json.loads(Path(f"{out}.{r}").read_text()) for r in range(2))
    assert a["batches"] == b["batches"] == a["len"] > 0 and a["sum"] == 2 * a["batches"]


def test_writer_is_public_and_extra_fields_round_trip(tmp_path):
    import cv2

    from vtdata.store.shard import npy_bytes

    jpg = cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes()
    session = session_record("abcdef0123456789", kind="dagger", source_path="rollout", round=2, end_ns=3,
                             duration_s=0.1, image_height=16, image_width=16)
    frames = [vtdata.Frame({"timestamp_ns": i, "tactile": [0] * 20, "tactile_raw": [0.0] * 20, "action": [0.1 * i] * 20,
                            "expert_action": [0.2] * 20, "reward": 1.0, "round": 2, "episode_step": i},
                           {"jpg": jpg, "tactile.npy": npy_bytes(np.zeros(20, np.uint8)), "goal.npy": npy_bytes(np.full(3, i, np.float32))})
              for i in range(4)]
    with vtdata.Writer(tmp_path / "dagger", shard_bytes=10**6) as w:
        w.add_session(session, frames)
    ds = vtdata.open(tmp_path / "dagger")
    f = ds.frames(filter={"round": 2}, pandas=True)
    assert len(f) == 4 and f.action.iloc[3][0] == pytest.approx(0.3) and f.reward.tolist() == [1.0] * 4
    # a frames column comes from the table, a member the table lacks from the shard; rows stay paired
    batch = next(iter(ds.torch("train", fields=("action", "goal", "frame_index", "reward"), batch_size=4, shuffle_buffer=0)))
    assert batch["action"][:, 0].tolist() == pytest.approx([0.0, 0.1, 0.2, 0.3]) and batch["goal"].shape == (4, 3)
    assert batch["goal"][:, 0].tolist() == batch["frame_index"].tolist() == [0, 1, 2, 3]
    assert batch["reward"].dtype == torch.float32
    with pytest.raises(KeyError, match="no member 'nothing.npy'"):
        next(iter(ds.torch("train", fields=("nothing",), batch_size=4)))


def test_parquet_tables_open_in_duckdb_and_datasets(stores):
    duckdb = pytest.importorskip("duckdb")
    ds = vtdata.open(stores[0])
    n = duckdb.sql(f"select count(*) from read_parquet('{stores[0]}/tables/frames/*.parquet')").fetchall()[0][0]
    assert n == len(ds)
    per = duckdb.sql(f"select session_id, count(*) c from read_parquet('{stores[0]}/tables/frames/*.parquet') group by 1").df()
    assert dict(zip(per.session_id, per.c)) == ds.sessions.n_frames.to_dict()
    try:
        import datasets  # noqa: F401
    except ImportError:
        return  # optional: Hugging Face datasets is not installed here
    hf = datasets.load_dataset("parquet", data_files=str(stores[0] / "tables/frames/*.parquet"), split="train")
    assert hf.num_rows == len(ds)


def test_npy_members_are_plain_arrays(stores):
    sample = next(iter(wds.WebDataset(str(next((stores[0] / "shards").glob("*.tar"))), shardshuffle=False)))
    arr = np.load(io.BytesIO(sample["tactile.npy"]), allow_pickle=False)
    assert arr.dtype == np.uint8 and arr.shape == (20,)


def test_kept_batches_are_never_overwritten_and_match_random_access(stores):
    """Workers reuse shared batch buffers; a batch still referenced must keep its pixels."""
    ds = vtdata.open(stores[0])

    def batches():
        return ds.torch("train", fields=("image", "key"), batch_size=4, seed=2, num_workers=2, shuffle_buffer=50)

    kept = list(batches())  # every batch held: the ring runs out and must hand out fresh buffers
    copies = [{"image": b["image"].clone(), "key": b["key"]} for b in batches()]  # each dropped at once
    assert len(kept) == len(copies) > 2 * 7
    for a, b in zip(kept, copies):
        assert a["key"] == b["key"] and torch.equal(a["image"], b["image"])
    view = kept[-1]["image"][1]
    del kept
    sid, _, idx = copies[-1]["key"][1].rpartition("_")
    assert torch.equal(view, torch.from_numpy(ds.image(sid, int(idx))).permute(2, 0, 1))
    assert copies[0]["image"].shape == (4, 3, 48, 48)


_KILLED_MAIN = """
import multiprocessing, os, signal, sys, vtdata
if __name__ == "__main__":
    loader = vtdata.open(sys.argv[1]).torch("train", fields=("key",), batch_size=2, num_workers=2)
    it = iter(loader)
    next(it)
    print(" ".join(str(p.pid) for p in multiprocessing.active_children()), flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
"""


def test_workers_end_when_the_main_process_is_killed(stores, tmp_path):
    """Under forkserver, torch's watchdog watches the fork server, which outlives a killed main."""
    import subprocess
    import sys
    import time

    script = tmp_path / "killed.py"
    script.write_text(_KILLED_MAIN)
    res = subprocess.run([sys.executable, str(script), str(stores[0])], capture_output=True, text=True, timeout=120)
    pids = [int(p) for p in res.stdout.split()]
    assert len(pids) == 2, res.stderr

    def alive(pid):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return Path(f"/proc/{pid}").exists() and "Z" not in Path(f"/proc/{pid}/stat").read_text().split(")")[-1][:3]

    deadline = time.monotonic() + 15
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(alive(p) for p in pids)


def test_batch_ring_shrinks_to_the_shared_memory_there_is(tmp_path, monkeypatch):
    from vtdata import ring as L

    class Usage:
        free = 0

    monkeypatch.setattr(L.shutil, "disk_usage", lambda path: Usage)
    Usage.free = 10 * 2 * 2 * 1000  # room for 10 slots of 1000 bytes for each of 2 workers, at half the free space
    assert L.ring_slots(2, 1000) == min(L.RING_SLOTS, 10)
    Usage.free = 3 * 2 * 2 * 1000
    assert L.ring_slots(2, 1000) == 3
    Usage.free = 1 * 2 * 2 * 1000
    assert L.ring_slots(2, 1000) == 0  # no ring: batches travel the usual way


def test_without_a_ring_batches_are_the_same(stores, monkeypatch):
    from vtdata import loader as L

    ds = vtdata.open(stores[0])

    def first():
        b = next(iter(ds.torch("train", fields=("image", "key"), batch_size=4, seed=1, num_workers=1)))
        return b["key"], b["image"].clone()

    with_ring = first()
    monkeypatch.setattr(L, "ring_slots", lambda workers, slot: 0)
    without = first()
    assert with_ring[0] == without[0] and torch.equal(with_ring[1], without[1])


def test_frames_of_another_size_are_refused_by_name_not_mixed(tmp_path):
    """Two sessions stored at different sizes cannot share a batch unless image_size brings them to one."""
    import cv2

    from vtdata.store.shard import npy_bytes

    def session(sid, size):
        jpg = cv2.imencode(".jpg", np.full((size, size, 3), 100, np.uint8))[1].tobytes()
        doc = session_record(sid, duration_s=0.1, image_height=size, image_width=size)
        frames = [vtdata.Frame({"timestamp_ns": i, "tactile": [0] * 20, "tactile_raw": [0.0] * 20},
                               {"jpg": jpg, "tactile.npy": npy_bytes(np.zeros(20, np.uint8))}) for i in range(4)]
        return doc, frames

    with vtdata.Writer(tmp_path / "mixed", shard_bytes=1) as w:  # a shard per session
        for sid, size in (("aaaaaaaaaaaaaaaa", 32), ("bbbbbbbbbbbbbbbb", 16)):
            w.add_session(*session(sid, size))
    ds = vtdata.open(tmp_path / "mixed")
    with pytest.raises(ValueError, match="pass image_size"):
        for _ in ds.torch("train", fields=("image",), batch_size=8, shuffle_buffer=0):
            pass
    batch = next(iter(ds.torch("train", fields=("image",), batch_size=8, image_size=24)))
    assert batch["image"].shape == (8, 3, 24, 24)


def test_workers_persist_across_epochs_and_follow_set_epoch(stores):
    import multiprocessing

    ds = vtdata.open(stores[0])
    loader = ds.torch("train", fields=("key",), batch_size=4, seed=5, num_workers=1, shuffle_buffer=50)
    fresh = ds.torch("train", fields=("key",), batch_size=4, seed=5, num_workers=1, shuffle_buffer=50)
    first = _keys(loader)
    pids = {p.pid for p in multiprocessing.active_children()}
    loader.set_epoch(3)
    fresh.set_epoch(3)
    third = _keys(loader)
    assert {p.pid for p in multiprocessing.active_children()} >= pids  # the same worker served epoch 3
    assert third != first and third == _keys(fresh)  # and read the epoch a new loader would


def test_a_truncated_shard_is_named_not_read_past(stores, tmp_path):
    import shutil

    root = tmp_path / "cut"
    shutil.copytree(stores[0], root)
    shard = next((root / "shards").glob("train-*.tar"))
    with open(shard, "r+b") as fh:
        fh.truncate(shard.stat().st_size // 2)
    with pytest.raises(ValueError, match=r"past the shard's .* bytes"):
        for _ in vtdata.open(root).torch("train", fields=("image",), batch_size=2, shuffle_buffer=0):
            pass


def test_balance_gives_every_task_equal_counts_in_every_batch(stores):
    ds = vtdata.open(list(stores))
    counts = ds.frames(columns=["task_id"], filter={"split": "train"}, pandas=True).task_id.value_counts()
    assert len(counts) == 3 and counts.max() > counts.min()  # uneven on purpose: faucet, lever, bottle cap
    for workers in (0, 2):
        loader = ds.torch("train", fields=("task_id", "key"), batch_size=8, seed=3, balance="task_id",
                          num_workers=workers, epoch_length=8 * 12)
        batches = list(loader)
        assert len(batches) == 12
        for b in batches:
            n = np.bincount(b["task_id"].numpy(), minlength=3)[sorted(counts.index)]
            assert n.sum() == 8 and n.max() - n.min() <= 1, n
    unbalanced = [np.bincount(b["task_id"].numpy(), minlength=3)
                  for b in ds.torch("train", fields=("task_id",), batch_size=8, seed=3, epoch_length=8 * 12)]
    assert any(n.max() - n.min() > 1 for n in unbalanced)  # without it, batches follow the data
    with pytest.raises(ValueError, match="smaller than the 3 values"):
        next(iter(ds.torch("train", fields=("task_id",), batch_size=2, balance="task_id")))
