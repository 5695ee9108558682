"""``vtmae``: pretrain the visual-tactile fusion MAE, encode frames to h_IPL, draw reconstructions and
IPL attention maps.

Nothing heavy at the top of this module: the loader's worker processes import the main module as they
start (forkserver), and ``vtmae.model`` brings timm, torchvision and torch._dynamo (~5 s a worker)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import types
import typing

MODEL_FLAGS = {  # flag -> (MAEConfig field, type, help)
    "--image-size": ("image_size", int, "input size in pixels (square)"),
    "--patch-size": ("patch_size", int, "patch size in pixels"),
    "--embed-dim": ("embed_dim", int, "encoder width"),
    "--depth": ("depth", int, "encoder blocks"),
    "--num-heads": ("num_heads", int, "encoder attention heads"),
    "--decoder-dim": ("decoder_embed_dim", int, "decoder width"),
    "--decoder-depth": ("decoder_depth", int, "decoder blocks"),
    "--decoder-heads": ("decoder_num_heads", int, "decoder attention heads"),
    "--mask-ratio-image": ("mask_ratio_image", float, "fraction of image patches masked (paper: 0.75)"),
    "--mask-ratio-tactile": ("mask_ratio_tactile", float, "fraction of tactile tokens masked (paper: 0.5)"),
    "--lambda-v": ("lambda_v", float, "image loss weight"),
    "--lambda-c": ("lambda_c", float, "tactile loss weight (paper: 10)"),
}


def add_config_options(p, cls) -> None:
    """One argparse option per dataclass field that has a ``help`` (``vtmae.train._opt``): flag, type,
    default and help come from the field, so each default is stated once (in the dataclass)."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if "help" not in f.metadata:
            continue
        cli = dict(f.metadata)
        text, flag = cli.pop("help"), cli.pop("flag", "--" + f.name.replace("_", "-"))
        if isinstance(f.default, bool):  # a switch that flips the default
            p.add_argument(flag, dest=f.name, action="store_false" if f.default else "store_true", help=text)
            continue
        typ = hints[f.name]
        if typing.get_origin(typ) in (typing.Union, types.UnionType):  # X | None: an X option
            typ = next(t for t in typing.get_args(typ) if t is not type(None))
        if typing.get_origin(typ) is list:
            cli.setdefault("nargs", "+")
            typ = typing.get_args(typ)[0]
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if not required and f.default is not None:
            text += " (default: %(default)s)"
        p.add_argument(flag, type=typ, required=required, default=None if required else f.default, help=text,
                       **cli)


def _train_parser(sub) -> None:
    from vtmae.train import TrainConfig

    p = sub.add_parser("train", help="pretrain the MAE on store shards (DDP under torchrun)",
                       description="Pretrain the fusion MAE on the train split of one or more stores; validation "
                                   "loss on the val split every epoch. Writes RUN/metrics.csv (and TensorBoard "
                                   "events when tensorboard is installed), RUN/checkpoints/step_*/ (safetensors "
                                   "+ JSON) and RUN/latest.json. A RUN that holds a run is refused: --resume "
                                   "continues it, --overwrite replaces it. Progress: a bar on a terminal, a line "
                                   "per epoch otherwise (or with --no-progress). Multi-GPU / multi-node: "
                                   "`torchrun --nproc-per-node N -m vtmae.cli train ...`.")
    add_config_options(p, TrainConfig)
    from vtmae.model import MODALITIES, MAEConfig

    m = p.add_argument_group("model", "MAEConfig settings over the preset (sizes default to the preset's)")
    default = {f.name: f.default for f in dataclasses.fields(MAEConfig)}
    m.add_argument("--modalities", default=None, choices=MODALITIES,
                   help=f"VT fusion, V or T ablations (default: {default['modalities']})")
    for flag, (_, typ, text) in MODEL_FLAGS.items():
        m.add_argument(flag, type=typ, default=None, help=text)
    m.add_argument("--tactile-loss", choices=("mse", "bce"), default=None,
                   help=f"tactile loss (default: {default['tactile_loss']})")
    m.add_argument("--loss-on", choices=("masked", "all"), default=None,
                   help=f"loss on masked tokens only or all (default: {default['loss_on']})")
    m.add_argument("--no-norm-pix-loss", action="store_true", help="raw pixels as the image target")


