"""``vtdata rm``, ``vtdata merge``, ``vtdata resplit``, ``vtdata migrate``: the store upkeep commands
(:mod:`vtdata.upkeep.ops` does the work). Exit 0 when done (or nothing to do), 1 when refused (one line;
nothing written)."""

from __future__ import annotations

import argparse
import sys

from vtdata.ingest.options import shard_bytes_of
from vtdata.store.lock import StoreLocked
from vtdata.store.manifest import ManifestError
from vtdata.store.remote import RemoteError, store_arg
from vtdata.store.split import SPLIT_BY
from vtdata.store.writer import StoreMismatch
from vtdata.upkeep.ops import UpkeepError, merge_stores, migrate, remove_sessions, resplit
from vtdata.upkeep.where import WhereError

_ATOMIC = ("Atomic: the store holds its old or its new content whatever happens (a kill -9 included), and the "
           "files holding no changed session keep their bytes. Takes the store's writer lock (refused while "
           "another run writes it). Works on s3:// stores.")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dry-run", action="store_true", help="say what would change, write nothing")
    p.add_argument("--shard-mb", type=float, default=256.0,
                   help="target size of the shards written again, in MB (default 256)")


def _split_options(p: argparse.ArgumentParser, required: bool) -> None:
    p.add_argument("--val-fraction", type=float, required=required, default=None if required else 0.2,
                   help="fraction of sessions (or tasks, subjects) in the val split" + ("" if required else " (default 0.2)"))
    p.add_argument("--split-seed", type=int, default=0, help="seed of the split's hash (default 0)")
    p.add_argument("--by", choices=SPLIT_BY, default="session",
                   help="what stays together in one split: a session (default), all sessions of a task, of a subject")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rm", help="remove sessions from a store",
                       description="Take sessions out of a store: their rows, samples and manifest entries; the "
                       "shards and table parts that held them are written again with the sessions they also hold. "
                       + _ATOMIC)
    p.add_argument("store", type=store_arg, help="store folder or URL")
    p.add_argument("sessions", nargs="*", metavar="SESSION", help="session ids to remove (`vtdata info` lists them)")
    p.add_argument("--where", help="also remove the sessions this filter matches, a comparison over the sessions "
                   "table's columns: \"task == 'lever'\", \"duration_s < 2 and subject == 's03'\", \"task in ('a', 'b')\"")
    _common(p)
    p.set_defaults(func=_run(lambda a: remove_sessions(a.store, a.sessions, a.where, a.dry_run, shard_bytes_of(a.shard_mb))))

    p = sub.add_parser("merge", help="merge stores into one",
                       description="Write the sessions of several stores into one (--out: a new store, or an "
                       "existing one they are added to). Stores of one layout and image size only; each session once "
                       "(by id, the first store's). Splits are kept, or drawn anew with --resplit. " + _ATOMIC)
    p.add_argument("stores", nargs="+", type=store_arg, metavar="STORE", help="stores to merge, in order")
    p.add_argument("--out", type=store_arg, required=True, help="the merged store (folder or URL)")
    p.add_argument("--resplit", action="store_true", help="draw a new train/val split of the merged sessions "
                   "(--val-fraction, --split-seed, --by); only into a new store")
    _split_options(p, required=False)
    _common(p)
    p.set_defaults(func=_run(lambda a: merge_stores(
        a.stores, a.out, {"val_fraction": a.val_fraction, "split_seed": a.split_seed, "by": a.by} if a.resplit else None,
        a.dry_run, shard_bytes_of(a.shard_mb))))

    p = sub.add_parser("resplit", help="draw a new train/val split of a store",
                       description="A new train/val split by session (or whole tasks or subjects, --by), drawn by a "
                       "seeded hash and recorded in the manifest (`split`); sessions that change split move to that "
                       "split's shards, so loaders and `vtmae train` follow it. " + _ATOMIC)
    p.add_argument("store", type=store_arg, help="store folder or URL")
    _split_options(p, required=True)
    _common(p)
    p.set_defaults(func=_run(lambda a: resplit(a.store, a.val_fraction, a.split_seed, a.by, a.dry_run,
                                               shard_bytes_of(a.shard_mb))))

    p = sub.add_parser("migrate", help="rewrite a store of an earlier schema version at the current one",
                       description="Rewrite a store of an earlier schema version at this vtdex's (every table part "
                       "and shard, the values as stored, columns added since as null), in place or into --out. A "
                       "store at the current version is left as it is. " + _ATOMIC)
    p.add_argument("store", type=store_arg, help="store folder or URL")
    p.add_argument("--out", type=store_arg, help="write the migrated store here instead (a new store)")
    _common(p)
    p.set_defaults(func=_run(lambda a: migrate(a.store, a.out, a.dry_run, shard_bytes_of(a.shard_mb))))


def _run(op):
    def run(args: argparse.Namespace) -> int:
        try:
            report = op(args)
        except (UpkeepError, WhereError, StoreLocked, StoreMismatch, ManifestError, RemoteError, KeyError) as exc:
            text = exc.args[0] if isinstance(exc, KeyError) else str(exc)
            print(f"vtdata {args.command}: {text}", file=sys.stderr)
            return 1
        for line in report.lines():
            print(line)
        return 0

    return run
