"""Unit tests of the fusion MAE (vtmae.model, vtmae.pos_embed, vtmae.checkpoint)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vtmae import checkpoint as ckpt_io
from vtmae.model import FusionMAE, MAEConfig, ipl_attention, make_config, random_masking, record_attention
from vtmae.pos_embed import sincos_1d, sincos_2d

SMALL = dict(image_size=32, patch_size=8, embed_dim=32, depth=2, num_heads=2, decoder_embed_dim=16,
             decoder_depth=1, decoder_num_heads=2)


def small(**kw) -> FusionMAE:
    torch.manual_seed(0)
    return FusionMAE(make_config("tiny", **{**SMALL, **kw}))


def batch(b=3, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 3, size, size, generator=g), (torch.rand(b, 20, generator=g) > 0.5).float()


def test_presets_follow_layout_and_paper():
    tiny, vits = make_config("tiny"), make_config("vits")
    assert tiny.num_tactile == vits.num_tactile == 20
    assert (vits.image_size, vits.patch_size, vits.embed_dim, vits.depth, vits.num_heads) == (224, 16, 384, 12, 6)
    assert (vits.decoder_embed_dim, vits.decoder_depth) == (192, 6)
    assert (vits.mask_ratio_image, vits.mask_ratio_tactile, vits.lambda_c) == (0.75, 0.5, 10.0)
    assert MAEConfig.from_dict(json.loads(json.dumps(tiny.to_dict()))) == tiny
    with pytest.raises(ValueError, match="modalities"):
        make_config("tiny", modalities="X")


def test_patchify_unpatchify_round_trip():
    m = small()
    x, _ = batch()
    p = m.patchify(x)
    assert p.shape == (3, 16, 8 * 8 * 3)
    assert torch.equal(m.unpatchify(p), x)
    # patch 1 is the second patch of the first row, each patch flattened (p, p, C)
    assert torch.equal(p[0, 1].reshape(8, 8, 3), x[0, :, 0:8, 8:16].permute(1, 2, 0))


def test_sincos_values():
    e = sincos_1d(8, np.arange(3))
    assert e.shape == (3, 8)
    np.testing.assert_allclose(e[0], [0, 0, 0, 0, 1, 1, 1, 1], atol=1e-7)
    omega = 1.0 / 10000 ** (np.arange(4) / 4.0)
    np.testing.assert_allclose(e[2], np.concatenate([np.sin(2 * omega), np.cos(2 * omega)]), rtol=1e-6)
    e2 = sincos_2d(16, 2, 3)
    assert e2.shape == (6, 16)
    # row-major patches: patch (r, c) -> [1-D(r) | 1-D(c)]
    np.testing.assert_allclose(e2[4], np.concatenate([sincos_1d(8, [1])[0], sincos_1d(8, [1])[0]]), rtol=1e-6)
    np.testing.assert_allclose(e2[2], np.concatenate([sincos_1d(8, [0])[0], sincos_1d(8, [2])[0]]), rtol=1e-6)
    m = small()
    np.testing.assert_allclose(m.pos_image[0].numpy(), sincos_2d(32, 4, 4))
    np.testing.assert_allclose(m.pos_tactile[0].numpy(), sincos_1d(32, np.arange(20)))


@pytest.mark.parametrize("length,ratio", [(16, 0.75), (20, 0.5), (49, 0.75), (10, 0.9), (20, 0.0), (20, 1.0)])
def test_masking_counts_and_reproducible(length, ratio):
    g = torch.Generator().manual_seed(3)
    keep, mask, restore = random_masking(5, length, ratio, generator=g)
    n_mask = round(length * ratio)
    assert keep.shape == (5, length - n_mask)
    assert (mask.sum(1) == n_mask).all()
    for b in range(5):  # the kept ids are exactly the unmasked ones
        assert set(keep[b].tolist()) == set(torch.nonzero(mask[b] == 0).flatten().tolist())
    keep2, mask2, restore2 = random_masking(5, length, ratio, generator=torch.Generator().manual_seed(3))
    assert torch.equal(keep, keep2) and torch.equal(mask, mask2) and torch.equal(restore, restore2)
    if 0 < n_mask < length:
        _, mask3, _ = random_masking(5, length, ratio, generator=torch.Generator().manual_seed(4))
        assert not torch.equal(mask, mask3)
        assert not all(torch.equal(mask[0], mask[b]) for b in range(1, 5))  # per-sample masks


def test_encoder_sees_only_visible_tokens():
    m = small()
    x, t = batch()
    seen = []
    m.blocks[0].register_forward_hook(lambda _m, inp, _o: seen.append(inp[0].shape))
    latent, masks, _ = m.forward_encoder(x, t, torch.Generator().manual_seed(0))
    # IPL + 16 * 0.25 image patches + 20 * 0.5 tactile tokens
    assert seen[0] == (3, 1 + 4 + 10, 32) == latent.shape
    assert masks["image"].sum(1).tolist() == [12] * 3 and masks["tactile"].sum(1).tolist() == [10] * 3
    assert m.token_counts() == {"encoder": 15, "decoder": 37}
    # the visible tokens are exactly the gathered, unmasked ones: changing a masked pad changes nothing
    g = torch.Generator().manual_seed(0)
    out1 = m.forward_encoder(x, t, g)[0]
    t2 = t.clone()
    t2[masks["tactile"].bool()] = 1 - t2[masks["tactile"].bool()]
    out2 = m.forward_encoder(x, t2, torch.Generator().manual_seed(0))[0]
    assert torch.allclose(out1, out2)


@pytest.mark.parametrize("modalities", ["VT", "V", "T"])
@pytest.mark.parametrize("tactile_loss,loss_on", [("mse", "masked"), ("bce", "all")])
def test_variants_run_and_backprop(modalities, tactile_loss, loss_on):
    m = small(modalities=modalities, tactile_loss=tactile_loss, loss_on=loss_on)
    x, t = batch()
    out = m(x, t, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(out.loss)
    out.loss.backward()
    grads = [n for n, p in m.named_parameters() if p.grad is None]
    assert not grads, f"parameters without gradient: {grads}"
    assert (out.pred_image is None) == ("V" not in modalities)
    assert (out.pred_tactile is None) == ("T" not in modalities)
    if out.pred_image is not None:
        assert out.pred_image.shape == (3, 16, 192)
    if out.pred_tactile is not None:
        assert out.pred_tactile.shape == (3, 20)
    h = m.encode(x, t)
    assert h.shape == (3, 32)
    if modalities == "V":
        assert not any("tactile" in n for n, _ in m.named_parameters())
    if modalities == "T":
        assert not any("patch_embed" in n or "image" in n for n, _ in m.named_parameters())


def test_loss_is_weighted_sum():
    m = small(lambda_v=2.0, lambda_c=10.0)
    x, t = batch()
    out = m(x, t, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(out.loss, 2.0 * out.loss_image + 10.0 * out.loss_tactile)


def test_attention_recording_matches_fused_and_restores():
    m = small().eval()
    x, t = batch()
    h_fused = m.encode(x, t)
    before = [b.attn.fused_attn for b in m.blocks]
    with record_attention(m, blocks=[1]) as maps:
        assert m.blocks[1].attn.fused_attn is False and m.blocks[0].attn.fused_attn == before[0]
        h = m.encode(x, t)
    assert [b.attn.fused_attn for b in m.blocks] == before
    assert torch.allclose(h, h_fused, atol=1e-5)
    assert list(maps) == [1] and maps[1].shape == (3, 2, 37, 37)
    a = ipl_attention(m, x, t)
    assert a.shape == (3, 2, 2, 37)
    assert torch.allclose(a.sum(-1), torch.ones(3, 2, 2), atol=1e-5)
    assert m.token_slices() == {"ipl": slice(0, 1), "image": slice(1, 17), "tactile": slice(17, 37)}


def test_checkpoint_round_trip(tmp_path):
    m = small()
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3, betas=(0.9, 0.95))
    x, t = batch()
    m(x, t, generator=torch.Generator().manual_seed(0)).loss.backward()
    opt.step()
    path = ckpt_io.save_checkpoint(tmp_path / "ck", m, m.cfg, opt, {"step": 1, "scheduler": {"step": 1}})
    ckpt_io.mark_latest(tmp_path, path)
    m2, cfg2 = ckpt_io.load_model(tmp_path)
    assert cfg2 == m.cfg
    for (k, v), (k2, v2) in zip(m.state_dict().items(), m2.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    assert "mask_token" in m2.state_dict()
    meta, _, optim_state = ckpt_io.load_training_state(path)
    opt2 = torch.optim.AdamW(m2.parameters(), lr=1e-3, betas=(0.9, 0.95))
    opt2.load_state_dict(optim_state)
    s1, s2 = opt.state_dict(), opt2.state_dict()
    assert s1["param_groups"] == s2["param_groups"]
    for pid in s1["state"]:
        for k in s1["state"][pid]:
            assert torch.equal(s1["state"][pid][k], s2["state"][pid][k])
    assert meta["step"] == 1
    # every file is safetensors or JSON: nothing to unpickle
    assert sorted(p.name for p in path.iterdir()) == ["config.json", "model.safetensors", "state.json", "state.safetensors"]


@pytest.mark.parametrize("modalities,tactile_loss,loss_on", [("VT", "mse", "masked"), ("VT", "bce", "all"),
                                                             ("V", "mse", "masked"), ("T", "bce", "masked")])
def test_forward_loss_is_the_papers_loss(modalities, tactile_loss, loss_on):
    """forward = encoder + decoder + forward_loss; the loss written out here from the MAE recipe."""
    m = small(modalities=modalities, tactile_loss=tactile_loss, loss_on=loss_on, lambda_v=2.0)
    x, t = batch()
    out = m(x, t, generator=torch.Generator().manual_seed(1))
    expected = torch.zeros(())
    if "V" in modalities:
        target = m.patchify(x)
        target = (target - target.mean(-1, keepdim=True)) / (target.var(-1, keepdim=True) + 1e-6) ** 0.5
        per_patch = ((out.pred_image - target) ** 2).mean(-1)
        w = out.mask_image if loss_on == "masked" else torch.ones_like(out.mask_image)
        torch.testing.assert_close(out.loss_image, (per_patch * w).sum() / w.sum())
        expected = expected + 2.0 * out.loss_image
    if "T" in modalities:
        p = out.pred_tactile
        per = -(t * torch.log(torch.sigmoid(p)) + (1 - t) * torch.log(1 - torch.sigmoid(p))) if tactile_loss == "bce" \
            else (p - t) ** 2
        w = out.mask_tactile if loss_on == "masked" else torch.ones_like(out.mask_tactile)
        torch.testing.assert_close(out.loss_tactile, (per * w).sum() / w.sum())
        expected = expected + 10.0 * out.loss_tactile
    torch.testing.assert_close(out.loss, expected)
    masks = {k: v for k, v in (("image", out.mask_image), ("tactile", out.mask_tactile)) if v is not None}
    again = m.forward_loss(x, t, out.pred_image, out.pred_tactile, masks)
    assert all((a is None and b is None) or torch.equal(a, b)
               for a, b in zip(again, (out.loss, out.loss_image, out.loss_tactile)))


@pytest.mark.parametrize("modalities", ["VT", "V", "T"])
def test_encode_tokens_is_the_unmasked_encoder(modalities):
    """Every token in contract order (IPL, patches, pads) through the blocks; no randomness consumed."""
    m = small(modalities=modalities).eval()
    x, t = batch()
    parts = [m.ipl_token.expand(3, -1, -1)]
    if "V" in modalities:
        parts.append(m.image_tokens(x))
    if "T" in modalities:
        parts.append(m.tactile_tokens(t))
    h = torch.cat(parts, dim=1)
    for blk in m.blocks:
        h = blk(h)
    rng = torch.get_rng_state()
    with torch.no_grad():
        tokens = m.encode_tokens(x if "V" in modalities else None, t if "T" in modalities else None)
    assert torch.equal(torch.get_rng_state(), rng)
    torch.testing.assert_close(tokens, m.norm(h).detach(), rtol=0, atol=0)
    latent, masks, restore = m.forward_encoder(x, t, masked=False)
    assert masks == {} == restore and latent.shape == tokens.shape


def test_weight_decay_only_on_weight_matrices():
    """timm's groups with FusionMAE.no_weight_decay(): decay on weight matrices, none on biases, norms,
    the IPL and mask tokens or the modality embeddings."""
    from timm.optim import param_groups_weight_decay

    m = small()
    groups = param_groups_weight_decay(m, 0.05, no_weight_decay_list=m.no_weight_decay())
    decayed = {id(p) for g in groups if g["weight_decay"] == 0.05 for p in g["params"]}
    names = {id(p): n for n, p in m.named_parameters()}
    assert sum(len(g["params"]) for g in groups) == len(names)
    expect = {n for n, p in m.named_parameters() if p.ndim > 1 and not n.endswith(".bias")
              and n not in ("ipl_token", "mask_token", "image_embed", "tactile_embed", "decoder_image_embed",
                            "decoder_tactile_embed")}
    assert {names[i] for i in decayed} == expect
    assert {"tactile_weight", "tactile_bias", "patch_embed.proj.weight", "decoder_embed.weight"} <= expect
