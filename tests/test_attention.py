"""IPL attention maps: known maps from constructed weights, normalisation, rollout, fused == unfused,
overlay sizes, the attention lift metric, masks from the store, and `vtmae attention` end to end."""

from __future__ import annotations

import json
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vtmae.analysis import MaskReader, attention_lift, frame_lifts, lift_report, patch_fractions
from vtmae.attention_maps import AttentionMaps, attention_rollout, ipl_attention_maps
from vtmae.figures import frame_panel, overlay, tile
from vtmae.model import FusionMAE, make_config, record_attention

SMALL = dict(image_size=32, patch_size=8, embed_dim=32, depth=2, num_heads=2, decoder_embed_dim=32,
             decoder_depth=1, decoder_num_heads=2)


def small_model(seed: int = 0, **kw) -> FusionMAE:
    torch.manual_seed(seed)
    return FusionMAE(make_config("tiny", **{**SMALL, **kw})).eval()


def inputs(model: FusionMAE, n: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    s = model.cfg.image_size
    images = torch.randn(n, 3, s, s, generator=g)
    tactile = (torch.rand(n, model.cfg.num_tactile, generator=g) > 0.5).float()
    return images, tactile


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    """3 short synthetic sessions with hand/object masks, 32 px, train and val."""
    import vtdata
    from vtdata.ingest.options import IngestOptions
    from vtdata.ingest.run import ingest
    from vtdata.synth import SynthConfig, synth_session

    base = tmp_path_factory.mktemp("attn")
    for i in range(3):
        synth_session(base / "src" / f"s{i}", "mcap", seed=40 + i, task="bottle_cap",
                      cfg=SynthConfig(seconds=1.5, width=160, height=120), keep_truth=False)
    for split_seed in range(30):
        root = base / f"store{split_seed}"
        ingest([base / "src"], root, IngestOptions(image_size=32, val_fraction=0.34, split_seed=split_seed),
               progress=False)
        if {s["split"] for s in vtdata.open(root).stores[0].shards()} == {"train", "val"}:
            return root
    raise AssertionError("no split seed gave both a train and a val split")


# ---- known maps from constructed weights -----------------------------------------------------------------
def _last_block_tokens(model: FusionMAE, images, tactile) -> torch.Tensor:
    parts = [model.ipl_token.expand(images.shape[0], -1, -1), model.image_tokens(images), model.tactile_tokens(tactile)]
    x = torch.cat(parts, dim=1)
    for blk in model.blocks[:-1]:
        x = blk(x)
    return x


@torch.no_grad()
def test_constructed_query_peaks_at_the_chosen_patch():
    """Single head; the last block's query is a constant bias equal to (scaled) patch j's normalised token
    and keys are the normalised tokens: the map is the softmax we compute by hand, peaked at patch j."""
    model = small_model(depth=1, num_heads=1)
    model.patch_embed.proj.weight.zero_()
    model.patch_embed.proj.bias.zero_()  # image tokens = positions + modality embedding: content-free
    images, tactile = inputs(model, 2)
    blk = model.blocks[-1]
    d = model.cfg.embed_dim
    j, c = 9, 6.0
    x = _last_block_tokens(model, images, tactile)
    ln = F.layer_norm(x, (d,), blk.norm1.weight, blk.norm1.bias, blk.norm1.eps)
    qkv = blk.attn.qkv
    qkv.weight.zero_()
    qkv.bias.zero_()
    qkv.weight[d:2 * d] = torch.eye(d)  # k = LN(x)
    qkv.bias[:d] = c * ln[0, 1 + j]  # q = c * LN(x_patch_j), the same for every token
    expected = torch.softmax((ln @ qkv.bias[:d]) * d**-0.5, dim=-1)  # every row, the IPL one too: (B, tokens)
    sl = model.token_slices()
    img = expected[:, sl["image"]]
    maps = ipl_attention_maps(model, images, tactile)
    np.testing.assert_allclose(maps.image.reshape(2, -1), (img / img.sum(-1, keepdim=True)).numpy(), rtol=1e-4,
                               atol=1e-6)
    np.testing.assert_allclose(maps.tactile_share, expected[:, sl["tactile"]].sum(-1).numpy(), rtol=1e-4)
    np.testing.assert_allclose(maps.tactile, expected[:, sl["tactile"]].numpy(), rtol=1e-4, atol=1e-7)
    g = model.cfg.image_size // model.cfg.patch_size
    assert all(np.unravel_index(m.argmax(), (g, g)) == divmod(j, g) for m in maps.image)
    assert (maps.image.reshape(2, -1)[:, j] > 0.5).all()


@torch.no_grad()
def test_zero_queries_give_uniform_attention():
    model = small_model()
    images, tactile = inputs(model)
    qkv = model.blocks[-1].attn.qkv
    qkv.weight[: 2 * model.cfg.embed_dim].zero_()
    qkv.bias[: 2 * model.cfg.embed_dim].zero_()
    n_img, n_tac = model.cfg.num_patches, model.cfg.num_tactile
    for heads in ("mean", "each"):
        maps = ipl_attention_maps(model, images, tactile, heads=heads)
        np.testing.assert_allclose(maps.image, 1.0 / n_img, rtol=1e-5)
        np.testing.assert_allclose(maps.tactile_share, n_tac / (1 + n_img + n_tac), rtol=1e-5)
        np.testing.assert_allclose(maps.image_share, n_img / (1 + n_img + n_tac), rtol=1e-5)


# ---- normalisation, axes, rollout --------------------------------------------------------------------------
@torch.no_grad()
def test_maps_sum_to_one_over_patches_with_axes():
    model = small_model()
    images, tactile = inputs(model)
    g, t = 4, model.cfg.num_tactile
    cases = {("last", "mean", False): (3, g, g), ("last", "each", False): (3, 2, g, g),
             ("all", "mean", False): (3, 2, g, g), ("all", "each", False): (3, 2, 2, g, g),
             ("last", "mean", True): (3, g, g), ("all", "mean", True): (3, 2, g, g), (0, "each", False): (3, 2, g, g)}
    for (layer, heads, roll), shape in cases.items():
        m = ipl_attention_maps(model, images, tactile, layer=layer, heads=heads, rollout=roll)
        assert m.image.shape == shape, (layer, heads, roll)
        assert m.tactile.shape == (*shape[:-2], t) and m.tactile_share.shape == shape[:-2]
        np.testing.assert_allclose(m.image.sum(axis=(-2, -1)), 1.0, rtol=1e-5)
        np.testing.assert_allclose(m.tactile.sum(-1), m.tactile_share, rtol=1e-5)
        assert ((m.image_share + m.tactile_share) < 1).all() and (m.image_share > 0).all()
        assert m.dims[0] == "frame" and m.dims[-2:] == ("y", "x") and len(m.dims) == len(shape)
    each = ipl_attention_maps(model, images, tactile, heads="each")
    mean = ipl_attention_maps(model, images, tactile)
    # the mean map is the heads' raw rows averaged, then renormalised
    raw = each.image * each.image_share[..., None, None]
    np.testing.assert_allclose(mean.image, raw.mean(1) / raw.mean(1).sum(axis=(-2, -1), keepdims=True), rtol=1e-5)
    with pytest.raises(ValueError, match="rollout averages"):
        ipl_attention_maps(model, images, tactile, heads="each", rollout=True)
    with pytest.raises(ValueError, match="tactile"):
        ipl_attention_maps(model, images, None)
    # an image-only model: no tactile tokens, zero tactile share; uint8 frames (H, W, 3) are accepted
    v = small_model(modalities="V")
    frames = np.random.default_rng(0).integers(0, 255, (2, 48, 48, 3), np.uint8)
    mv = ipl_attention_maps(v, frames)
    assert mv.tactile is None and (mv.tactile_share == 0).all() and mv.image.shape == (2, 4, 4)
    np.testing.assert_allclose(mv.image.sum(axis=(-2, -1)), 1.0, rtol=1e-5)


@torch.no_grad()
def test_rollout_matches_a_reference_and_rows_sum_to_one():
    model = small_model()
    images, tactile = inputs(model)
    with record_attention(model) as att:
        model.encode_tokens(images, tactile)
    r = attention_rollout([att[0], att[1]])
    for m in r:
        torch.testing.assert_close(m.sum(-1), torch.ones(m.shape[:-1]))
    eye = np.eye(att[0].shape[-1])
    a1, a2 = ((att[i].mean(1).numpy() + eye) / 2 for i in (0, 1))  # (A + I) with rows renormalised
    ref = np.einsum("bij,bjk->bik", a2, a1)[:, 0]
    sl = model.token_slices()
    img = ref[:, sl["image"]]
    maps = ipl_attention_maps(model, images, tactile, rollout=True)
    np.testing.assert_allclose(maps.image.reshape(3, -1), img / img.sum(-1, keepdims=True), rtol=1e-4)
    np.testing.assert_allclose(maps.tactile_share, ref[:, sl["tactile"]].sum(-1), rtol=1e-4)
    # rollout through one block: the identity adds only to the IPL column, so the image map is the block's own
    first = ipl_attention_maps(model, images, tactile, layer=0, rollout=True)
    np.testing.assert_allclose(first.image, ipl_attention_maps(model, images, tactile, layer=0).image, rtol=1e-5)
    assert not np.allclose(maps.image, first.image)


@torch.no_grad()
def test_fused_and_unfused_attention_give_the_same_outputs():
    model = small_model()
    images, tactile = inputs(model)
    assert all(b.attn.fused_attn for b in model.blocks)
    fused = model.encode_tokens(images, tactile)
    out_fused = model(images, tactile, generator=torch.Generator().manual_seed(1))
    with record_attention(model) as att:
        assert not any(b.attn.fused_attn for b in model.blocks)
        unfused = model.encode_tokens(images, tactile)
        out_unfused = model(images, tactile, generator=torch.Generator().manual_seed(1))
        assert sorted(att) == [0, 1]
    assert all(b.attn.fused_attn for b in model.blocks)  # restored
    torch.testing.assert_close(fused, unfused, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out_fused.loss, out_unfused.loss, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out_fused.pred_image, out_unfused.pred_image, rtol=1e-5, atol=1e-5)
    ipl_attention_maps(model, images, tactile, layer="all")
    torch.testing.assert_close(model.encode_tokens(images, tactile), fused)


# ---- drawing -----------------------------------------------------------------------------------------------
def test_overlay_and_panels_match_frame_sizes():
    from vtdata.layout import load_layout
    from vtmae.figures import HandPanel

    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (37, 53, 3), np.uint8)
    grid = rng.random((4, 4))
    ov = overlay(frame, grid, alpha=0.5)
    assert ov.shape == frame.shape and ov.dtype == np.uint8
    assert np.array_equal(overlay(frame, grid, alpha=0.0), frame)
    hot = np.zeros((4, 4))
    hot[0, 3] = 1.0
    ov = overlay(np.zeros((40, 40, 3), np.uint8), hot, alpha=1.0, cmap="gray")
    assert ov[:10, 30:].mean() > ov[30:, :10].mean() + 100  # the hot patch is top right
    pads = HandPanel(load_layout(), 74)
    panel = frame_panel(frame, np.stack([grid, grid]), pads, rng.random(20), rng.integers(0, 2, 20), zoom=2)
    assert panel.shape == (74, 2 * 2 * 53 + 74, 3)
    t = tile([panel] * 5, 2)
    assert t.shape == (3 * 74, 2 * panel.shape[1], 3)