USER_ERRORS = (ValueError, FileNotFoundError, KeyError)
"""What encode, reconstruct, attention and probe report in one line (bad paths, stores, sessions, splits)."""


def fail(command: str, error: Exception | str) -> int:
    """One line on stderr, ``vtmae COMMAND: ...``; exit status 2."""
    msg = error.args[0] if isinstance(error, KeyError) and error.args else str(error)
    print(f"vtmae {command}: {' '.join(str(msg).split())}", file=sys.stderr)
    return 2


def _run_train(args) -> int:
    from vtdata.dataset import StoreError
    from vtdata.store.manifest import ManifestError
    from vtdata.store.remote import RemoteError
    from vtmae.checkpoint import CheckpointError
    from vtmae.train import NonFiniteLoss, SetupError, TrainConfig, cleanup_distributed, train

    model = {field: getattr(args, flag[2:].replace("-", "_")) for flag, (field, _, _) in MODEL_FLAGS.items()}
    model.update(modalities=args.modalities, tactile_loss=args.tactile_loss, loss_on=args.loss_on)
    if args.no_norm_pix_loss:
        model["norm_pix_loss"] = False
    model = {k: v for k, v in model.items() if v is not None}
    options = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig) if "help" in f.metadata}
    if options["resume"] == "":  # bare --resume: the run directory's latest checkpoint
        options["resume"] = args.out
    tc = TrainConfig(**options, model=model)
    try:
        summary = train(tc)
    except NonFiniteLoss as exc:
        print(f"vtmae train: {exc}", file=sys.stderr)
        return 3
    except (SetupError, StoreError, ManifestError, CheckpointError, RemoteError) as exc:
        return fail("train", exc)
    finally:
        cleanup_distributed()
    from vtmae.engine_pretrain import tactile_summary, tactile_verdict

    first, last = summary["val_first"], summary["val_last"]
    if first and last:
        print(f"val loss {first['loss']:.4f} -> {last['loss']:.4f}{tactile_summary(last)}")
        if verdict := tactile_verdict(last):
            print(verdict)
    print(f"{summary['steps']} steps; checkpoint {summary['checkpoint']}")
    return 0


def _attention_parser(sub) -> None:
    p = sub.add_parser("attention", help="where the IPL token looks: attention maps, overlays, video, npz",
                       description="The IPL token's attention over the image patches (renormalised over image "
                                   "tokens) and its share on the tactile tokens, per frame, with nothing masked. "
                                   "Writes OUT/attention.npz (maps on the patch grid, timestamps, sessions), "
                                   "OUT/summary.json (tactile share; hand/object attention lift where the store "
                                   "has masks, contact vs no-contact frames) and per session OUT/SESSION/: "
                                   "overlay_*.png (frame size), frame_*.png (overlay + pads), grid.png and, with "
                                   "--video, attention.mp4.")
    p.add_argument("--checkpoint", required=True, help="a run directory (its latest checkpoint) or a checkpoint")
    p.add_argument("--data", nargs="+", required=True, metavar="STORE")
    p.add_argument("--out", required=True, metavar="DIR")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--session", nargs="+", default=None, metavar="ID", help="session id(s)")
    which.add_argument("--split", default=None, help="train or val (default: val, falling back to every frame)")
    p.add_argument("--layer", default="last",
                   help="last (default), all (one map per block), or a block index")
    p.add_argument("--heads", choices=("mean", "each"), default="mean", help="average the heads or one map each")
    p.add_argument("--rollout", action="store_true", help="attention rollout through the blocks (heads averaged)")
    p.add_argument("--video", action="store_true", help="also an MP4 per session (OpenCV mp4v)")
    p.add_argument("--stride", type=int, default=1, help="every N-th frame")
    p.add_argument("--grid-frames", type=int, default=12, help="evenly spaced frames in each session's grid.png")
    p.add_argument("--zoom", type=int, default=None, help="integer zoom of the overlays in frame_*.png "
                                                          "(default: to about 192 px)")
    p.add_argument("--no-frame-pngs", action="store_true", help="skip the per-frame PNGs (grid, video, npz only)")
    p.add_argument("--batch-size", type=int, default=64, help="frames per forward pass (default: 64)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N (default: cpu)")


