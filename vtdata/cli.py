"""``vtdata``: recordings in, sharded stores out. Each subcommand lives beside the code it drives."""

from __future__ import annotations

import argparse
import sys

from vtdata import info as info_command
from vtdata import view as view_command
from vtdata.edge import run_edge
from vtdata.export import command as export_command
from vtdata.export import lerobot_import as lerobot_import_command
from vtdata.importers import vtdexmanip as vtdexmanip_command
from vtdata.ingest import command as ingest_command
from vtdata.readers import probe as probe_command
from vtdata.readers import profile_init as profile_command
from vtdata.store import validate as validate_command
from vtdata.synth import command as synth_command
from vtdata.upkeep import command as upkeep_command

COMMANDS = [synth_command, probe_command, profile_command, ingest_command, vtdexmanip_command, validate_command, info_command,
            upkeep_command, export_command, lerobot_import_command, view_command]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vtdata",
        description="vtdex data tools: synthesise, ingest and inspect visual-tactile glove recordings.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_edge("vtdata", args.command, lambda: args.func(args))


if __name__ == "__main__":
    sys.exit(main())
