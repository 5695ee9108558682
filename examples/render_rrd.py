"""What a ``vtdata view --save FILE.rrd`` recording holds, drawn from the file alone.

    python examples/render_rrd.py FILE.rrd OUT.png [--frames 4]

Reads the recording back with rerun's own reader (``rerun.chunk.RrdReader``) and draws with matplotlib a few
of its camera frames (``camera/image``: the stored JPEGs) with the hand/object mask outlined
(``camera/mask``), the tactile series (``tactile/raw/<sensor>``) with those frames' times marked, and the
pads' contact grid of each frame (``tactile/contact``). Needs ``pip install 'vtdex[viz]'``.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402


def entities(path) -> dict[str, pa.Table]:
    """One table per entity path, rows in time order (``camera_time``, nanoseconds)."""
    parts = defaultdict(list)
    for chunk in RrdReader(path).stream():
        parts[chunk.entity_path].append(pa.Table.from_batches([chunk.to_record_batch()]))
    tables = {e: pa.concat_tables(p, promote_options="default") for e, p in parts.items()}
    return {e: t.sort_by("camera_time") for e, t in tables.items() if "camera_time" in t.column_names}


def values(table: pa.Table, name: str) -> list:
    return [v[0] for v in table[name].to_pylist()]


def times(table: pa.Table) -> np.ndarray:
    return np.asarray(table["camera_time"].cast(pa.int64()).to_pylist(), np.int64)


def picture(table: pa.Table, i: int, name: str) -> np.ndarray:
    """Row ``i`` of an ``Image`` or ``SegmentationImage`` column ``name`` (its buffer and format)."""
    fmt = values(table, f"{name}:format")[i]
    return np.asarray(values(table, f"{name}:buffer")[i], np.uint8).reshape(fmt["height"], fmt["width"], -1).squeeze(-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd")
    ap.add_argument("out")
    ap.add_argument("--frames", type=int, default=4)
    args = ap.parse_args()
    got = entities(args.rrd)
    images, contact = got["/camera/image"], got.get("/tactile/contact")
    masks = {int(t): k for k, t in enumerate(times(got["/camera/mask"]))} if "/camera/mask" in got else {}
    t_img = times(images)
    t0 = t_img[0]
    picked = np.linspace(0, len(t_img) - 1, args.frames).round().astype(int)
    sensors = sorted(e for e in got if e.startswith("/tactile/raw/"))

    fig = plt.figure(figsize=(2.0 * args.frames, 5.6), dpi=80)
    grid = fig.add_gridspec(3, args.frames, height_ratios=[2.0, 1.6, 1.0], hspace=0.6)
    for col, i in enumerate(picked):
        ax = fig.add_subplot(grid[0, col])
        ax.imshow(cv2.imdecode(np.frombuffer(bytes(values(images, "EncodedImage:blob")[i]), np.uint8),
                               cv2.IMREAD_COLOR)[..., ::-1])
        if int(t_img[i]) in masks:
            ax.contour(picture(got["/camera/mask"], masks[int(t_img[i])], "SegmentationImage"), levels=[0.5, 1.5],
                       colors=["orange", "deepskyblue"], linewidths=0.8)
        ax.set_title(f"camera/image\nt = {(t_img[i] - t0) / 1e9:.2f} s", fontsize=7)
        ax.axis("off")
        if contact is not None:
            ax = fig.add_subplot(grid[2, col])
            pads = picture(contact, i, "SegmentationImage")
            ax.imshow(pads == 1, cmap="Reds", vmin=0, vmax=1.4)
            ax.set_title(f"tactile/contact ({pads.shape[0]} x {pads.shape[1]})", fontsize=7)
            ax.set_xticks(np.arange(pads.shape[1] + 1) - 0.5, minor=True)
            ax.set_yticks(np.arange(pads.shape[0] + 1) - 0.5, minor=True)
            ax.grid(which="minor", color="0.7", lw=0.5)
            ax.tick_params(which="both", length=0, labelbottom=False, labelleft=False)
    ax = fig.add_subplot(grid[1, :])
    for path in sensors:
        t = got[path]
        ax.plot((times(t) - t0) / 1e9, values(t, "Scalars:scalars"), lw=0.7)
    for i in picked:
        ax.axvline((t_img[i] - t0) / 1e9, color="k", lw=0.6, ls=":")
    n = len(got[sensors[0]]) if sensors else 0
    ax.set_title(f"tactile/raw/<sensor>: {len(sensors)} series, {n} samples each", fontsize=7)
    ax.set_xlabel("camera_time (s from the first frame)", fontsize=7)
    ax.set_ylabel("V", fontsize=7)
    ax.tick_params(labelsize=6)
    fig.savefig(args.out, bbox_inches="tight")


if __name__ == "__main__":
    main()