# ---- the metric --------------------------------------------------------------------------------------------
def test_attention_lift():
    mask = np.zeros((64, 64), np.uint8)
    mask[:16, :32] = 1  # hand: patches (0, 0), (0, 1) of a 4x4 grid of 16 px patches
    mask[16:24, :16] = 2  # object: the top half of patch (1, 0)
    f = patch_fractions(mask, (4, 4))
    expected = np.zeros((4, 4))
    expected[0, :2] = 1.0
    expected[1, 0] = 0.5
    np.testing.assert_allclose(f, expected)
    np.testing.assert_allclose(patch_fractions(mask, (4, 4), labels=(1,)).sum(), 2.0)
    area = f.mean()
    uniform = np.full((4, 4), 1 / 16)
    assert attention_lift(uniform, f) == pytest.approx(1.0)
    inside = (f == 1.0) / (f == 1.0).sum()  # concentrated in the fully covered patches
    assert attention_lift(inside, f) == pytest.approx(1 / area)
    rng = np.random.default_rng(0)  # any map with as much mass inside as the region's area: 1.0
    a = rng.random((4, 4)) + 0.1
    fb = (f == 1.0).astype(float)
    ab = fb.mean()
    b = ab * a * fb / (a * fb).sum() + (1 - ab) * a * (1 - fb) / (a * (1 - fb)).sum()
    assert b.sum() == pytest.approx(1.0) and attention_lift(b, fb) == pytest.approx(1.0)
    outside = (f == 0) / (f == 0).sum()
    assert attention_lift(outside, f) == pytest.approx(0.0)
    assert np.isnan(attention_lift(uniform, np.zeros((4, 4))))
    # batched: per-frame maps of every head against each frame's mask; frames without a mask are NaN
    maps = AttentionMaps(np.stack([uniform, inside])[:, None].repeat(2, 1), np.ones((2, 2)), np.zeros((2, 2)), None,
                         ("frame", "head", "y", "x"), [0], "each")
    lifts = frame_lifts(maps, np.stack([mask, mask]), np.array([True, False]))
    assert lifts.shape == (2, 2)
    np.testing.assert_allclose(lifts[0], 1.0)
    assert np.isnan(lifts[1]).all()
    rep = lift_report(np.array([1.0, 2.0, 4.0, np.nan]), np.array([[0, 1], [0, 0], [1, 1], [1, 0]]))
    assert rep["contact"] == {"n": 2, "mean": 2.5, "median": 2.5, "std": 1.5}
    assert rep["no_contact"]["mean"] == 2.0 and rep["all"]["n"] == 3


