"""One synthetic glove session: multi-rate streams with a real recorder's imperfections.

Camera frames (~30 Hz, jittered, a few dropped), tactile (200 Hz glove volts via the calibration law
plus noise) and joints (100 Hz) on the glove's own clock (a constant offset from the camera's), a few
tactile messages delivered out of order. Messages go out in arrival order, like a recorder writes them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from vtdata.layout import load_layout
from vtdata.recording import open_recording
from vtdata.synth.glove import HOVER_PX, WORLDS, GloveRenderer, GloveTimeline, GloveWorld
from vtdata.synth.motion import JOINT_NAMES, Timeline, joint_positions
from vtdata.synth.scene import Renderer, random_style
from vtdata.tasks import task_info, task_names

NS = 1_000_000_000
CAMERA, TACTILE, JOINTS = 0, 1, 2
GLOVE_STREAM = 0x610E
DAMAGES = ("truncate", "corrupt-chunk", "missing-tactile", "wrong-length", "nan")


@dataclass
class SynthConfig:
    seconds: float = 10.0
    width: int = 640
    height: int = 480
    camera_hz: float = 30.0
    tactile_hz: float = 200.0
    joints_hz: float = 100.0
    jpeg_quality: int = 90
    drop_frame_prob: float = 0.01
    reorder_prob: float = 0.005
    noise_v: float = 0.004
    segmentation: bool = True
    damage: str | None = None
    damage_fraction: float = 0.03
    world: str = "glove"  # glove (what a glove and an egocentric camera see) | visible (every pad drawn)
    glove: GloveWorld = field(default_factory=GloveWorld)


@dataclass
class SessionTruth:
    """What the generator knows and a recording does not say outright (for tests and analysis)."""

    path: str
    seed: int
    task: str
    object: str
    clock_offset_ns: int
    start_ns: int
    frames_written: int = 0
    frames_dropped: int = 0
    tactile_written: int = 0
    tactile_reordered: int = 0
    joints_written: int = 0
    contact_fraction: list[float] = field(default_factory=list)
    world: str = "glove"
    pad_contacts: int = 0  # tactile samples x pads in contact
    pad_hovers: int = 0  # ... over the object or within HOVER_PX of it, not in contact
    tactile_true_ns: np.ndarray | None = None  # true (camera-clock) time of every tactile sample
    tactile_contact: np.ndarray | None = None  # (n, 20) bool ground truth

    def summary(self) -> dict:
        d = asdict(self)
        d.pop("tactile_true_ns")
        d.pop("tactile_contact")
        return d


def _schedule(n: int, hz: float, jitter_s: float, rng: np.random.Generator) -> np.ndarray:
    t = np.arange(n) / hz + rng.normal(0, jitter_s, n)
    return np.maximum.accumulate(np.maximum(t, 0.0))


def build_scene(seed: int, task: str | None, cfg: SynthConfig) -> tuple[np.random.Generator, str, Renderer, Timeline]:
    """The session's look and motion, reproducible from the seed (tests re-render any instant)."""
    if cfg.world not in WORLDS:
        raise ValueError(f"unknown world {cfg.world!r}; expected one of {', '.join(WORLDS)}")
    rng = np.random.default_rng(seed)
    task = task or str(rng.choice(task_names()))
    info = task_info(task)
    style = random_style(rng, cfg.width, cfg.height)
    timeline = Timeline(style, "slide" if info.motion == "slide" else "turn", cfg.seconds, rng)
    if cfg.world == "visible":
        return rng, task, Renderer(style, load_layout()), timeline
    cfg.glove.check()  # the glove world draws from a stream of its own: the visible world's draws stay as they were
    glove_rng = np.random.default_rng([seed, GLOVE_STREAM])
    return rng, task, GloveRenderer(style, load_layout()), GloveTimeline(timeline, cfg.glove, glove_rng, seed)


