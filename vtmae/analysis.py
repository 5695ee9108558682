"""Where the IPL token looks, in numbers: attention lift over the hand and object masks.

The synthetic generator (and the simulated demos) store a label mask per frame: ``{key}.mask.png`` in
the WebDataset shard next to ``{key}.jpg`` (uint8: 0 background, 1 hand, 2 object, at store
resolution; the frames table's ``has_mask`` says which frames have one). :class:`MaskReader` reads
them by (session, frame position) without scanning the shards more than once.

**Attention lift** of one frame: the IPL token's attention mass inside hand ∪ object divided by the
area fraction of hand ∪ object::

    f    = mask downsampled to the patch grid as the inside-area fraction of each patch
    lift = sum(attn * f) / mean(f)            (attn sums to 1 over the image patches)

1.0 is what uniform attention gives (or any map with as much mass inside as the region's area);
``1 / mean(f)`` is the most a map concentrated inside the region can reach.
"""

from __future__ import annotations

import cv2
import numpy as np

from vtdata.labels import LABEL_BACKGROUND, LABEL_HAND, LABEL_OBJECT  # noqa: F401 (all three re-exported)

HAND_OBJECT = (LABEL_HAND, LABEL_OBJECT)


# ---- masks from the store -------------------------------------------------------------------------------
class MaskReader:
    """``reader(session, index)``: the label mask (H, W) uint8 of frame ``index`` (its position in the
    session, like ``Dataset.image``), or ``None`` where the frame has no mask.

    Masks are shard members read through :meth:`vtdata.Dataset.member_bytes` (each shard's tar headers
    are indexed once); ``has_mask`` comes from the same session row group (``Dataset.session_frames``).
    """

    def __init__(self, ds):
        self.ds = ds
        self._has: dict[str, np.ndarray] = {}

    def has_mask(self, session: str) -> np.ndarray:
        if session not in self._has:
            if session not in self.ds.sessions.index:
                raise KeyError(f"unknown session {session!r}")
            flags = self.ds.session_frames(session).table["has_mask"].to_pylist()  # the row group the reads use
            self._has[session] = np.array([bool(h) for h in flags], bool)
        return self._has[session]

    def mask_bytes(self, session: str, index: int) -> bytes | None:
        has = self.has_mask(session)
        if not 0 <= index < len(has):
            raise IndexError(f"session {session} has {len(has)} frames; index {index} is out of range")
        return self.ds.member_bytes(session, index, "mask.png") if has[index] else None

    def __call__(self, session: str, index: int) -> np.ndarray | None:
        data = self.mask_bytes(session, index)
        if data is None:
            return None
        m = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        return m if m.ndim == 2 else m[..., 0]

    def close(self) -> None:
        """Nothing of its own to close: the shard files belong to the dataset (``ds.close()``)."""


def read_masks(ds, sessions, positions) -> tuple[np.ndarray | None, np.ndarray]:
    """Masks of many frames: ((N, H, W) uint8 with 255 where a frame has none, or None if none has one;
    (N,) bool has_mask)."""
    reader = MaskReader(ds)
    try:
        masks = [reader(s, int(p)) for s, p in zip(sessions, positions)]
    finally:
        reader.close()
    has = np.array([m is not None for m in masks], bool)
    if not has.any():
        return None, has
    shape = next(m.shape for m in masks if m is not None)
    out = np.full((len(masks), *shape), 255, np.uint8)
    for i, m in enumerate(masks):
        if m is not None:
            out[i] = m if m.shape == shape else cv2.resize(m, shape[::-1], interpolation=cv2.INTER_NEAREST)
    return out, has


# ---- the metric -----------------------------------------------------------------------------------------
def patch_fractions(mask: np.ndarray, grid: tuple[int, int], labels=HAND_OBJECT) -> np.ndarray:
    """Share of each patch's area inside ``labels`` (mask (H, W) or (N, H, W)) -> (grid) or (N, grid).

    The model sees the whole frame resized to its input size, so patch (i, j) covers the same share of
    the frame at any resolution; ``cv2.INTER_AREA`` gives the area average (exact for integer ratios).
    """
    mask = np.asarray(mask)
    if mask.ndim == 3:
        return np.stack([patch_fractions(m, grid, labels) for m in mask])
    inside = np.isin(mask, np.asarray(labels)).astype(np.float32)
    gh, gw = grid
    if inside.shape == (gh, gw):
        return inside
    return cv2.resize(inside, (gw, gh), interpolation=cv2.INTER_AREA).clip(0.0, 1.0)


