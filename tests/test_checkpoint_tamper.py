"""Tampered vtmae checkpoints (issue 17, class 9): each is refused with one line naming the file and what
was expected -- before a model is built from an unchecked config, before a tensor is read whose shape the
config does not give, and never followed outside its run."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from vtmae.checkpoint import (
    CheckpointError,
    load_model,
    load_training_state,
    mark_latest,
    resolve,
    save_checkpoint,
)
from vtmae.model import FusionMAE, MAEConfig

CFG = MAEConfig(image_size=32, patch_size=8, embed_dim=32, depth=1, num_heads=2, decoder_embed_dim=32,
                decoder_depth=1, decoder_num_heads=2)


@pytest.fixture()
def run(tmp_path) -> Path:
    torch.manual_seed(0)
    model = FusionMAE(CFG)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    ckpt = save_checkpoint(tmp_path / "run" / "checkpoints" / "step_00000001", model, CFG, optimizer=opt,
                           extra_state={"step": 1})
    mark_latest(tmp_path / "run", ckpt)
    return tmp_path / "run"


def _ckpt(run: Path) -> Path:
    return resolve(run)


def _edit_json(path: Path, **changes) -> None:
    doc = json.loads(path.read_text())
    doc.update(changes)
    path.write_text(json.dumps(doc))


def test_an_intact_checkpoint_loads(run):
    model, cfg = load_model(run)
    assert cfg == CFG and isinstance(model, FusionMAE)


def test_absurd_sizes_in_the_config_are_refused_before_anything_is_built(run):
    _edit_json(_ckpt(run) / "config.json", depth=100_000)
    t = time.perf_counter()
    with pytest.raises(CheckpointError, match=r"config\.json: depth = 100000, expected a number in \(0, 64\]"):
        load_model(run)
    assert time.perf_counter() - t < 5  # nothing of 100000 blocks was made


def test_a_config_that_does_not_match_the_weights_names_the_tensor(run):
    _edit_json(_ckpt(run) / "config.json", embed_dim=64, decoder_embed_dim=32)
    with pytest.raises(CheckpointError, match=r"model\.safetensors: .* has shape \[.*\], the model in config\.json needs"):
        load_model(run)


def test_missing_and_extra_tensors_are_named(run):
    path = _ckpt(run) / "model.safetensors"
    sd = load_file(str(path))
    sd["surprise"] = torch.zeros(3)
    save_file(sd, str(path))
    with pytest.raises(CheckpointError, match="that the model in config.json lacks, e.g. surprise"):
        load_model(run)
    del sd["surprise"], sd["ipl_token"]
    save_file(sd, str(path))
    with pytest.raises(CheckpointError, match="missing, e.g. ipl_token"):
        load_model(run)


def test_non_finite_weights_are_refused(run):
    path = _ckpt(run) / "model.safetensors"
    sd = load_file(str(path))
    sd["ipl_token"] = torch.full_like(sd["ipl_token"], float("nan"))
    save_file(sd, str(path))
    with pytest.raises(CheckpointError, match="ipl_token holds NaN or infinite values"):
        load_model(run)


def test_garbage_weights_and_json_are_one_line(run):
    ckpt = _ckpt(run)
    (ckpt / "model.safetensors").write_bytes(b"\xff" * 64)
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_model(run)
    (ckpt / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"config\.json: not valid JSON"):
        load_model(run)
    (run / "latest.json").write_text("[1]")
    with pytest.raises(CheckpointError, match="latest.json: expected a JSON object, found list"):
        resolve(run)


def test_latest_json_is_never_followed_outside_the_run(run, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(_ckpt(run), elsewhere)
    (run / "latest.json").write_text(json.dumps({"checkpoint": "../elsewhere"}))
    with pytest.raises(CheckpointError, match="outside the run folder"):
        resolve(run)
    (run / "latest.json").write_text(json.dumps({"checkpoint": str(elsewhere)}))
    with pytest.raises(CheckpointError, match="outside the run folder"):
        resolve(run)


def test_an_absurd_saved_learning_rate_is_not_resumed(run):
    assert load_training_state(run)[0]["step"] == 1
    state = _ckpt(run) / "state.json"
    doc = json.loads(state.read_text())
    doc["optimizer"]["param_groups"][0]["lr"] = 1e9
    state.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match=r"state\.json: saved learning rate 1000000000\.0 is not in \[0, 10\.0\]"):
        load_training_state(run)
    doc["optimizer"]["param_groups"][0]["lr"] = float("nan")
    state.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="saved learning rate"):
        load_training_state(run)


def test_the_cli_says_it_in_one_line(run, capsys):
    from vtmae.cli import main

    _edit_json(_ckpt(run) / "config.json", depth=100_000)
    assert main(["encode", "--checkpoint", str(run), "--data", str(run), "--out", str(run / "e.parquet")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "depth = 100000" in err[0] and not (run / "e.parquet").exists()
