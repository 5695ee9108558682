"""``vtmae encode``: h_IPL for every frame of a store, to Parquet.

Frames are read by random access (``Dataset.image``) from the frames table rather than streamed from
the training loader, because the loader drops partial batches and cycles shards: here every frame must
appear exactly once.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from tqdm import tqdm

from vtmae.checkpoint import load_model, resolve
from vtmae.train import IMAGENET_MEAN, IMAGENET_STD

META_COLUMNS = ["session_id", "frame_index", "timestamp_ns", "split", "task_id"]


def frame_images(ds, frames, image_size: int) -> np.ndarray:
    """RGB uint8 (N, 3, S, S) for rows of the frames table (resized like the training loader)."""
    out = np.empty((len(frames), 3, image_size, image_size), np.uint8)
    for i, (sid, pos) in enumerate(zip(frames["session_id"], frames["position"])):
        img = ds.image(sid, int(pos))
        if img.shape[0] != image_size or img.shape[1] != image_size:
            img = cv2.resize(img, (image_size, image_size), interpolation=cv2.INTER_AREA)
        out[i] = img.transpose(2, 0, 1)
    return out


def normalise(images_uint8: np.ndarray, device) -> torch.Tensor:
    x = torch.from_numpy(images_uint8).to(device).float().div_(255.0)
    mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)
    return (x - mean) / std


def frames_table(ds, split: str | None):
    """The frames (pandas) in session/frame order, with ``position``: the index ``Dataset.image`` takes."""
    df = ds.frames(columns=[*META_COLUMNS, "tactile"], filter={"split": split} if split else None, pandas=True)
    df = df.sort_values(["session_id", "frame_index"], kind="stable").reset_index(drop=True)
    # a session has one split, so filtering by split keeps whole sessions and positions stay valid
    df["position"] = df.groupby("session_id").cumcount()
    return df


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
            tactile = (torch.from_numpy(np.stack(rows["tactile"].to_numpy()).astype(np.float32)).to(device)
                       if model.use_tactile else None)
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
