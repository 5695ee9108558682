"""Finding recordings in files and folders, and opening one by its content (:mod:`~vtdata.readers.sniff`)."""

from __future__ import annotations

import os
import re
import stat
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from vtdata.readers.sniff import STORAGE_SUFFIXES, sniff
from vtdata.readers.source import Source, SourceError


def _split_name(dirpath: Path, name: str) -> bool:
    """rosbag2's storage naming: ``<bag folder>_<n>.<ext>``."""
    return re.fullmatch(re.escape(dirpath.name) + r"_\d+\.(db3|mcap)(\.zstd)?", name) is not None


def _is_storage(name: str) -> bool:
    return name.endswith(STORAGE_SUFFIXES)


_SPLIT = re.compile(r"(.+)_(\d+)\.(db3|mcap)(\.zstd)?")


def _one_bag(names: Sequence[str]) -> bool:
    """Storage files that are one rosbag2 recording whatever their folder is called (renamed, or its
    metadata.yaml lost): all of one name, and either file-compressed (``*.db3.zstd``, ``*.mcap.zstd``: never
    a recording alone) or two or more sqlite3 splits ``<name>_<n>.db3``. Plain MCAP files stay recordings of
    their own (``take_0.mcap``, ``take_1.mcap`` may well be separate takes)."""
    storage = [n for n in names if _is_storage(n)]
    parsed = [_SPLIT.fullmatch(n) for n in storage]
    stems = {m.group(1) if m else n.split(".", 1)[0] for n, m in zip(storage, parsed, strict=True)}
    if len(stems) != 1:
        return False
    return any(n.endswith(".zstd") for n in storage) or (
        len(storage) > 1 and all(m is not None and m.group(3) == "db3" and not m.group(4) for m in parsed))


def is_bag_dir(path: Path) -> bool:
    """A rosbag2 folder: it has metadata.yaml, storage files named like rosbag2's splits, or storage files
    that can only be one bag (:func:`_one_bag`)."""
    try:  # a folder we may not enter is no bag here: listing it fails and is reported by the walk
        if not path.is_dir():
            return False
        if (path / "metadata.yaml").is_file():
            return True
        names = os.listdir(path)
    except OSError:
        return False
    return any(_split_name(path, n) for n in names) or _one_bag(names)


