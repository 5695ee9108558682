"""Telling recording formats apart by their magic bytes, and rosbag2's storage file suffixes.

Suffixes lie (a text file named ``.mcap``, a folder named ``x.bag``); the first bytes do not. Its own
module because both :mod:`~vtdata.readers.discover` (which opens sources) and the rosbag2 reader (which
opens each storage file) need it.
"""

from __future__ import annotations

from pathlib import Path

from vtdata.readers.source import SourceError

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROS1_MAGIC = b"#ROSBAG V2.0\n"
SQLITE_MAGIC = b"SQLite format 3\0"
ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"

STORAGE_SUFFIXES = (".db3", ".mcap", ".db3.zstd", ".mcap.zstd")


def sniff(path: Path) -> str:
    """'mcap' | 'ros1' | 'sqlite3' | 'zstd' for a readable file; SourceError otherwise."""
    path = Path(path)
    if path.is_dir():
        raise SourceError(f"{path}: is a directory, expected a recording file (MCAP, ROS1 bag) or a rosbag2 folder")
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError as exc:
        raise SourceError(f"{path}: cannot be read ({exc.strerror or exc})") from exc
    if not head:
        raise SourceError(f"{path}: is empty (0 bytes), expected a recording")
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(ROS1_MAGIC):
        return "ros1"
    if head.startswith(SQLITE_MAGIC):
        return "sqlite3"
    if head.startswith(ZSTD_MAGIC):
        return "zstd"
    if head.startswith(b"#ROSBAG V"):
        raise SourceError(f"{path}: ROS1 bag format {head[9:12].decode(errors='replace')!r} is not supported, expected bag format 2.0")
    for magic, name in ((MCAP_MAGIC, "MCAP"), (ROS1_MAGIC, "ROS1 bag")):
        if magic.startswith(head):
            raise SourceError(f"{path}: truncated to {len(head)} bytes, only part of the {name} magic")
    raise SourceError(
        f"{path}: not a recording (starts with {head!r}); expected MCAP ({MCAP_MAGIC!r}), a ROS1 bag "
        f"({ROS1_MAGIC!r}) or a rosbag2 folder"
    )
