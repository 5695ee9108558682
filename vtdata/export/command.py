"""``vtdata export STORE --format lerobot|mcap --out DIR``: a store written out in another format."""

from __future__ import annotations

import argparse

from vtdata.store.remote import store_arg

FORMATS = ("lerobot", "mcap")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write a store out as a LeRobot v3 dataset or as one MCAP per session",
                       description="Write a store out: --format lerobot, a LeRobot dataset v3.0 (one episode per "
                       "session; images as the stored JPEGs, or MP4 with --video; tactile, its 200 Hz window, joints "
                       "and actions as features; docs/interop.md says what carries over); --format mcap, one MCAP per "
                       "session (CompressedImage, tactile, joints, segmentation, session info) that Foxglove opens and "
                       "`vtdata ingest` reads back.")
    p.add_argument("store", type=store_arg, help="store folder or URL")
    p.add_argument("--format", choices=FORMATS, required=True, help="what to write")
    p.add_argument("--out", required=True, help="output folder (created; refused if it holds files)")
    p.add_argument("--session", action="append", default=None, metavar="ID",
                   help="only this session (repeatable; default: every session)")
    p.add_argument("--video", action="store_true", help="lerobot: the camera as MP4 video (see docs/interop.md "
                   "for the codec) instead of the stored JPEGs as image features")
    p.add_argument("--repo-id", default=None, help="lerobot: the dataset's repo id (default: vtdex/STORE_NAME)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vtdata.export.errors import ExportError, report

    def work() -> list[str]:
        if args.format == "lerobot":
            from vtdata.export.lerobot import export_lerobot

            return export_lerobot(args.store, args.out, sessions=args.session, video=args.video, repo_id=args.repo_id)
        if args.video:
            raise ExportError("--video: only with --format lerobot (an MCAP export keeps the stored JPEGs)")
        from vtdata.export.mcap import export_mcap

        return export_mcap(args.store, args.out, sessions=args.session)

    return report("vtdata export", work)