EXPECTED = "expected a recording file or a folder of recordings"
_SPECIAL = ((stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
            (stat.S_ISBLK, "a block device"))
_NAMES = (".mcap", ".bag", ".db3")


def refusal(path: Path) -> str | None:
    """Why ``path`` cannot be a recording (one line naming it and what was expected), found by
    ``os.stat`` alone -- nothing is opened, so a FIFO cannot block the run; None for a regular file or
    a folder."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        if os.path.islink(path):
            try:
                target = os.readlink(path)
            except OSError:
                target = "?"
            return f"{path}: is a symbolic link to {target}, which does not exist ({EXPECTED})"
        return f"{path}: does not exist ({EXPECTED})"
    except OSError as exc:
        return f"{path}: cannot be read ({exc.strerror or exc}; {EXPECTED})"
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode):
        return None
    kind = next((name for test, name in _SPECIAL if test(mode)), "not a regular file")
    return f"{path}: is {kind}, not a regular file: not opened ({EXPECTED})"


@dataclass(frozen=True)
class Refused:
    """A path that cannot be a recording: ``why`` names it (see :func:`refusal`). ``given``: named by
    the caller, not found in a folder."""

    path: Path
    why: str
    given: bool


@dataclass
class Found:
    """What :func:`survey` found under the paths it was given."""

    sources: list[Path] = field(default_factory=list)  # recordings, sorted and deduplicated
    refused: list[Refused] = field(default_factory=list)  # named paths and folder entries that cannot be one
    empty: list[Path] = field(default_factory=list)  # folders given that hold no recording

    @property
    def candidates(self) -> list[Path]:
        """The recordings and the refused paths, sorted: opening a refused one fails with its ``why``."""
        return sorted({*self.sources, *(r.path for r in self.refused)}, key=str)

    def mistakes(self) -> list[str]:
        """One line each when nothing can be read at all (every path given refused, or folders without
        recordings): a mistake about the whole run. Empty when there is something to read (then a refused
        path fails as one recording, and the others go on)."""
        if self.sources or any(not r.given for r in self.refused):
            return []
        lines = [r.why for r in self.refused]
        if self.empty:
            lines.append(f"no recordings (*.mcap, *.bag, rosbag2 folders) in {', '.join(map(str, self.empty))}")
        return lines


def survey(paths: Sequence[str | Path]) -> Found:
    """Recordings under ``paths`` (as :func:`find_sources`), and the paths that cannot be one -- never
    raises: a missing path, a dangling symbolic link, a FIFO, socket or device (named or found in a folder),
    a folder that cannot be listed are each :class:`Refused`, and a folder given without recordings is
    listed in ``empty``. Only regular files and folders are sources; nothing is opened here."""
    found: set[Path] = set()
    refused: dict[Path, Refused] = {}
    empty: list[Path] = []
    for raw in paths:
        path = Path(raw)
        why = refusal(path)
        if why is not None:
            refused.setdefault(path.absolute(), Refused(path.absolute(), why, True))
            continue
        path = path.resolve()
        if path.is_file():
            parent = path.parent
            found.add(parent if _is_storage(path.name) and is_bag_dir(parent) else path)
            continue
        if is_bag_dir(path):
            found.add(path)
            continue
        before = len(found) + len(refused)
        _walk(path, found, refused)
        if len(found) + len(refused) == before and not _holds_any(path, found, refused):
            empty.append(Path(raw))
    return Found(sorted(found, key=str), sorted(refused.values(), key=lambda r: str(r.path)), empty)


def _walk(path: Path, found: set[Path], refused: dict[Path, Refused]) -> None:
    def unreadable(exc: OSError) -> None:
        where = Path(exc.filename or path)
        refused.setdefault(where, Refused(where, f"{where}: cannot be listed ({exc.strerror or exc}; expected a "
                                                 "readable folder of recordings)", False))

    for dirpath, dirnames, filenames in os.walk(path, onerror=unreadable):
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
            if name.endswith(_NAMES):
                entry = here / name
                why = refusal(entry)
                if why is None:
                    found.add(entry)
                else:
                    refused.setdefault(entry, Refused(entry, why, False))


def _holds_any(folder: Path, found: set[Path], refused: dict[Path, Refused]) -> bool:
    """Whether anything found so far lies in ``folder`` (given twice, or inside a folder given before)."""
    return any(p == folder or folder in p.parents for p in (*found, *refused))


def find_sources(paths: Sequence[str | Path]) -> list[Path]:
    """Recordings under ``paths``: *.mcap, *.bag and rosbag2 folders, sorted and deduplicated.

    A folder with metadata.yaml (or storage files named ``<folder>_<n>.db3|mcap``, or, whatever the folder is
    called, zstd-compressed storage files or sqlite3 splits ``<name>_<n>.db3`` of one name) is one rosbag2
    source; its storage files are not sources of their own. Other *.db3 files are single-file rosbag2 sources,
    other *.mcap files MCAP sources. A path given that is not a regular file or a folder (missing, a
    dangling symbolic link, a FIFO...) raises :class:`SourceError`; such an entry found in a folder is
    listed, and :func:`open_source` refuses it with one line (:func:`survey` tells them apart).
    """
    found = survey(paths)
    for r in found.refused:
        if r.given:
            raise SourceError(r.why)
    return found.candidates


def open_source(path: str | Path) -> Source:
    """Open one recording (file or rosbag2 folder) by its content, not its name."""
    from vtdata.readers.mcap_reader import McapSource
    from vtdata.readers.ros1_reader import Ros1Source
    from vtdata.readers.rosbags_reader import Rosbag2Source

    path = Path(path)
    why = refusal(path)  # os.stat only: a FIFO or device is refused without being opened
    if why is not None:
        raise SourceError(why)
    if path.is_dir():
        try:
            names = os.listdir(path)
        except OSError as exc:
            raise SourceError(f"{path}: cannot be listed ({exc.strerror or exc}; expected a readable folder of "
                              "recordings)") from None
        if is_bag_dir(path) or any(_is_storage(n) for n in names):
            return Rosbag2Source(path)
        raise SourceError(f"{path}: is a directory without metadata.yaml or rosbag2 storage files (*.db3, *.mcap); expected a recording")
    kind = sniff(path)
    if kind == "mcap":
        return McapSource(path)
    if kind == "ros1":
        return Ros1Source(path)
    if kind == "sqlite3":
        return Rosbag2Source(path)
    raise SourceError(f"{path}: is a zstd-compressed file; open the rosbag2 folder that holds it")
