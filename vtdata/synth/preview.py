"""A contact sheet of synthetic sessions: what the camera sees, and what the glove feels, side by side.

Each row is one session (its seed), eight instants across it. Under every frame, the 20 pads in the
glove's grid: filled where the pad touches, ringed where the frame shows any pixel of it. In the glove
world most filled pads have no ring (touch the camera cannot see); in the visible world every pad is
ringed and the pixels decide touch.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vtdata.synth.glove import HOVER_PX
from vtdata.synth.session import SynthConfig, build_scene


def _pads_panel(layout, contact: np.ndarray, shown: np.ndarray, width: int) -> np.ndarray:
    rows, cols = 4, 5
    cell = max(6, min(width // cols, 14))
    panel = np.full((rows * cell + 4, width, 3), 30, np.uint8)
    left = (width - cols * cell) // 2
    for s in layout.sensors:
        r, c = s.grid
        centre = (left + c * cell + cell // 2, 2 + r * cell + cell // 2)
        radius = max(2, cell // 2 - 2)
        if contact[s.index]:
            cv2.circle(panel, centre, radius, (60, 200, 255), -1, cv2.LINE_AA)
        cv2.circle(panel, centre, radius, (255, 255, 255) if shown[s.index] else (90, 90, 90), 1, cv2.LINE_AA)
    return panel


def contact_sheet(seeds: list[int], cfg: SynthConfig, path: str | Path, task: str | None = None, frames: int = 8) -> Path:
    """Write the sheet of ``seeds`` (one row each) in ``cfg``'s world to ``path`` (PNG)."""
    rows = []
    for seed in seeds:
        _, _, renderer, timeline = build_scene(seed, task, cfg)
        tiles = []
        for t in np.linspace(0.1, cfg.seconds - 0.1, frames):
            pose = timeline.pose(float(t))
            img, _ = renderer.frame(pose)
            contact = renderer.touch(pose)[0]
            shown = renderer.pads_visible(pose)
            label = f"{int(contact.sum())} touch, {int((contact & shown).sum())} seen"
            cv2.putText(img, label, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(np.vstack([img, _pads_panel(renderer.hand.layout, contact, shown, img.shape[1])]))
        rows.append(np.hstack(tiles))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.vstack(rows))
    return path


def world_stats(seeds: list[int], cfg: SynthConfig, task: str | None = None, hz: float = 10.0) -> dict:
    """What the camera sees of the touch over sessions ``seeds``, sampled at ``hz``: pads in contact per
    frame, the share of contacts of which any pixel shows, near-contacts (a pad over the object or within
    HOVER_PX of it, not touching) per contact, the share of frames in a palm view."""
    frames = contacts = seen = near = palm = 0
    for seed in seeds:
        _, _, renderer, timeline = build_scene(seed, task, cfg)
        for t in np.arange(0.5 / hz, cfg.seconds, 1 / hz):
            pose = timeline.pose(float(t))
            contact = renderer.touch(pose)[0]
            shown = renderer.pads_visible(pose)
            frames += 1
            contacts += int(contact.sum())
            seen += int((contact & shown).sum())
            near += int(((renderer.proximity(pose) > -HOVER_PX) & ~contact).sum())
            palm += bool(getattr(pose, "palm_view", False))
    return {"world": cfg.world, "sessions": len(seeds), "frames": frames, "contacts_per_frame": contacts / max(frames, 1),
            "contacts_seen": seen / max(contacts, 1), "near_per_contact": near / max(contacts, 1),
            "palm_view": palm / max(frames, 1) if cfg.world == "glove" else None}