def test_masks_read_by_key_match_the_shards(store):
    import vtdata

    ds = vtdata.open(store)
    sid = ds.sessions.index[0]
    frames = ds.frames(columns=["frame_index", "shard", "key", "has_mask"], filter={"session": [sid]},
                       pandas=True).sort_values("frame_index", ignore_index=True)
    assert frames.has_mask.all()
    reader = MaskReader(ds)
    for i in (0, len(frames) // 2, len(frames) - 1):
        m = reader(sid, i)
        assert m.shape == ds.image(sid, i).shape[:2] and m.dtype == np.uint8
        assert set(np.unique(m)) <= {0, 1, 2} and (m == 1).any()
        with tarfile.open(store / frames.shard[i]) as tf:
            ref = tf.extractfile(f"{frames.key[i]}.mask.png").read()
        assert reader.mask_bytes(sid, i) == ref
    with pytest.raises(IndexError):
        reader(sid, len(frames))
    reader.close()
    ds.close()


# ---- the command -------------------------------------------------------------------------------------------
def test_cli_end_to_end(store, tmp_path):
    import vtdata
    from vtmae.cli import main
    from vtmae.train import TrainConfig, train

    run = tmp_path / "run"
    train(TrainConfig(data=[str(store)], out=str(run), model=dict(SMALL), max_steps=3, batch_size=8, lr=1e-3,
                      warmup_steps=1, num_workers=0, progress=False, val=False))
    ds = vtdata.open(store)
    sid = ds.sessions.index[0]
    ft = ds.frames(columns=["frame_index", "timestamp_ns"], filter={"session": [sid]}, pandas=True)
    ft = ft.sort_values("frame_index", ignore_index=True)
    n, h = len(ft), ds.image(sid, 0).shape[0]
    ds.close()
    out = tmp_path / "att"
    assert main(["attention", "--checkpoint", str(run), "--data", str(store), "--session", sid, "--out", str(out),
                 "--video", "--grid-frames", "6"]) == 0
    sdir = out / sid
    assert len(list(sdir.glob("frame_*.png"))) == len(list(sdir.glob("overlay_*.png"))) == n
    ov = cv2.imread(str(sdir / "overlay_000000.png"))
    assert ov.shape == (h, h, 3)  # the overlay alone: the frame's size
    panel = cv2.imread(str(sdir / f"frame_{ft.frame_index.iloc[-1]:06d}.png"))
    zoom = -(-192 // h)
    assert panel.shape[0] == zoom * h and panel.shape[1] == zoom * h + zoom * h
    grid = cv2.imread(str(sdir / "grid.png"))
    assert grid.shape[:2] == (2 * panel.shape[0], 3 * panel.shape[1])  # 6 panels, at most 4 a row, balanced: 2 x 3
    cap = cv2.VideoCapture(str(sdir / "attention.mp4"))
    count, size = 0, None
    while True:
        ok, im = cap.read()
        if not ok:
            break
        count, size = count + 1, im.shape
    cap.release()
    assert count == n and size[:2] == panel.shape[:2]
    with np.load(out / "attention.npz", allow_pickle=False) as z:
        assert z["maps"].shape == (n, 4, 4) and tuple(z["dims"]) == ("frame", "y", "x")
        np.testing.assert_allclose(z["maps"].sum(axis=(1, 2)), 1.0, rtol=1e-5)
        assert (z["session_id"] == sid).all() and z["frame_index"].tolist() == ft.frame_index.tolist()
        assert z["timestamps_ns"].tolist() == ft.timestamp_ns.tolist()
        assert z["tactile_attention"].shape == (n, 20) and z["contact"].shape == (n, 20)
        assert json.loads(str(z["attrs"]))["layer"] == "last"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == n and summary["summary"]["all"]["all"]["n"] == n  # every frame has a mask
    assert summary["summary"]["all"]["all"]["mean"] > 0

    out2 = tmp_path / "att2"
    assert main(["attention", "--checkpoint", str(run), "--data", str(store), "--out", str(out2), "--layer", "all",
                 "--rollout", "--no-frame-pngs", "--stride", "4"]) == 0
    with np.load(out2 / "attention.npz", allow_pickle=False) as z:
        assert tuple(z["dims"]) == ("frame", "layer", "y", "x") and z["maps"].shape[1:] == (2, 4, 4)
        assert (z["frame_index"] % 4 == 0).all()
        val_sessions = set(z["session_id"].tolist())
    ds = vtdata.open(store)
    assert val_sessions == set(ds.sessions.index[ds.sessions.split == "val"])
    ds.close()
    assert not list(out2.glob("*/frame_*.png")) and all((out2 / s / "grid.png").is_file() for s in val_sessions)
    assert main(["attention", "--checkpoint", str(run), "--data", str(store), "--out", str(out2), "--rollout",
                 "--heads", "each"]) == 2


def test_store_attention_reads_the_right_frames_and_masks(store):
    import vtdata
    from vtmae.attention_maps import store_attention

    model = small_model(3)
    ds = vtdata.open(store)
    sid = ds.sessions.index[1]
    maps = store_attention(model, ds, sessions=[sid], stride=3)
    n = int(ds.sessions.loc[sid, "n_frames"])
    assert len(maps) == len(range(0, n, 3)) and maps.position.tolist() == list(range(0, n, 3))
    reader = MaskReader(ds)
    for k in (1, len(maps) - 1):
        assert np.array_equal(maps.frames[k], ds.image(sid, int(maps.position[k])))
        assert np.array_equal(maps.masks[k], reader(sid, int(maps.position[k])))
    reader.close()
    tac = ds.frames(columns=["frame_index", "tactile"], filter={"session": [sid]}, pandas=True)
    tac = np.stack(tac.sort_values("frame_index").tactile.to_numpy())[::3]
    assert np.array_equal(maps.contact, tac)
    direct = ipl_attention_maps(model, maps.frames, tac)
    np.testing.assert_allclose(maps.image, direct.image, rtol=1e-5)
    ds.close()