def synth_session(path, fmt: str, seed: int, task: str | None = None, cfg: SynthConfig | None = None,
                  keep_truth: bool = True) -> SessionTruth:
    """Write one session to ``path`` (suffix added per format) and return its ground truth."""
    cfg = cfg or SynthConfig()
    if cfg.damage is not None and cfg.damage not in DAMAGES:
        raise ValueError(f"unknown damage {cfg.damage!r}; expected one of {', '.join(DAMAGES)}")
    rng, task, renderer, timeline = build_scene(seed, task, cfg)
    layout, style = renderer.hand.layout, renderer.style

    start_ns = int(1_760_000_000 * NS + rng.integers(0, 10**6) * NS)
    offset_ns = int(rng.choice([-1, 1]) * rng.uniform(20e6, 80e6))  # glove clock minus camera clock
    n_cam, n_tac, n_jnt = (int(cfg.seconds * hz) for hz in (cfg.camera_hz, cfg.tactile_hz, cfg.joints_hz))
    cam_t = _schedule(n_cam, cfg.camera_hz, 0.0015, rng)
    tac_t = _schedule(n_tac, cfg.tactile_hz, 0.0002, rng)
    jnt_t = _schedule(n_jnt, cfg.joints_hz, 0.0003, rng)
    keep = rng.random(n_cam) >= cfg.drop_frame_prob
    keep[[0, -1]] = True
    cam_t = cam_t[keep]

    def arrivals(t: np.ndarray, latency_s: float, spread_s: float) -> np.ndarray:
        return (start_ns + (t + latency_s + np.abs(rng.normal(0, spread_s, len(t)))) * NS).astype(np.int64)

    kinds = np.concatenate([np.full(len(cam_t), CAMERA), np.full(n_tac, TACTILE), np.full(n_jnt, JOINTS)])
    index = np.concatenate([np.arange(len(cam_t)), np.arange(n_tac), np.arange(n_jnt)])
    log = np.concatenate([arrivals(cam_t, 0.012, 0.002), arrivals(tac_t, 0.002, 0.0005), arrivals(jnt_t, 0.003, 0.0005)])
    swapped = np.flatnonzero(rng.random(n_tac - 1) < cfg.reorder_prob)
    swapped = swapped[np.diff(swapped, prepend=-2) > 1]  # non-overlapping pairs
    tac_log = log[len(cam_t) : len(cam_t) + n_tac]
    for i in swapped:  # message i+1 arrives (and is written) before message i
        tac_log[i], tac_log[i + 1] = tac_log[i + 1], tac_log[i] - 1
    order = np.lexsort((index, kinds, log))

    damage = cfg.damage
    bad = rng.random(n_tac) < cfg.damage_fraction
    truth = SessionTruth(str(path), seed, task, style.object_shape, offset_ns, start_ns, world=cfg.world)
    contacts = np.zeros((n_tac, len(layout)), bool) if keep_truth else None
    contact_sum = np.zeros(len(layout))
    full_scale = layout.calibration

    info = {"kind": "glove", "task": task, "subject": f"synth-{seed}", "object": style.object_shape,
            "layout": layout.id, "seed": seed, "generator": "vtdata.synth",
            "synth": {"clock_offset_ns": offset_ns, "width": cfg.width, "height": cfg.height}}
    if cfg.world != "visible":  # the visible world's session info is as it was before worlds (its bytes too)
        info["world"] = cfg.world
        info["synth"]["glove"] = cfg.glove.info()
    with open_recording(path, fmt) as rec:
        truth.path = str(rec.path)
        rec.session_info(info, stamp_ns=start_ns)
        f = 0.9 * cfg.width
        rec.camera_info(start_ns, cfg.width, cfg.height, [f, 0, cfg.width / 2, 0, f, cfg.height / 2, 0, 0, 1])
        for k in order:
            kind, i = kinds[k], index[k]
            if kind == CAMERA:
                t = cam_t[i]
                img, labels = renderer.frame(timeline.pose(t))
                ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
                stamp = start_ns + int(t * NS)
                rec.image(stamp, jpg.tobytes(), log_ns=int(log[k]))
                if cfg.segmentation:
                    rec.segmentation(stamp, labels, log_ns=int(log[k]))
                truth.frames_written += 1
            elif kind == TACTILE:
                if damage == "missing-tactile":
                    continue
                t = tac_t[i]
                pose = timeline.pose(t)
                contact, depth = renderer.touch(pose)
                truth.pad_contacts += int(contact.sum())
                truth.pad_hovers += int(((renderer.proximity(pose) > -HOVER_PX) & ~contact).sum())
                force = np.where(contact, 0.5 + 7.0 * np.clip(depth / (1.6 * renderer.hand.pad_radius), 0, 1), 0.0)
                volts = full_scale.volts(force) + rng.normal(0, cfg.noise_v, len(force))
                volts = np.maximum(volts, 0.0).astype(np.float32)
                if bad[i] and damage == "wrong-length":
                    volts = volts[:-1] if rng.random() < 0.5 else np.append(volts, np.float32(0.04))
                elif bad[i] and damage == "nan":
                    volts[rng.integers(len(volts))] = np.nan
                rec.tactile(start_ns + offset_ns + int(t * NS), volts, log_ns=int(log[k]))
                if contacts is not None:
                    contacts[i] = contact
                contact_sum += contact
                truth.tactile_written += 1
            else:
                t = jnt_t[i]
                pose = timeline.pose(t)
                rec.joints(start_ns + offset_ns + int(t * NS), JOINT_NAMES, joint_positions(pose), log_ns=int(log[k]))
                truth.joints_written += 1
    truth.frames_dropped = int((~keep).sum())
    truth.tactile_reordered = 0 if damage == "missing-tactile" else len(swapped)
    truth.contact_fraction = (contact_sum / max(truth.tactile_written, 1)).round(3).tolist()
    if keep_truth:
        truth.tactile_true_ns = start_ns + (tac_t * NS).astype(np.int64)
        truth.tactile_contact = contacts
    return truth
