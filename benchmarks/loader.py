"""Loader throughput, random-access latency and memory on large stores, against baselines in the same run.

1. ``Dataset.torch`` samples/s (224x224 image + tactile, 2 workers) vs the JPEG-decode floor (the
   same JPEG bytes decoded by 2 processes in a tight loop): target >= 0.85 x.
2. The same loader vs a PNG-per-frame + pickle-per-session folder reader (the prior work's layout,
   written here as the baseline, read by a torch DataLoader with 2 workers): target >= 3 x.
3. ``Dataset.image(session, i)``: median latency over random frames of a store of >= 20k frames: <= 5 ms.
4. ``--million``: iterate a store of 1M small frames; RSS (main + workers) must stay flat.

    python benchmarks/loader.py [--frames 20000] [--million]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import os
import pickle
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

import vtdata
from vtdata.images import decode_rgb
from vtdata.store.manifest import MANIFEST
from vtdata.store.record import SessionRecord
from vtdata.store.shard import Frame, npy_bytes
from vtdata.store.writer import Writer

CACHE = Path(tempfile.gettempdir()) / "vtdex-bench-loader"


def _session(sid: str, n: int, size: int) -> SessionRecord:
    return SessionRecord.written(session_id=sid, kind="glove", source_path="bench", layout="glove20", end_ns=n,
                                 duration_s=n / 30, image_height=size, image_width=size, options="{}", world=None)


def _images(size: int, count: int, seed: int = 0) -> list[np.ndarray]:
    """A few natural-ish textures (blurred noise + shapes): JPEG sizes like real frames, not flat colour."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        img = cv2.GaussianBlur(rng.integers(0, 255, (size, size, 3), dtype=np.uint8), (0, 0), 2.0)
        cv2.circle(img, tuple(int(v) for v in rng.integers(0, size, 2)), size // 5, tuple(int(v) for v in rng.integers(0, 255, 3)), -1)
        out.append(img)
    return out


def build_store(root: Path, frames: int, size: int, per_session: int = 1000, members: str = "full") -> Path:
    """A store written with vtdata.Writer (the ingest's writer): JPEG + tactile members."""
    if (root / MANIFEST).exists():
        return root
    pool = [cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes() for im in _images(size, 64)]
    rng = np.random.default_rng(1)
    with Writer(root) as w:
        for s in range(-(-frames // per_session)):
            n = min(per_session, frames - s * per_session)
            sid = hashlib.sha256(f"bench{s}".encode()).hexdigest()[:16]

            def gen(n=n):
                for i in range(n):
                    tac = (rng.random(20) > 0.8).astype(np.uint8)
                    m = {"jpg": pool[i % len(pool)], "tactile.npy": npy_bytes(tac)}
                    if members == "full":
                        m["tactile_raw.npy"] = npy_bytes(tac.astype(np.float32))
                    yield Frame({"timestamp_ns": i * 33_333_333, "tactile": tac.tolist(), "tactile_raw": tac.astype(float).tolist()}, m)

            w.add_session(_session(sid, n, size), gen())
    return root


_BLOBS: list[bytes] = []


def _hold(blobs: list[bytes]) -> int:
    """Give a pool worker its share of the JPEGs before any timing (pickling them through the pool's pipe
    would otherwise count as decode time)."""
    _BLOBS[:] = blobs
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    return len(blobs)


def _decode_simplejpeg(b: bytes) -> None:
    decode_rgb(b)  # the loader's decoder


def _decode_cv2(b: bytes) -> None:
    cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR_RGB)


def _decode_torchvision(b: bytes) -> None:
    from torchvision.io import decode_jpeg

    decode_jpeg(torch.frombuffer(bytearray(b), dtype=torch.uint8))


DECODERS = {"simplejpeg": _decode_simplejpeg, "cv2": _decode_cv2, "torchvision": _decode_torchvision}


def _decode_held(name: str) -> tuple[int, float]:
    fn = DECODERS[name]
    for b in _BLOBS[:8]:
        fn(b)  # warm
    t = time.perf_counter()
    for b in _BLOBS:
        fn(b)
    return len(_BLOBS), time.perf_counter() - t


def jpeg_floor(ds: vtdata.Dataset, n: int, workers: int = 2) -> dict[str, float]:
    """Samples/s of bare JPEG decoding (to RGB) of the store's own frames by ``workers`` processes at once,
    with each decoder at hand (simplejpeg, OpenCV, torchvision); the floor is the fastest. Each process
    times its own loop; the rate is all frames over the slowest process's time."""
    blobs = []
    for sid in ds.sessions.session_id:
        k = int(ds.sessions.loc[sid].n_frames)
        blobs += [ds.image_bytes(sid, i) for i in range(k)]
        if len(blobs) >= n:
            break
    blobs = blobs[:n]
    rates = {}
    with mp.get_context("forkserver").Pool(workers) as pool:
        pool.starmap(_hold, [(blobs[i::workers],) for i in range(workers)], chunksize=1)
        for name in DECODERS:
            done = pool.map(_decode_held, [name] * workers, chunksize=1)
            rates[name] = round(sum(c for c, _ in done) / max(t for _, t in done), 1)
    return rates


def loader_rate(ds: vtdata.Dataset, n: int, workers: int = 2, batch: int = 64) -> float:
    """Steady-state samples/s: timing starts once every worker has delivered (start-up and the first
    shard opening are not throughput)."""
    warm = 2 * workers
    loader = ds.torch("train", fields=("image", "tactile"), batch_size=batch, num_workers=workers,
                      shuffle_buffer=1000, epoch_length=n + warm * batch)
    it = iter(loader)
    for _ in range(warm):
        next(it)
    t, count = time.perf_counter(), 0
    for b in it:
        count += len(b["tactile"])
    return count / (time.perf_counter() - t)


# -- the prior work's layout: a PNG per frame and a pickle per session -----------------------------------
def build_png_folder(ds: vtdata.Dataset, root: Path, n: int, capture: tuple[int, int] = (640, 480)) -> Path:
    """Frames as PNG files at capture resolution (as the released data holds them), tactile pickled per session."""
    if (root / "done").exists():
        return root
    written = 0
    for sid in ds.sessions.session_id:
        (root / "videos" / sid).mkdir(parents=True, exist_ok=True)
        frames = ds.frames(columns=["frame_index", "tactile"], filter={"session": sid}, pandas=True)
        grids = []
        for i, tac in zip(frames.frame_index, frames.tactile):
            frame = cv2.resize(cv2.cvtColor(ds.image(sid, int(i)), cv2.COLOR_RGB2BGR), capture, interpolation=cv2.INTER_CUBIC)
            cv2.imwrite(str(root / "videos" / sid / f"{sid}_idx={i}.png"), frame)
            grids.append([float(v) for v in tac])
            written += 1
            if written >= n:
                break
        (root / "tactile").mkdir(exist_ok=True)
        with open(root / "tactile" / f"{sid}.pkl", "wb") as fh:
            pickle.dump(grids, fh)  # our own benchmark file, read back by our own baseline reader
        if written >= n:
            break
    (root / "done").write_text("")
    return root


class PngFolder(torch.utils.data.Dataset):
    """The baseline reader: list PNG files, unpickle each session's tactile, decode one PNG per item and
    bring it to the training size (224), as a loader over the released layout must."""

    def __init__(self, root: Path, size: int = 224):
        self.size = size
        self.items = []
        self.tactile = {}
        for pkl in sorted((root / "tactile").glob("*.pkl")):
            with open(pkl, "rb") as fh:
                self.tactile[pkl.stem] = pickle.load(fh)  # noqa: S301 (written by build_png_folder above)
            for i in range(len(self.tactile[pkl.stem])):
                self.items.append((root / "videos" / pkl.stem / f"{pkl.stem}_idx={i}.png", pkl.stem, i))

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, k: int):
        path, sid, i = self.items[k]
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        h, w = img.shape[:2]
        s = min(h, w)
        img = img[(h - s) // 2 : (h - s) // 2 + s, (w - s) // 2 : (w - s) // 2 + s]
        img = cv2.cvtColor(cv2.resize(img, (self.size, self.size), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
        return torch.from_numpy(img.transpose(2, 0, 1).copy()), torch.tensor(self.tactile[sid][i])


def png_rate(root: Path, workers: int = 2, batch: int = 64) -> float:
    loader = torch.utils.data.DataLoader(PngFolder(root), batch_size=batch, shuffle=True, num_workers=workers,
                                         multiprocessing_context="forkserver")
    it = iter(loader)
    next(it)
    t, count = time.perf_counter(), 0
    for img, _ in it:
        count += len(img)
    return count / (time.perf_counter() - t)


def image_latency_ms(ds: vtdata.Dataset, calls: int = 500) -> float:
    rng = np.random.default_rng(0)
    sessions = ds.sessions
    times = []
    for _ in range(calls):
        row = sessions.iloc[int(rng.integers(len(sessions)))]
        i = int(rng.integers(row.n_frames))
        t = time.perf_counter()
        ds.image(row.session_id, i)
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1000


def _rss_mb(pid: int) -> float:
    total = 0
    for p in [pid, *_children(pid)]:
        try:
            with open(f"/proc/{p}/status") as fh:
                total += next(int(ln.split()[1]) for ln in fh if ln.startswith("VmRSS"))
        except (FileNotFoundError, StopIteration):
            pass
    return total / 1024


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as fh:
            return [int(c) for c in fh.read().split()]
    except FileNotFoundError:
        return []


def million(root: Path) -> dict:
    store = build_store(root, 1_000_000, 16, per_session=10_000, members="small")
    ds = vtdata.open(store)
    loader = ds.torch("train", fields=("image", "tactile"), batch_size=256, num_workers=2, shuffle_buffer=1000)
    marks, n, t = {}, 0, time.perf_counter()
    total = len(loader)
    for k, _ in enumerate(loader):
        n += 1
        if k in (total // 10, total // 2, total - 1):
            marks[f"rss_mb_at_{round(100 * k / total)}pct"] = round(_rss_mb(os.getpid()), 1)
    marks.update(frames=len(ds), batches=n, seconds=round(time.perf_counter() - t, 1))
    return marks


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=20_000, help="frames of the 224 px store (>= 20000 for the latency target)")
    p.add_argument("--sample", type=int, default=12000, help="samples timed for throughput, per round")
    p.add_argument("--rounds", type=int, default=5, help="floor/loader rounds, alternated; the median ratio is reported")
    p.add_argument("--png-sample", type=int, default=4000, help="frames of the PNG + pickle baseline folder")
    p.add_argument("--million", action="store_true", help="also iterate a 1M-frame store and report RSS")
    p.add_argument("--million-only", action="store_true", help="only the 1M-frame memory check")
    p.add_argument("--cache", type=Path, default=CACHE)
    p.add_argument("--clean", action="store_true", help="delete the cached stores afterwards")
    args = p.parse_args(argv)
    if args.million_only:
        print(json.dumps({"million": million(args.cache / "store-1m")}))
        return 0
    store = build_store(args.cache / f"store-{args.frames}", args.frames, 224)
    ds = vtdata.open(store)
    out = {"frames": len(ds)}
    rounds = []
    for _ in range(args.rounds):  # alternated, so drift in the machine's speed hits both sides alike
        decoders = jpeg_floor(ds, args.sample)
        rate = loader_rate(ds, args.sample)
        rounds.append({"decoders_sps": decoders, "floor_sps": max(decoders.values()), "loader_sps": round(rate, 1),
                       "ratio": round(rate / max(decoders.values()), 3)})
    out["rounds"] = rounds
    mid = sorted(rounds, key=lambda r: r["ratio"])[len(rounds) // 2]
    out["jpeg_floor_sps"], out["loader_sps"], out["ratio_loader_vs_floor"] = mid["floor_sps"], mid["loader_sps"], mid["ratio"]
    png = build_png_folder(ds, args.cache / f"png640-{args.png_sample}", args.png_sample)
    out["png_pickle_sps"] = round(png_rate(png), 1)
    out["ratio_loader_vs_png"] = round(out["loader_sps"] / out["png_pickle_sps"], 2)
    out["image_median_ms"] = round(image_latency_ms(ds), 3)
    print(f"loader {out['loader_sps']} samples/s = {out['ratio_loader_vs_floor']} x JPEG floor (median of {args.rounds} rounds; "
          f"each: {[r['ratio'] for r in rounds]})  ({out['jpeg_floor_sps']}), "
          f"{out['ratio_loader_vs_png']} x PNG+pickle folder ({out['png_pickle_sps']}); "
          f".image() median {out['image_median_ms']} ms on {len(ds)} frames")
    if args.million:
        out["million"] = million(args.cache / "store-1m")
        print(f"1M frames: {out['million']}")
    print(json.dumps(out))
    if args.clean:
        shutil.rmtree(args.cache, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
