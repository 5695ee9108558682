"""``vtmae encode``: h_IPL for every frame of a store, to Parquet.

Frames are read by random access (``Dataset.image``) from the frames table rather than streamed from
the training loader, because the loader drops partial batches and cycles shards: here every frame must
appear exactly once (:func:`vtmae.data.frames_table`, :func:`vtmae.data.frame_images`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from tqdm import tqdm

from vtmae.checkpoint import load_model, resolve
from vtmae.data import META_COLUMNS, frame_images, frames_table, normalise, tactile_tensor


def encode_store(checkpoint: str | Path, data: list[str], out: str | Path, split: str | None = None,
                 batch_size: int = 64, device: str = "cpu", progress: bool = True) -> int:
    import vtdata

    model, cfg = load_model(checkpoint, device)
    ds = vtdata.open(data)
    df = frames_table(ds, split)
    n = len(df)
    embeddings = np.zeros((n, cfg.embed_dim), np.float32)
    with torch.no_grad():
        for start in tqdm(range(0, n, batch_size), desc="encode", unit="batch", disable=not progress):
            rows = df.iloc[start:start + batch_size]
            images = normalise(frame_images(ds, rows, cfg.image_size), device) if model.use_image else None
            tactile = tactile_tensor(rows, device) if model.use_tactile else None
            embeddings[start:start + len(rows)] = model.encode(images, tactile).float().cpu().numpy()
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
