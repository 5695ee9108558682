"""vtmae probe: recovers a planted linear signal, scores chance on noise; --drop tactile is the model without
tactile tokens; the paired interval of the attention lift on a constructed case."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vtmae.analysis import paired_interval
from vtmae.model import FusionMAE, make_config
from vtmae.probe import probe_binary, probe_multiclass


def _data(seed: int, n: int = 600, d: int = 16):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, d)).astype(np.float32)
    w = np.zeros(d)
    w[:3] = [2.0, -1.5, 1.0]
    y = (x @ w + 0.3 * rng.standard_normal(n) > 0.5).astype(int)
    return x, y


def test_probe_recovers_a_planted_linear_signal_and_scores_chance_on_noise():
    x, y = _data(0)
    xv, yv = _data(1)
    planted = probe_binary(x, y, xv, yv)
    assert planted["auroc"] > 0.95 and planted["f1"] > 0.85
    noise = probe_binary(x, np.random.default_rng(2).permutation(y), xv, yv)  # labels unrelated to x
    assert 0.4 < noise["auroc"] < 0.6
    assert probe_binary(x, np.zeros_like(y), xv, yv)["auroc"] is None  # one class: no AUROC, not a crash
    k, kv = x[:, :3].argmax(axis=1), xv[:, :3].argmax(axis=1)  # three classes: the argmax of linear scores
    task = probe_multiclass(x, k, xv, kv)
    assert task["accuracy"] > 0.85 and task["accuracy"] > task["majority_accuracy"] + 0.3


def test_drop_tactile_is_the_model_without_tactile_tokens():
    torch.manual_seed(0)
    cfg = make_config("tiny", image_size=32, patch_size=16, embed_dim=32, depth=2, num_heads=2, decoder_embed_dim=16,
                      decoder_depth=1, decoder_num_heads=2)
    model = FusionMAE(cfg).eval()
    images, tactile = torch.randn(3, 3, 32, 32), (torch.rand(3, 20) > 0.5).float()
    with torch.no_grad():
        dropped = model.encode(images, tactile, drop=("tactile",))
        x = torch.cat([model.ipl_token.expand(3, -1, -1), model.image_tokens(images)], dim=1)  # by hand
        for blk in model.blocks:
            x = blk(x)
        by_hand = model.norm(x)[:, 0]
        full = model.encode(images, tactile)
    torch.testing.assert_close(dropped, by_hand)
    assert not torch.allclose(dropped, full)  # the tactile tokens did change h_IPL
    with pytest.raises(ValueError, match="no tokens left"):
        model.encode(images, tactile, drop=("tactile", "image"))


def test_paired_interval_on_a_constructed_case():
    r = paired_interval([1.0, 2.0, 3.0, 4.0, 5.0])
    # mean 3, s = 1.5811, se = 0.7071, t(0.975, 4) = 2.7764
    assert r["n"] == 5 and r["mean"] == pytest.approx(3.0)
    assert r["low"] == pytest.approx(3 - 2.7764 * 0.70711, abs=1e-3) and r["high"] == pytest.approx(3 + 1.9632, abs=1e-3)
    assert paired_interval([np.nan, 2.0])["low"] is None  # one finite difference: no interval
    wide = paired_interval([-1.0, 1.0, -1.0, 1.0])
    assert wide["low"] < 0 < wide["high"]  # a difference that changes sign is not a claim


def test_probe_command_writes_its_report_and_refuses_bad_drops(tmp_path, capsys):
    import json
    from pathlib import Path

    from tests.test_experts import _tiny_encoder
    from vtmae.cli import main

    store = str(Path(__file__).resolve().parent / "fixtures" / "store_v1")  # one train and one val session
    enc = _tiny_encoder(tmp_path)
    assert main(["probe", "--checkpoint", str(enc), "--data", store, "--drop", "tactile", "--out", str(tmp_path / "p"),
                 "--no-progress"]) == 0
    r = json.loads((tmp_path / "p" / "probe.json").read_text())
    assert r["drop"] == ["tactile"] and r["val_sessions"] == 1 and len(r["contact"]["pads"]) == 20
    assert (tmp_path / "p" / "probe.png").stat().st_size > 1000 and (tmp_path / "p" / "probe_pads.csv").is_file()
    assert "contact mean AUROC" in capsys.readouterr().out
    v = _tiny_encoder(tmp_path, "V")
    assert main(["probe", "--checkpoint", str(v), "--data", store, "--drop", "tactile", "--out", str(tmp_path / "q")]) == 2
    assert "a V model has no tactile tokens to drop" in capsys.readouterr().err
    assert main(["probe", "--checkpoint", str(enc), "--data", store, "--val-split", "test", "--out", str(tmp_path / "r")]) == 2
    assert "no sessions in split 'test'" in capsys.readouterr().err
