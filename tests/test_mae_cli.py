"""The vtmae commands' first hour: a run folder that holds a run is refused unless --resume or --overwrite,
and the usual mistakes (recordings instead of a store, no train split, a checkpoint that is not there, a
tactile-only model for attention) end in one line on stderr, exit status 2, and nothing written."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

from vtmae.cli import main

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--image-size", "32", "--patch-size", "8", "--embed-dim", "32", "--depth", "1", "--num-heads", "2",
        "--decoder-dim", "32", "--decoder-depth", "1", "--decoder-heads", "2"]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict[str, Path]:
    """Two 1 s recordings (``src``), a store of them with only a train split and one with only a val split."""
    from vtdata.ingest.options import IngestOptions
    from vtdata.ingest.run import ingest
    from vtdata.synth import SynthConfig, synth_session

    base = tmp_path_factory.mktemp("mae_cli")
    for i in range(2):
        synth_session(base / "src" / f"s{i}", "mcap", seed=200 + i, task="bottle_cap",
                      cfg=SynthConfig(seconds=1, width=64, height=48))
    out = {"src": base / "src"}
    for name, val_fraction in (("train", 0.0), ("val", 1.0)):
        out[name] = base / f"store_{name}"
        ingest([out["src"]], out[name], IngestOptions(image_size=32, val_fraction=val_fraction), progress=False)
    return out


def train(store: Path, out: Path, *extra: str) -> int:
    return main(["train", "--data", str(store), "--out", str(out), *TINY, "--batch-size", "8", "--max-steps", "2",
                 "--warmup-steps", "1", "--num-workers", "0", "--no-val", "--no-progress", "--seed", "1", *extra])


def steps(run: Path) -> list[int]:
    with open(run / "metrics.csv", newline="") as fh:
        return [int(r["step"]) for r in csv.DictReader(fh) if r["split"] == "train"]


def one_line(err: str, command: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"vtmae {command}: "), err
    assert "Traceback" not in err
    return lines[0]


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_train_refuses_a_run_folder_and_resume_continues_it(data, tmp_path, capsys):
    run = tmp_path / "run"
    assert train(data["train"], run) == 0
    out = capsys.readouterr().out
    assert "epoch 1/1 step 2/2: train loss" in out  # not a terminal: a line per epoch
    before = snapshot(run)

    assert train(data["train"], run, "--max-steps", "4") == 2
    line = one_line(capsys.readouterr().err, "train")
    assert str(run) in line and "--resume" in line and "--overwrite" in line
    assert snapshot(run) == before  # nothing restarted at step 0, nothing overwritten

    assert train(data["train"], run, "--max-steps", "4", "--resume") == 0
    assert steps(run) == [1, 2, 3, 4]
    assert (run / "checkpoints" / "step_00000004").is_dir()


def test_overwrite_replaces_only_a_vtmae_run(data, tmp_path, capsys):
    other = tmp_path / "other"  # checkpoints/ of something else: no train_config.json
    (other / "checkpoints").mkdir(parents=True)
    (other / "checkpoints" / "mine.txt").write_text("keep")
    (other / "notes.txt").write_text("keep")
    before = snapshot(other)
    assert train(data["train"], other, "--overwrite") == 2
    assert "--overwrite only replaces a vtmae run" in one_line(capsys.readouterr().err, "train")
    assert snapshot(other) == before

    run = tmp_path / "run"
    assert train(data["train"], run) == 0
    (run / "notes.txt").write_text("keep")
    assert train(data["train"], run, "--resume", "--overwrite") == 2
    one_line(capsys.readouterr().err, "train")
    assert train(data["train"], run, "--overwrite", "--max-steps", "1") == 0
    assert steps(run) == [1]  # a new run: the old rows are gone, not appended to
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step_00000001"]
    assert (run / "notes.txt").read_text() == "keep"  # not part of the run: kept


@pytest.mark.parametrize("which", ["recordings", "no train split"])
def test_train_on_bad_data_is_one_line_and_writes_nothing(which, data, tmp_path, capsys):
    store = data["src"] if which == "recordings" else data["val"]
    run = tmp_path / "run"
    assert train(store, run) == 2
    line = one_line(capsys.readouterr().err, "train")
    assert str(store) in line
    if which == "recordings":
        assert "manifest.json" in line and "vtdata ingest" in line
    else:
        assert "no train split" in line
    assert not run.exists()


def test_recordings_folder_in_a_real_process(data, tmp_path):
    """The real command line: one line on stderr, exit status 2, no traceback, no run folder."""
    run = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "vtmae.cli", "train", "--data", str(data["src"]), "--out", str(run)],
                         cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1"))
    assert res.returncode == 2, res.stderr[-2000:]
    assert "manifest.json" in one_line(res.stderr, "train")
    assert not run.exists()


@pytest.mark.parametrize("command", ["encode", "reconstruct", "attention", "probe"])
def test_missing_checkpoint_is_one_line_and_writes_nothing(command, data, tmp_path, capsys):
    missing, out = tmp_path / "nonexistent", tmp_path / ("h.parquet" if command == "encode" else "out")
    assert main([command, "--checkpoint", str(missing), "--data", str(data["val"]), "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err, command)
    assert f"{missing} does not exist" in line
    assert not out.exists()


def test_attention_on_a_tactile_only_model(data, tmp_path, capsys):
    run = tmp_path / "t_only"
    assert train(data["train"], run, "--modalities", "T") == 0
    capsys.readouterr()
    out = tmp_path / "attention"
    assert main(["attention", "--checkpoint", str(run), "--data", str(data["val"]), "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err, "attention")
    assert "tactile-only" in line and "no image" in line
    assert not out.exists()


def test_resume_bounds_a_tampered_config_before_building_the_model(data, tmp_path, capsys):
    import json

    run = tmp_path / "run"
    assert train(data["train"], run) == 0
    capsys.readouterr()
    cfg = run / "checkpoints" / "step_00000002" / "config.json"
    cfg.write_text(json.dumps({**json.loads(cfg.read_text()), "depth": 100_000}))
    assert train(data["train"], run, "--max-steps", "4", "--resume") == 2
    line = one_line(capsys.readouterr().err, "train")
    assert "depth = 100000" in line and "config.json" in line


def test_resume_of_a_run_killed_before_its_first_checkpoint_starts_it_again(data, tmp_path, capsys):
    run = tmp_path / "early"
    assert train(data["train"], run) == 0
    for p in (run / "checkpoints").iterdir():  # as a kill before the first checkpoint leaves it
        import shutil

        shutil.rmtree(p)
    (run / "latest.json").unlink()
    with open(run / "metrics.csv", "a", encoding="utf-8") as fh:
        fh.write("train,7,1,0.5,,,,,,,,,\n")  # a row of the killed run: not to be kept
    (run / "notes.txt").write_text("keep")
    assert train(data["train"], run) == 2  # still a run: a plain rerun is refused
    assert "--resume" in one_line(capsys.readouterr().err, "train")
    assert train(data["train"], run, "--resume") == 0
    assert "starting it again from step 0" in capsys.readouterr().err
    assert steps(run) == [1, 2] and (run / "checkpoints" / "step_00000002").is_dir()
    assert (run / "notes.txt").read_text() == "keep"
