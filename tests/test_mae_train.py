"""vtmae training: it learns, exact resume after SIGKILL, DDP on gloo, NaN stop, encode and reconstruct."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from vtmae import checkpoint as ckpt_io
from vtmae.cli import main

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--image-size", "32", "--patch-size", "8", "--embed-dim", "32", "--depth", "1", "--num-heads", "2",
        "--decoder-dim", "32", "--decoder-depth", "1", "--decoder-heads", "2"]


def _store(base: Path, sessions: int, seconds: float) -> Path:
    """A 64 px synthetic store of bottle-cap sessions in the visible world (where the pixels decide
    contact) with both a train and a val split."""
    import vtdata
    from vtdata.ingest.options import IngestOptions
    from vtdata.ingest.run import ingest
    from vtdata.synth import SynthConfig, synth_session

    for i in range(sessions):
        synth_session(base / "src" / f"s{i}", "mcap", seed=100 + i, task="bottle_cap",
                      cfg=SynthConfig(seconds=seconds, width=160, height=120, world="visible"))
    for split_seed in range(20):
        root = base / f"store{split_seed}"
        ingest([base / "src"], root, IngestOptions(image_size=64, shard_bytes=1 << 19, val_fraction=0.25,
                                                   split_seed=split_seed), progress=False)
        if {s["split"] for s in vtdata.open(root).stores[0].shards()} == {"train", "val"}:
            return root
    raise AssertionError("no split seed gave both a train and a val split")


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    """4 sessions of 2 s (about 6 steps of 32 a training epoch): what the run mechanics need."""
    return _store(tmp_path_factory.mktemp("mae"), 4, 2.0)


@pytest.fixture(scope="module")
def learn_store(tmp_path_factory) -> Path:
    """8 sessions of 3 s: enough that tactile is learned from the pixels in a few epochs."""
    return _store(tmp_path_factory.mktemp("mae-learn"), 8, 3.0)


def rows(run: Path, split: str = "train") -> dict[int, dict]:
    with open(run / "metrics.csv", newline="") as fh:
        return {int(r["step"]): r for r in csv.DictReader(fh) if r["split"] == split}


def env() -> dict:
    e = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    e.pop("WORLD_SIZE", None)
    return e


def train_cmd(store: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "vtmae.cli", "train", "--data", str(store), "--out", str(out), *TINY,
            "--batch-size", "32", "--max-steps", "16", "--save-every", "4", "--warmup-steps", "5", "--lr", "1e-3",
            "--num-workers", "2", "--no-progress", "--seed", "3", *extra]


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "train" in out and "encode" in out and "reconstruct" in out
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = capsys.readouterr().out
    assert "--resume" in text and "--overwrite" in text and "--data STORE [STORE ...]" in text
    for command in ("train", "encode", "reconstruct", "attention", "probe"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "(default: None)" not in text and not re.search(r"\(default:[^)]*\) \(default:", text), command


def test_resume_after_sigkill_matches_uninterrupted(store, tmp_path):
    full, killed = tmp_path / "full", tmp_path / "killed"
    subprocess.run(train_cmd(store, full), check=True, env=env(), cwd=ROOT, capture_output=True)
    proc = subprocess.Popen(train_cmd(store, killed), env=env(), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (killed / ckpt_io.LATEST).exists():
        assert proc.poll() is None and time.time() < deadline, "run ended before its first checkpoint"
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    interrupted_at = max(rows(killed), default=0)
    ckpt_step = json.loads((ckpt_io.resolve(killed) / "state.json").read_text())["step"]
    assert interrupted_at < 16, "the kill came too late to interrupt the run"
    subprocess.run(train_cmd(store, killed, "--resume"), check=True, env=env(), cwd=ROOT, capture_output=True)

    a, b = rows(full), rows(killed)
    assert sorted(a) == sorted(b) == list(range(1, 17))
    for s in a:
        assert math.isclose(float(a[s]["loss"]), float(b[s]["loss"]), rel_tol=1e-6, abs_tol=1e-7), (s, ckpt_step)
        assert float(a[s]["lr"]) == float(b[s]["lr"])
    va, vb = rows(full, "val"), rows(killed, "val")
    assert sorted(va) == sorted(vb) and len(va) >= 2
    for s in va:
        assert math.isclose(float(va[s]["loss"]), float(vb[s]["loss"]), rel_tol=1e-6)
    wa = ckpt_io.load_file_state(full)
    wb = ckpt_io.load_file_state(killed)
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=1e-5, atol=1e-6)
    # the scheduler crossed warm-up and an epoch boundary; the kill landed after a mid-run checkpoint
    assert 0 < ckpt_step < 16
    assert json.loads((full / "summary.json").read_text())["steps_per_epoch"] < 16


def test_ddp_two_ranks_gloo(store, tmp_path):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "vtmae.cli",
           "train", "--data", str(store), "--out", str(out), *TINY, "--batch-size", "8", "--accum-steps", "2",
           "--max-steps", "5", "--num-workers", "0", "--no-progress", "--device", "cpu"]
    res = subprocess.run(cmd, env=env(), cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr[-3000:]
    r0, r1 = (json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1))
    assert r0["steps"] == r1["steps"] == 5 and r0["steps_run"] == r1["steps_run"] == 5
    assert r0["weights_sha256"] == r1["weights_sha256"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["effective_batch"] == 32


def test_nan_loss_stops_and_keeps_last_good_checkpoint(store, tmp_path, monkeypatch, capsys):
    from vtmae.model import FusionMAE

    forward = FusionMAE.forward
    calls = {"n": 0}

    def poisoned(self, *a, **kw):
        out = forward(self, *a, **kw)
        if self.training:
            calls["n"] += 1
            if calls["n"] == 7:
                out.loss = out.loss * float("nan")
        return out

    monkeypatch.setattr(FusionMAE, "forward", poisoned)
    run = tmp_path / "nan"
    code = main(["train", "--data", str(store), "--out", str(run), *TINY, "--batch-size", "16", "--max-steps", "20",
                 "--save-every", "3", "--num-workers", "0", "--no-progress", "--no-val"])
    assert code == 3
    err = capsys.readouterr().err
    assert "non-finite loss" in err and "step 6" in err and "step_00000006" in err
    last = ckpt_io.resolve(run)
    assert last.name == "step_00000006"
    assert json.loads((last / "state.json").read_text())["step"] == 6
    assert all(torch.isfinite(v).all() for v in ckpt_io.load_file_state(run).values())
    assert max(rows(run)) == 6


def test_learns_tactile_from_pixels_and_exports(learn_store, tmp_path):
    """Three epochs of a small model on the 64 px store: val loss drops clearly, masked pads beat the majority."""
    store = learn_store
    from vtmae.train import TrainConfig, train

    run = tmp_path / "learn"
    model = dict(image_size=64, patch_size=8, embed_dim=96, depth=3, num_heads=3, decoder_embed_dim=64,
                 decoder_depth=1, decoder_num_heads=4)
    summary = train(TrainConfig(data=[str(store)], out=str(run), model=model, epochs=3, batch_size=32, lr=1e-3,
                                warmup_steps=10, num_workers=1, progress=False, seed=0))
    first, last = summary["val_first"], summary["val_last"]
    print("val", first, "->", last)
    assert last["loss"] < 0.7 * first["loss"]
    assert last["tactile_acc"] > last["majority_acc"] + 0.1
    # the train-prior baseline: each pad predicted by its majority class over the train split
    import vtdata
    from vtmae.train import train_prior

    f = vtdata.open(store).frames(columns=["tactile", "split"], pandas=True)
    prior = np.stack(f[f.split == "train"].tactile.to_numpy()).mean(0)
    np.testing.assert_allclose(train_prior([str(store)]), prior)
    assert 0 < last["train_prior_majority_acc"] <= last["per_sensor_majority_acc"]  # val's own majority is the oracle
    assert 0 <= last["tactile_auroc"] <= 1 and 0 < last["tactile_auroc_ci"] < 0.5  # reported on every val row

    # encode: one row per frame, equal to the model's own encoding
    out = tmp_path / "h.parquet"
    assert main(["encode", "--checkpoint", str(run), "--data", str(store), "--out", str(out)]) == 0
    import vtdata

    ds = vtdata.open(store)
    table = pq.read_table(out)
    assert table.num_rows == ds.frames(columns=["session_id"]).num_rows
    h = np.asarray(table["h_ipl"].combine_chunks().flatten()).reshape(table.num_rows, 96)
    assert np.isfinite(h).all()
    from vtmae.data import frame_images, frames_table, normalise

    m, _ = ckpt_io.load_model(run)
    df = frames_table(ds, None).iloc[:4]
    with torch.no_grad():
        ref = m.encode(normalise(frame_images(ds, df, 64), "cpu"),
                       torch.tensor(np.stack(df["tactile"].to_numpy()), dtype=torch.float32))
    np.testing.assert_allclose(h[:4], ref.numpy(), rtol=1e-4, atol=1e-5)
    assert table["session_id"][0].as_py() == df["session_id"][0]

    # reconstruct: the MAE figure as PNG
    fig_dir = tmp_path / "fig"
    assert main(["reconstruct", "--checkpoint", str(run), "--data", str(store), "--out", str(fig_dir),
                 "--frames", "3"]) == 0
    png = fig_dir / "reconstruction.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    meta = json.loads((fig_dir / "reconstruction.json").read_text())
    assert len(meta["frames"]) == 3 and 0 <= meta["masked_tactile_acc"] <= 1


def _formula_lr(step: int, lr: float, warmup: int, total: int, min_lr: float) -> float:
    """The schedule as vtmae wrote it by hand before timm: linear warm-up (step s: lr (s + 1) / warmup),
    then cosine from the peak at step ``warmup`` to ``min_lr`` at ``total``."""
    total = max(total, 1)
    if step < warmup:
        return lr * (step + 1) / warmup
    progress = min((step - warmup) / max(total - warmup, 1), 1.0)
    return min_lr + (lr - min_lr) * 0.5 * (1.0 + math.cos(math.pi * progress))


@pytest.mark.parametrize("lr,warmup,total,min_lr", [(1e-3, 5, 36, 0.0), (1.5e-4 * 96 / 256, 10, 100, 1e-6),
                                                    (3e-4, 0, 10, 0.0), (1e-3, 1, 2, 0.0), (1e-3, 7, 7, 0.0),
                                                    (1e-3, 9, 5, 0.0), (2e-4, 40, 4000, 1e-5), (1e-3, 0, 1, 0.0)])
def test_lr_per_step_is_warmup_then_cosine(lr, warmup, total, min_lr):
    """timm's CosineLRScheduler, stepped per optimizer step, gives the formula's lr at every step (to float
    rounding: the two evaluate the same expression in a different order)."""
    from vtmae.engine_pretrain import schedule_index
    from vtmae.train import make_schedule

    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(2))], lr=lr)
    sched = make_schedule(opt, warmup, total, min_lr)
    got = []
    for step in range(total + 3):  # past the end: min_lr
        sched.step_update(schedule_index(step, warmup))
        got.append(opt.param_groups[0]["lr"])
    want = [_formula_lr(s, lr, warmup, total, min_lr) for s in range(total + 3)]
    for s, (a, b) in enumerate(zip(got, want)):
        assert abs(a - b) <= 4 * math.ulp(lr) and math.isclose(a, b, rel_tol=1e-11, abs_tol=1e-300), (s, a, b)
    if 0 < warmup < total:
        assert got[warmup - 1] == got[warmup] == lr  # the peak: last warm-up step and first cosine step
    assert got[0] == (lr / warmup if warmup else lr)


def test_checkpoint_of_the_old_scheduler_loads_but_does_not_resume(store, tmp_path, capsys):
    """A checkpoint written with the hand-written scheduler's state: encode still reads it; --resume
    refuses in one line instead of continuing on a different schedule."""
    from vtmae.model import FusionMAE, make_config

    model = FusionMAE(make_config("tiny", image_size=32, patch_size=8, embed_dim=32, depth=1, num_heads=2,
                                  decoder_embed_dim=32, decoder_depth=1, decoder_num_heads=2))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    run = tmp_path / "old"
    path = ckpt_io.save_checkpoint(run / "checkpoints" / "step_00000004", model, model.cfg, opt, {
        "step": 4, "epoch": 0, "steps_per_epoch": 9, "total_steps": 36, "world_size": 1,
        "scheduler": {"lr": 1e-3, "warmup": 5, "total": 36, "min_lr": 0.0, "step": 4}})
    ckpt_io.mark_latest(run, path)
    out = tmp_path / "h.parquet"
    assert main(["encode", "--checkpoint", str(run), "--data", str(store), "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["train", "--data", str(store), "--out", str(run), *TINY, "--num-workers", "0", "--no-progress",
                 "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot be resumed exactly" in err and str(path) in err
