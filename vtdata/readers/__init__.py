"""Reading recordings (MCAP, ROS1 bag v2.0, rosbag2 sqlite3/mcap) into typed records, robustly.

``find_sources`` lists recordings, ``open_source`` opens one by its magic bytes, ``Source.read`` streams
:class:`Record` objects of the roles asked for; damage (truncation, corrupt chunks, metadata that
disagrees with storage) is recovered where possible and reported in ``Source.stats``.
"""

from vtdata.readers.discover import find_sources, open_source
from vtdata.readers.records import CameraInfo, Image, Joints, Record, Tactile
from vtdata.readers.source import MAX_RECORD_BYTES, ReadStats, Source, SourceError, TopicScan

__all__ = [
    "MAX_RECORD_BYTES",
    "CameraInfo",
    "Image",
    "Joints",
    "ReadStats",
    "Record",
    "Source",
    "SourceError",
    "Tactile",
    "TopicScan",
    "find_sources",
    "open_source",
]
