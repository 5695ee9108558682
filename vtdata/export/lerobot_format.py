"""The LeRobot dataset v3.0 layout, as ``vtdata export --format lerobot`` writes it and ``vtdata
import-lerobot`` reads it: file names, the features of ``meta/info.json``, the statistics of
``meta/stats.json`` and the Arrow types of the data files.

Written by hand, not with LeRobot's own writer: LeRobot pins an older torch than vtdex and brings a
robot stack with it; the format itself is a few Parquet and JSON files. LeRobot's own reader checks it
(``tests/test_export_lerobot.py`` runs ``lerobot.datasets.LeRobotDataset`` in a virtual environment of
its own). What LeRobot calls a feature is a column of the data files (or an MP4 per camera): ``dtype``,
``shape`` and ``names``, with ``image`` columns holding ``{bytes, path}`` structs (the encoded picture).
"""

from __future__ import annotations

import warnings

import numpy as np
import pyarrow as pa

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's default)
DATA_FILE_MB = 100  # a data file is closed at an episode boundary past this size (LeRobot's default)
INFO = "meta/info.json"
STATS = "meta/stats.json"
TASKS = "meta/tasks.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
IMAGE_KEY = "observation.image"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
VIDEO_CODEC = "mpeg4"  # MPEG-4 Part 2 in MP4 (OpenCV's mp4v), which FFmpeg-based decoders read (pyav, torchcodec)

DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def chunk_file(n: int) -> dict[str, int]:
    """The chunk and file index of the ``n``-th file of a kind (LeRobot's ``chunks_size`` files a chunk)."""
    return {"chunk_index": n // CHUNKS_SIZE, "file_index": n % CHUNKS_SIZE}


def arrow_type(feature: dict) -> pa.DataType:
    """The Arrow type of a feature's column in a data file, as LeRobot's reader (``datasets``) casts it."""
    if feature["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    base = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "int32": pa.int32(),
            "bool": pa.bool_(), "string": pa.string()}[feature["dtype"]]
    shape = list(feature["shape"])
    if shape == [1]:
        return base
    if len(shape) == 1:
        return pa.list_(base, shape[0])
    if len(shape) == 2:
        return pa.list_(pa.list_(base, shape[1]), shape[0])
    raise ValueError(f"feature shape {shape}: only 1-D and 2-D features are written")


def feature_stats(values: np.ndarray, axis=0, keepdims: bool = False) -> dict[str, list]:
    """LeRobot's per-feature statistics of ``values`` reduced over ``axis``: min, max, mean, std, count and
    the quantiles q01, q10, q50, q90, q99 (LeRobot estimates them from histograms; these are exact). NaN
    (padding) is left out."""
    values = np.asarray(values, dtype=np.float64)
    count = values.shape[0] if values.ndim else 1
    with warnings.catch_warnings():  # an all-NaN column (a window never filled) is a 0, not a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        out = {"min": np.nanmin(values, axis=axis, keepdims=keepdims), "max": np.nanmax(values, axis=axis, keepdims=keepdims),
               "mean": np.nanmean(values, axis=axis, keepdims=keepdims), "std": np.nanstd(values, axis=axis, keepdims=keepdims)}
        for q in QUANTILES:
            out[f"q{int(round(q * 100)):02d}"] = np.nanquantile(values, q, axis=axis, keepdims=keepdims)
    stats = {k: np.nan_to_num(v).tolist() for k, v in out.items()}
    stats["count"] = [int(count)]
    return stats


def image_stats(images: np.ndarray) -> dict[str, list]:
    """Statistics of (n, H, W, 3) uint8 pictures as LeRobot keeps them: per channel in [0, 1], shape (3, 1, 1)."""
    chw = np.moveaxis(np.asarray(images, dtype=np.float64) / 255.0, -1, 1)  # (n, 3, H, W)
    stats = feature_stats(chw, axis=(0, 2, 3), keepdims=True)
    return {k: (v if k == "count" else np.squeeze(np.asarray(v), axis=0).tolist()) for k, v in stats.items()}
