"""Finding recordings in files and folders, and opening one by its content (:mod:`~vtdata.readers.sniff`)."""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

from vtdata.readers.sniff import STORAGE_SUFFIXES, sniff
from vtdata.readers.source import Source, SourceError


def _split_name(dirpath: Path, name: str) -> bool:
    """rosbag2's storage naming: ``<bag folder>_<n>.<ext>``."""
    return re.fullmatch(re.escape(dirpath.name) + r"_\d+\.(db3|mcap)(\.zstd)?", name) is not None


def _is_storage(name: str) -> bool:
    return name.endswith(STORAGE_SUFFIXES)


def is_bag_dir(path: Path) -> bool:
    """A rosbag2 folder: it has metadata.yaml, or storage files named like rosbag2's splits."""
    if not path.is_dir():
        return False
    if (path / "metadata.yaml").is_file():
        return True
    try:
        names = os.listdir(path)
    except OSError:
        return False
    return any(_split_name(path, n) for n in names)


def find_sources(paths: Sequence[str | Path]) -> list[Path]:
    """Recordings under ``paths``: *.mcap, *.bag and rosbag2 folders, sorted and deduplicated.

    A folder with metadata.yaml (or storage files named ``<folder>_<n>.db3|mcap``) is one rosbag2 source;
    its storage files are not sources of their own. Other *.db3 files are single-file rosbag2 sources,
    other *.mcap files MCAP sources.
    """
    found: set[Path] = set()
    for raw in paths:
        path = Path(raw)
        if not path.exists():
            raise SourceError(f"{path}: does not exist (expected a recording file or a folder of recordings)")
        path = path.resolve()
        if path.is_file():
            parent = path.parent
            found.add(parent if _is_storage(path.name) and is_bag_dir(parent) else path)
            continue
        if is_bag_dir(path):
            found.add(path)
            continue
        for dirpath, dirnames, filenames in os.walk(path):
            here = Path(dirpath)
            keep = []
            for d in sorted(dirnames):
                sub = here / d
                if is_bag_dir(sub):
                    found.add(sub)
                else:
                    keep.append(d)
            dirnames[:] = keep
            for name in filenames:
                if name.endswith((".mcap", ".bag", ".db3")):
                    found.add(here / name)
    return sorted(found, key=str)


def open_source(path: str | Path) -> Source:
    """Open one recording (file or rosbag2 folder) by its content, not its name."""
    from vtdata.readers.mcap_reader import McapSource
    from vtdata.readers.rosbags_reader import Ros1Source, Rosbag2Source

    path = Path(path)
    if not path.exists():
        raise SourceError(f"{path}: does not exist")
    if path.is_dir():
        if is_bag_dir(path) or any(_is_storage(n) for n in os.listdir(path)):
            return Rosbag2Source(path)
        raise SourceError(f"{path}: is a directory without metadata.yaml or rosbag2 storage files (*.db3, *.mcap); expected a recording")
    kind = sniff(path)
    if kind == "mcap":
        return McapSource(path)
    if kind == "ros1":
        return Ros1Source(path)
    if kind == "sqlite3":
        return Rosbag2Source(path)
    raise SourceError(f"{path}: is a zstd-compressed file; open the rosbag2 folder that holds it (with its metadata.yaml)")
