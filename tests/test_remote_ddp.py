"""Training across processes from a store on object storage: torchrun (gloo, 2 ranks) reading s3://,
and the loader's rank and worker split from S3 equal to that from a local folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch

import vtdata
from tests.test_mae_train import ROOT, TINY
from tests.test_remote import INGEST, cli


def _keys_worker(rank: int, world: int, init: str, stores: list[str], out: str) -> None:
    torch.distributed.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    got = {}
    for which, store in zip(("remote", "local"), stores):
        loader = vtdata.open(store).torch("train", fields=("key",), batch_size=3, seed=4, num_workers=2, mp_context="fork")
        loader.set_epoch(1)
        got[which] = [k for b in loader for k in b["key"]]
    Path(f"{out}.{rank}").write_text(json.dumps(got))
    torch.distributed.destroy_process_group()


def test_torchrun_trains_from_s3(tmp_path, s3):
    rec = tmp_path / "rec"
    cli("synth", "--sessions", 4, "--seconds", 1.0, "--size", "80x60", "--seed", 21, "--out", rec)
    url = s3.bucket("ddp-store") + "/store"
    local = tmp_path / "local"
    cli("ingest", rec, "--out", url, *INGEST, "--val-fraction", "0")
    cli("ingest", rec, "--out", local, *INGEST, "--val-fraction", "0")
    assert sum(s["split"] == "train" for s in vtdata.open(url).stores[0].manifest["shards"]) >= 4

    # ranks x workers read the shards a local folder gives them, in the same order
    out = str(tmp_path / "keys")
    torch.multiprocessing.spawn(_keys_worker, args=(2, f"file://{tmp_path}/init", [url, str(local)], out), nprocs=2)
    ranks = [json.loads(Path(f"{out}.{r}").read_text()) for r in range(2)]
    for r in ranks:
        assert r["remote"] == r["local"] and r["remote"]
    assert not set(ranks[0]["remote"]) & set(ranks[1]["remote"])  # split by rank

    run = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    env.pop("WORLD_SIZE", None)

    def torchrun(*extra):
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "vtmae.cli",
               "train", "--data", url, "--out", str(run), *TINY, "--batch-size", "4", "--num-workers", "0",
               "--no-progress", "--device", "cpu", "--no-val", *extra]
        res = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-3000:]
        return [json.loads((run / f"rank{r}.json").read_text()) for r in (0, 1)]

    r0, r1 = torchrun("--max-steps", "3")
    assert r0["steps"] == r1["steps"] == 3 and r0["weights_sha256"] == r1["weights_sha256"]
    # (resuming a run whose processes were lost: tests/test_mae_train.py, the same code for any --data)
