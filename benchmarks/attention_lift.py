"""Attention lift: does touch make the IPL token look at the hand and the object (the paper's Fig. 6B)?

Builds a synthetic store (or reuses ``--data``; it needs hand/object masks), trains a fusion (VT) and an
image-only (V) ``tiny`` MAE with the same budget (same steps, batch, lr, seed and data), then measures on
every frame of the store (``--split val`` for the held-out sessions only), with nothing masked:

* lift = the IPL attention mass inside hand ∪ object / their area fraction (1.0 = uniform; the most a
  map can reach is 1 / area fraction), from the last block and from attention rollout;
* on frames with any tactile contact vs without, and the VT model's tactile share (the part of the IPL
  row on tactile tokens) on both;
* the same for the untrained models (same seed, step 0) as the architecture's baseline;
* the share of frames where VT's lift beats V's on the same frame (paired).

The paper's claim, in numbers: VT lift > V lift. With ``--seeds 0,1,2`` each seed trains its own pair
of models (same budget) and the paired differences of every (seed, held-out session) are pooled: the
mean and a 95 % Student-t interval of VT − V, for the last block and for the rollout
(``vtmae.analysis.paired_interval``). Prints a table per seed and the pooled intervals, writes JSON.

    python benchmarks/attention_lift.py                   # ~2-3 CPU minutes per model
    python benchmarks/attention_lift.py --steps 2000 --sessions 32
    python benchmarks/attention_lift.py --data STORE --work /tmp/lift
    python benchmarks/attention_lift.py --work /tmp/lift --reuse --split val   # same models, held-out frames
    python benchmarks/attention_lift.py --sessions 24 --split val --seeds 0,1,2 --work /tmp/lift3
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from vtdata.jsonio import write_json
from vtmae.analysis import (
    HAND_OBJECT,
    LABEL_HAND,
    LABEL_OBJECT,
    contact_frames,
    frame_lifts,
    lift_report,
    paired_interval,
)
from vtmae.attention import store_attention
from vtmae.checkpoint import load_model
from vtmae.model import FusionMAE, make_config
from vtmae.train import TrainConfig, train


def build_store(root: Path, sessions: int, seconds: float, image_size: int, seed: int, world: str = "glove") -> Path:
    import vtdata
    from vtdata.ingest.options import IngestOptions
    from vtdata.ingest.run import ingest
    from vtdata.store.manifest import MANIFEST
    from vtdata.synth import SynthConfig, synth_session

    store = root / "store"
    if (store / MANIFEST).is_file():
        return store
    cfg = SynthConfig(seconds=seconds, width=160, height=120, world=world)
    for k in range(sessions):  # tasks drawn from the seed: a mix of motions and objects
        synth_session(root / "src" / f"s{k:03d}", "mcap", seed=seed + k, cfg=cfg, keep_truth=False)
    for split_seed in range(50):
        ingest([root / "src"], store, IngestOptions(image_size=image_size, val_fraction=0.25, split_seed=split_seed),
               progress=False)
        if {s["split"] for s in vtdata.open(store).stores[0].shards()} == {"train", "val"}:
            return store
        import shutil

        shutil.rmtree(store)
    raise RuntimeError("no split seed gave both a train and a val split")


def measure(model: FusionMAE, store: Path, split: str, stride: int = 1) -> dict:
    out = {}
    for name, kw in (("last", {}), ("rollout", {"rollout": True})):
        maps = store_attention(model, store, split=None if split == "all" else split, stride=stride, with_frames=False, **kw)
        if maps.masks is None or not maps.has_mask.any():
            raise SystemExit(f"{store}: no hand/object masks in split {split!r}; lift needs them")
        lifts = frame_lifts(maps, maps.masks, maps.has_mask)
        rep = lift_report(lifts, maps.contact, maps.tactile_share)
        if name == "last":
            rep["hand"] = lift_report(frame_lifts(maps, maps.masks, maps.has_mask, (LABEL_HAND,)), maps.contact)["all"]
            rep["object"] = lift_report(frame_lifts(maps, maps.masks, maps.has_mask, (LABEL_OBJECT,)),
                                        maps.contact)["all"]
            inside = np.isin(maps.masks, HAND_OBJECT) & maps.has_mask[:, None, None]
            rep["area_fraction"] = float(inside[maps.has_mask].mean())
            rep["max_lift"] = float(np.nanmean(1.0 / inside[maps.has_mask].mean(axis=(1, 2))))
        rep["per_frame"] = lifts.tolist()
        out[name] = rep
    out["contact_frames"] = int(contact_frames(maps.contact).sum())
    out["frames"] = len(maps)
    out["session_id"] = maps.session_id.tolist()
    return out


def last_train_loss(run: Path) -> float | None:
    import csv

    with open(run / "metrics.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["split"] == "train"]
    return float(rows[-1]["loss"]) if rows else None


def one_seed(args, seed: int, store: Path, work: Path) -> dict:
    """Train the VT and V pair of one seed and measure them; the per-seed results."""
    results = {"store": str(store), "steps": args.steps, "batch_size": args.batch_size, "lr": args.lr,
               "preset": args.preset, "seed": seed, "split": args.split, "models": {}}
    for mod in ("VT", "V"):
        torch.manual_seed(seed)  # the same initial weights train() starts from
        sizes = {"image_size": args.image_size, "patch_size": args.patch_size}
        init = FusionMAE(make_config(args.preset, modalities=mod, **sizes)).eval()
        res = {"init": measure(init, store, args.split, args.stride)}
        run = work / (f"run_{mod}" if seed == args.seed and args.seeds is None else f"run_{mod}_s{seed}")
        t = time.perf_counter()
        done = run / "summary.json"
        if args.reuse and done.is_file() and json.loads(done.read_text())["steps"] == args.steps:
            summary = json.loads(done.read_text())
            res["train_s"] = summary["train_s"]
            print(f"{mod}: reusing {run}", file=sys.stderr)
        else:
            summary = train(TrainConfig(data=[str(store)], out=str(run), preset=args.preset,
                                        model={"modalities": mod, **{k: v for k, v in sizes.items() if v}},
                                        max_steps=args.steps, batch_size=args.batch_size,
                                        lr=args.lr, warmup_steps=max(1, args.steps // 20), num_workers=args.workers,
                                        progress=False, seed=seed, val=False, keep=1,
                                        overwrite=(run / "train_config.json").is_file()))
            res["train_s"] = time.perf_counter() - t
        res["train_loss_last"] = last_train_loss(run)
        model, _ = load_model(run)
        res["trained"] = measure(model, store, args.split, args.stride)
        results["models"][mod] = res
        print(f"{mod}: {summary['steps']} steps in {res['train_s']:.0f} s, last train loss "
              f"{res['train_loss_last']:.4f}", file=sys.stderr)

    # paired: the same val frames under both models
    paired = {}
    for stage in ("init", "trained"):
        for kind in ("last", "rollout"):
            a = np.asarray(results["models"]["VT"][stage][kind]["per_frame"])
            b = np.asarray(results["models"]["V"][stage][kind]["per_frame"])
            ok = np.isfinite(a) & np.isfinite(b)
            sid = np.asarray(results["models"]["VT"][stage]["session_id"])[ok]
            diff = a[ok] - b[ok]
            per_session = [float(diff[sid == s].mean()) for s in dict.fromkeys(sid.tolist())]
            paired[f"{stage}/{kind}"] = {"vt_minus_v_mean": float(diff.mean()), "vt_beats_v_frames": float((diff > 0).mean()),
                                         "vt_minus_v_per_session": per_session}
    results["paired"] = paired

    print(f"\nattention lift on the {args.split} split ({results['models']['VT']['trained']['frames']} frames, "
          f"{results['models']['VT']['trained']['contact_frames']} with contact); hand ∪ object area fraction "
          f"{results['models']['VT']['trained']['last']['area_fraction']:.3f} (max lift "
          f"~{results['models']['VT']['trained']['last']['max_lift']:.2f}); {args.steps} steps × batch {args.batch_size}")
    print("| model | stage | map | lift all | contact | no contact | hand | object | tactile share (contact / none) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for mod in ("VT", "V"):
        for stage in ("init", "trained"):
            for kind in ("last", "rollout"):
                r = results["models"][mod][stage][kind]
                ts = r["tactile_share"]
                share = f"{fmt(ts['contact']['mean'])} / {fmt(ts['no_contact']['mean'])}" if mod == "VT" else "-"
                hand = fmt(r["hand"]["mean"]) if "hand" in r else "   -  "
                obj = fmt(r["object"]["mean"]) if "object" in r else "   -  "
                print(f"| {mod} | {stage} | {kind} | {fmt(r['all']['mean'])} | {fmt(r['contact']['mean'])} | "
                      f"{fmt(r['no_contact']['mean'])} | {hand} | {obj} | {share} |")
    print("\npaired (same frames): VT lift − V lift")
    for k, v in paired.items():
        ps = ", ".join(f"{x:+.2f}" for x in v["vt_minus_v_per_session"])
        print(f"  {k:16s} mean {v['vt_minus_v_mean']:+.3f}; VT > V on {100 * v['vt_beats_v_frames']:.0f}% of frames; "
              f"per session: {ps}")
    verdict = paired["trained/last"]["vt_minus_v_mean"] > 0
    results["claim_vt_lift_gt_v_lift"] = bool(verdict)
    print(f"\nclaim 'VT lift > V lift' (trained, last block): {'holds' if verdict else 'does NOT hold'} on this run (seed {seed})")
    return results


def fmt(x) -> str:
    return "   -  " if x is None else f"{x:6.3f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="a store with masks (default: synthesise one under --work)")
    ap.add_argument("--work", default=None, help="work directory (default: a temporary one)")
    ap.add_argument("--sessions", type=int, default=16, help="synthetic sessions")
    ap.add_argument("--seconds", type=float, default=4.0, help="seconds per synthetic session")
    ap.add_argument("--world", default="glove", choices=("glove", "visible"), help="world of the synthetic sessions")
    ap.add_argument("--steps", type=int, default=800, help="optimizer steps per model: the budget (same for both)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--image-size", type=int, default=None, help="model input size (default: the preset's)")
    ap.add_argument("--patch-size", type=int, default=None, help="(default: the preset's)")
    ap.add_argument("--seed", type=int, default=0, help="store synthesis seed (and the model seed without --seeds)")
    ap.add_argument("--seeds", default=None, help="model seeds, comma-separated (default: --seed): a model pair each")
    ap.add_argument("--split", default="all",
                    help="frames to measure on: all (default: where the trained models look, on every session), "
                         "val (held-out sessions only; few with the default store) or train")
    ap.add_argument("--stride", type=int, default=1, help="measure every N-th frame of each session (default 1: all)")
    ap.add_argument("--reuse", action="store_true",
                    help="reuse WORK/run_VT and WORK/run_V when they finished the same number of steps")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--workers", type=int, default=0,
                    help="loader processes (0: load in the training process; on 2 cores a worker next to 2 "
                         "torch threads slows steps several-fold)")
    ap.add_argument("--out", default=None, help="JSON results (default: WORK/attention_lift.json)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    work = Path(args.work or tempfile.mkdtemp(prefix="vtdex_lift_"))
    work.mkdir(parents=True, exist_ok=True)
    cfg = make_config(args.preset, image_size=args.image_size, patch_size=args.patch_size)
    t0 = time.perf_counter()
    store = Path(args.data) if args.data else build_store(work, args.sessions, args.seconds, cfg.image_size, args.seed, args.world)
    print(f"store {store} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)

    seeds = [int(x) for x in args.seeds.split(",")] if args.seeds else [args.seed]
    per_seed = [one_seed(args, seed, store, work) for seed in seeds]
    results = dict(per_seed[0], seeds=seeds, per_seed=per_seed)
    pooled = {}
    for kind in ("last", "rollout"):
        diffs = [d for r in per_seed for d in r["paired"][f"trained/{kind}"]["vt_minus_v_per_session"]]
        pooled[kind] = dict(paired_interval(diffs), unit="(seed, session) pairs",
                            per_seed_mean=[r["paired"][f"trained/{kind}"]["vt_minus_v_mean"] for r in per_seed])
    results["pooled"] = pooled
    sessions = len(set(per_seed[0]["models"]["VT"]["trained"]["session_id"]))
    print(f"\npooled over {len(seeds)} seed(s) x {sessions} session(s) of the {args.split} split: VT lift − V lift")
    for kind, r in pooled.items():
        ci = "n/a" if r["low"] is None else f"[{r['low']:+.3f}, {r['high']:+.3f}]"
        print(f"  {kind:8s} mean {r['mean']:+.3f}, 95 % interval {ci} (n = {r['n']}); per seed "
              + ", ".join(f"{x:+.3f}" for x in r["per_seed_mean"]))

    out = Path(args.out) if args.out else work / "attention_lift.json"
    slim = json.loads(json.dumps({k: v for k, v in results.items() if k != "per_seed"}))
    slim["per_seed"] = [{"seed": r["seed"], "paired": r["paired"]} for r in results["per_seed"]]
    for mod in slim["models"].values():
        for stage in ("init", "trained"):
            for kind in ("last", "rollout"):
                mod[stage][kind].pop("per_frame", None)
            mod[stage].pop("session_id", None)
    write_json(out, slim, strict=False)
    print(f"results -> {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MPLBACKEND", "Agg")
    sys.exit(main())