def attention_lift(attn: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """``sum(attn * f) / mean(f)`` over the last two (grid) axes; NaN where the region is empty.

    ``attn`` (..., gh, gw) sums to 1 over the grid; ``fractions`` broadcasts against it (a frame's
    fractions against that frame's maps of every head or layer: give it shape (N, 1, gh, gw) then).
    """
    attn = np.asarray(attn, np.float64)
    f = np.asarray(fractions, np.float64)
    inside = (attn * f).sum(axis=(-2, -1))
    area = np.broadcast_to(f, np.broadcast_shapes(attn.shape, f.shape)).mean(axis=(-2, -1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(area > 0, inside / np.where(area > 0, area, 1.0), np.nan)


def frame_lifts(maps, masks: np.ndarray, has_mask: np.ndarray | None = None, labels=HAND_OBJECT) -> np.ndarray:
    """Per-frame lift of an :class:`~vtmae.attention_maps.AttentionMaps` (or an (N, ..., gh, gw) array) against
    label masks (N, H, W); NaN for frames without a mask. Shape: the maps' without the grid axes."""
    image = getattr(maps, "image", maps)
    grid = image.shape[-2:]
    f = patch_fractions(masks, grid, labels)
    if has_mask is not None:
        f = np.where(np.asarray(has_mask, bool)[:, None, None], f, 0.0)
    f = f.reshape(f.shape[0], *([1] * (image.ndim - 3)), *grid)
    return attention_lift(image, f)


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if not len(x):
        return {"n": 0, "mean": None, "median": None, "std": None}
    return {"n": int(len(x)), "mean": float(x.mean()), "median": float(np.median(x)), "std": float(x.std())}


def contact_frames(tactile: np.ndarray) -> np.ndarray:
    """(N,) bool: the frame has any tactile contact."""
    return np.asarray(tactile).reshape(len(tactile), -1).astype(bool).any(axis=1)


def lift_report(lifts: np.ndarray, contact: np.ndarray, tactile_share: np.ndarray | None = None) -> dict:
    """Lift (and optionally the tactile share) over all frames and on contact vs no-contact frames.

    ``lifts`` is per frame (N,) (reduce heads/layers first); ``contact`` (N,) bool or (N, T) tactile.
    """
    lifts = np.asarray(lifts, np.float64).reshape(len(lifts))
    contact = np.asarray(contact)
    if contact.ndim > 1:
        contact = contact_frames(contact)
    contact = contact.astype(bool)
    out = {"all": _stats(lifts), "contact": _stats(lifts[contact]), "no_contact": _stats(lifts[~contact])}
    if tactile_share is not None:
        ts = np.asarray(tactile_share, np.float64).reshape(len(lifts))
        out["tactile_share"] = {"all": _stats(ts), "contact": _stats(ts[contact]), "no_contact": _stats(ts[~contact])}
    return out


def paired_interval(diffs, confidence: float = 0.95) -> dict:
    """Mean of paired differences (e.g. VT lift − V lift per held-out session and seed) with a Student-t
    interval: ``{"n", "mean", "std", "low", "high", "confidence"}`` (interval None when n < 2)."""
    from scipy import stats

    d = np.asarray(diffs, np.float64)
    d = d[np.isfinite(d)]
    n = len(d)
    out = {"n": n, "mean": float(d.mean()) if n else None, "std": float(d.std(ddof=1)) if n > 1 else None,
           "low": None, "high": None, "confidence": confidence}
    if n > 1:
        half = stats.t.ppf(0.5 + confidence / 2, n - 1) * d.std(ddof=1) / np.sqrt(n)
        out["low"], out["high"] = float(d.mean() - half), float(d.mean() + half)
    return out