def _run_attention(args) -> int:
    from vtmae.attention import attention_command

    layer = args.layer
    if layer not in ("last", "all"):
        try:
            layer = int(layer)
        except ValueError:
            return fail("attention", f"--layer {layer!r}: expected last, all or a block index")
    if args.rollout and args.heads == "each":
        return fail("attention", "--rollout averages the heads; use it with --heads mean")
    split = args.split if args.split or args.session else "val"
    try:
        summary = attention_command(args.checkpoint, args.data, args.out, sessions=args.session, split=split,
                                    layer=layer, heads=args.heads, rollout=args.rollout, video=args.video,
                                    stride=args.stride, grid_frames=args.grid_frames, zoom=args.zoom,
                                    batch_size=args.batch_size, device=args.device,
                                    frame_pngs=not args.no_frame_pngs)
    except USER_ERRORS as exc:
        return fail("attention", exc)
    s = summary["summary"]["all"]
    lift = s["all"]["mean"]
    share = s["tactile_share"]["all"]["mean"]
    print(f"{summary['frames']} frames of {len(summary['written']['sessions'])} session(s) -> {args.out}; "
          f"tactile share {share:.3f}" + (f", hand/object lift {lift:.2f}" if lift is not None else ""))
    return 0


PROBE_HELP = """\
Linear probes on frozen h_IPL: does the representation encode contact (when and where) and the task?
One logistic regression per pad (h_IPL -> that pad's binary contact) and one for the task id, fitted on
the train split's sessions and scored on the val split's: AUROC and F1 per pad and their mean, task
accuracy and macro F1. Writes OUT/probe.json, OUT/probe_pads.csv and OUT/probe.png.

Probing contact from a model fed the tactile is trivial. The comparison that counts: a VT model with
--drop tactile (its tactile tokens left out: the image alone through the fusion encoder) against a V
model of equal budget -- did visual-tactile pretraining make the image representation contact-aware?
"""


def _probe_parser(sub) -> None:
    import argparse as ap

    p = sub.add_parser("probe", help="linear probes of contact per pad and of the task from frozen h_IPL",
                       description=PROBE_HELP, formatter_class=ap.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="a run directory (its latest checkpoint) or a checkpoint")
    p.add_argument("--data", nargs="+", required=True, metavar="STORE")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--drop", nargs="*", default=[], choices=("tactile", "image"),
                   help="modalities whose tokens are left out when encoding (e.g. --drop tactile)")
    p.add_argument("--train-split", default="train", help="the split the probes are fitted on (default: train)")
    p.add_argument("--val-split", default="val", help="the split they are scored on (default: val)")
    p.add_argument("--max-frames", type=int, default=None, help="a seeded subsample of frames per split")
    p.add_argument("--seed", type=int, default=0, help="subsample and probes (default: 0)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N (default: cpu)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar: a line every ~10 s instead (also when stderr is not a terminal)")


def _run_probe(args) -> int:
    from vtmae.probe import run_probe

    try:
        r = run_probe(args.checkpoint, args.data, args.out, tuple(args.drop), args.train_split, args.val_split,
                      args.max_frames, args.seed, args.device, progress=not args.no_progress)
    except USER_ERRORS as exc:
        return fail("probe", exc)
    c, t = r["contact"], r["task"]
    fmt = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
    print(f"{r['modalities']}{' --drop ' + ' '.join(r['drop']) if r['drop'] else ''}: contact mean AUROC "
          f"{fmt(c['mean_auroc'])}, mean F1 {fmt(c['mean_f1'])} over {c['pads_scored']} pads; any-contact AUROC "
          f"{fmt(c['any_contact']['auroc'])}; task accuracy {fmt(t['accuracy'])} (majority {fmt(t['majority_accuracy'])}) "
          f"on {r['val_frames']} frames of {r['val_sessions']} val sessions -> {args.out}")
    return 0


HEADROOM_HELP = """\
How well contact can be read from the pixels at all, on held-out sessions: a small CNN trained with full
contact labels on the train split, scored on the val split, in three variants of the same network and
budget -- pixels (the image alone), pads (a random half of the pads alone), pixels+pads -- all scored on
the same hidden half of the val pads (mean AUROC per pad, any-contact AUROC). Pixels near 1.0 leave no
headroom: a V model can read contact as well as a VT one. Writes OUT/headroom.json.
"""


