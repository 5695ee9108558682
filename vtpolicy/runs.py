"""Run directories of vtpolicy's training commands (``train-expert``, ``distill``): one set of rules.

A run directory holds its config (``CONFIG`` JSON) and whatever the command writes. A folder that is
not empty is refused unless the caller continues the run in it, or ``--overwrite`` replaces it -- and
``--overwrite`` only ever replaces a run of the same kind (a folder with that config file), never
other files. Encoder paths are pinned to a checkpoint when a run is created, so a later checkpoint of
the encoder's run cannot change it.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

from vtdata.jsonio import write_json

if TYPE_CHECKING:
    from vtmae.checkpoint import EncoderRef


def pin_encoder(encoder: str | None) -> EncoderRef | None:
    """A vtmae run or checkpoint -> the handle of its checkpoint (:func:`vtmae.checkpoint.open_encoder`:
    resolved, read and hashed once; a run's config records its ``path``); no encoder gives None."""
    if not encoder:
        return None
    from vtmae.checkpoint import open_encoder

    return open_encoder(encoder)


def start_run(out: Path, config_name: str, kind: str, overwrite: bool, error: type[Exception], busy: str) -> None:
    """Make ``out`` an empty run directory: a non-empty one is refused (``error(busy)``) unless
    ``overwrite`` and it holds a ``kind`` run (its ``config_name``), which is then removed."""
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise error(busy)
        if not (out / config_name).is_file():
            raise error(f"{out} is not empty and holds no {kind} run ({config_name}): --overwrite only replaces a run")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def write_config(out: Path, config_name: str, cfg) -> None:
    write_json(out / config_name, dataclasses.asdict(cfg), strict=False)
