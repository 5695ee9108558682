"""``vtmae encode``: h_IPL for every frame of a store, to Parquet; and the one encode loop.

Frames are read by random access (``Dataset.image``) from the frames table rather than streamed from
the training loader, because the loader drops partial batches and cycles shards: here every frame must
appear exactly once (:func:`vtmae.data.frames_table`, :func:`vtmae.data.frame_images`).

:func:`encode_batch` is a batch's one forward through the encoder (``vtmae probe`` and a policy's features
use it too); :func:`encode_rows` runs it over frames-table rows (``vtmae encode``, ``vtmae probe``).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from tqdm import tqdm

from vtmae.checkpoint import load_model, resolve
from vtmae.data import META_COLUMNS, frame_images, frames_table, normalise


class LineProgress:
    """Progress for logs: a line on stderr at most every ``every_s`` seconds (none for work that ends
    sooner), instead of a bar redrawn on every update. The part of tqdm's interface the commands use."""

    def __init__(self, total: int, desc: str, unit: str = "frame", every_s: float = 10.0, file=None):
        self.total, self.desc, self.unit, self.every_s = total, desc, unit, every_s
        self.file = file
        self.n = 0
        self.t0 = self.last = time.monotonic()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self.last >= self.every_s and self.n < self.total:
            self.last = now
            rate = self.n / max(now - self.t0, 1e-9)
            left = (self.total - self.n) / rate if rate > 0 else float("nan")
            print(f"{self.desc}: {self.n}/{self.total} {self.unit}s ({100 * self.n / max(self.total, 1):.0f} %), "
                  f"{rate:.1f} {self.unit}s/s, about {left:.0f} s left", file=self.file or sys.stderr, flush=True)

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def progress_bar(total: int, desc: str, unit: str = "frame", progress: bool = True, every_s: float = 10.0):
    """A tqdm bar when ``progress`` and stderr is a terminal, else :class:`LineProgress` (logs, pipes,
    ``--no-progress``)."""
    if progress and sys.stderr.isatty():
        return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True)
    return LineProgress(total, desc, unit, every_s)


def encode_batch(model, images: np.ndarray | None, tactile: np.ndarray | None, device: str | torch.device = "cpu",
                 drop: tuple[str, ...] = ()) -> np.ndarray:
    """``h_IPL`` (N, D) float32 of one batch, in one encoder forward under ``torch.inference_mode``:
    ``images`` uint8 RGB (N, 3, S, S) (ImageNet-normalised here), ``tactile`` (N, T); None for a modality
    the model does not take or that is left out; ``drop``: see :meth:`vtmae.model.FusionMAE.encode`."""
    with torch.inference_mode():
        x = normalise(images, device) if images is not None else None
        t = torch.as_tensor(np.asarray(tactile, np.float32), device=device) if tactile is not None else None
        h = model.encode(x, t, drop) if drop else model.encode(x, t)
        return h.float().cpu().numpy()


def encode_rows(model, cfg, ds, frames, batch_size: int = 64, device: str | torch.device = "cpu",
                drop: tuple[str, ...] = (), bar=None) -> np.ndarray:
    """``h_IPL`` (N, D) of frames-table rows (:func:`vtmae.data.frames_table`) of ``ds``, ``batch_size`` at a
    time through :func:`encode_batch` (``bar``: updated by the frames of each batch)."""
    h = np.zeros((len(frames), cfg.embed_dim), np.float32)
    use_image = model.use_image and "image" not in drop
    use_tactile = model.use_tactile and "tactile" not in drop
    for start in range(0, len(frames), batch_size):
        rows = frames.iloc[start:start + batch_size]
        images = frame_images(ds, rows, cfg.image_size) if use_image else None
        tactile = np.stack(rows["tactile"].to_numpy()) if use_tactile else None
        h[start:start + len(rows)] = encode_batch(model, images, tactile, device, drop)
        if bar is not None:
            bar.update(len(rows))
    return h


def encode_store(checkpoint: str | Path, data: list[str], out: str | Path, split: str | None = None,
                 batch_size: int = 64, device: str = "cpu", progress: bool = True) -> int:
    """Write h_IPL of every frame (of ``split``) to ``out``; returns the number of frames. Progress: a bar
    on a terminal, otherwise (or with ``progress=False``) a line every ~10 s. ``out`` is written only at
    the end (through a temporary file)."""
    import vtdata

    model, cfg = load_model(checkpoint, device)
    ds = vtdata.open(data)
    df = frames_table(ds, split)
    n = len(df)
    with progress_bar(n, "encode", "frame", progress) as bar:
        embeddings = encode_rows(model, cfg, ds, df, batch_size, device, bar=bar)
    ds.close()
    table = pa.table({c: pa.array(df[c].to_numpy()) for c in META_COLUMNS})
    table = table.append_column("h_ipl", pa.FixedSizeListArray.from_arrays(pa.array(embeddings.reshape(-1)), cfg.embed_dim))
    meta = {"vtmae.checkpoint": str(resolve(checkpoint)), "vtmae.config": json.dumps(cfg.to_dict())}
    table = table.replace_schema_metadata(meta)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    pq.write_table(table, tmp)
    tmp.replace(out)
    return n