def _headroom_parser(sub) -> None:
    import argparse as ap

    from vtmae.headroom import VARIANTS

    p = sub.add_parser("headroom", help="how well contact can be read from the pixels (a supervised CNN) vs given pads",
                       description=HEADROOM_HELP, formatter_class=ap.RawDescriptionHelpFormatter)
    p.add_argument("--data", nargs="+", required=True, metavar="STORE")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--image-size", type=int, default=64, help="image side fed to the CNN (default: 64)")
    p.add_argument("--epochs", type=int, default=6, help="passes over the train frames (default: 6)")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS, help="default: all three")
    p.add_argument("--seed", type=int, default=0, help="initialisation, batches, pad masks (default: 0)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar: a line every ~10 s instead (also when stderr is not a terminal)")


def _run_headroom(args) -> int:
    from vtmae.headroom import run_headroom

    try:
        r = run_headroom(args.data, args.out, args.image_size, args.epochs, args.seed, tuple(args.variants),
                         progress=not args.no_progress)
    except USER_ERRORS as exc:
        return fail("headroom", exc)
    fmt = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
    for name, v in r["variants"].items():
        print(f"{name:>12}: contact mean AUROC {fmt(v['mean_auroc'])} over {v['pads_scored']} pads, any-contact "
              f"AUROC {fmt(v['any_contact_auroc'])} ({v['cpu_s']:.0f} CPU s)")
    print(f"on the hidden half of the pads of {r['val_frames']} val frames (worlds: {', '.join(r['worlds']) or 'none recorded'}) "
          f"-> {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vtmae", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _train_parser(sub)

    p = sub.add_parser("encode", help="h_IPL of every frame to Parquet",
                       description="Encode every frame (image + tactile, nothing masked) to h_IPL. Output columns: "
                                   "session_id, frame_index, timestamp_ns, split, task_id, h_ipl (float32[D]).")
    p.add_argument("--checkpoint", required=True, help="a run directory (its latest checkpoint) or a checkpoint")
    p.add_argument("--data", nargs="+", required=True, metavar="STORE")
    p.add_argument("--out", required=True, metavar="FILE.parquet")
    p.add_argument("--split", default=None, help="train or val (default: every frame)")
    p.add_argument("--batch-size", type=int, default=64, help="frames per forward pass (default: 64)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N (default: cpu)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar: a line every ~10 s instead (also when stderr is not a terminal)")

    p = sub.add_parser("reconstruct", help="the MAE figure: original, masked, reconstruction, tactile pads (PNG)",
                       description="Draw original / masked / reconstruction images and the tactile pads observed, "
                                   "masked and predicted, for a few frames, to OUT/reconstruction.png.")
    p.add_argument("--checkpoint", required=True, help="a run directory (its latest checkpoint) or a checkpoint")
    p.add_argument("--data", nargs="+", required=True, metavar="STORE")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--frames", type=int, default=6, help="rows in the figure (default: 6)")
    p.add_argument("--split", default="val", help="split to draw frames from (default: val, falling back to "
                                                   "every frame)")
    p.add_argument("--seed", type=int, default=0, help="frame choice and masks (default: 0)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N (default: cpu)")

    _attention_parser(sub)
    _probe_parser(sub)
    _headroom_parser(sub)

    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from vtdata.edge import run_edge

    return run_edge("vtmae", args.command, lambda: _dispatch(args))


def _dispatch(args) -> int:
    if args.command == "attention":
        return _run_attention(args)
    if args.command == "probe":
        return _run_probe(args)
    if args.command == "headroom":
        return _run_headroom(args)
    if args.command == "train":
        return _run_train(args)
    if args.command == "encode":
        from vtmae.encode import encode_store

        try:
            n = encode_store(args.checkpoint, args.data, args.out, args.split, args.batch_size, args.device,
                             progress=not args.no_progress)
        except USER_ERRORS as exc:
            return fail("encode", exc)
        print(f"{n} frames -> {args.out}")
        return 0
    from vtmae.reconstruct import reconstruct

    try:
        path = reconstruct(args.checkpoint, args.data, args.out, args.frames, args.split, args.seed, args.device)
    except USER_ERRORS as exc:
        return fail("reconstruct", exc)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
