"""The glove world: drawn sessions in which the camera cannot see what the glove feels.

In the visible world (``scene.py``) every pad is drawn and a pad reads contact exactly when its disc
overlaps the object, so the pixels alone decide touch. A real tactile glove seen from an egocentric
camera is the other way round, and this world draws it so:

- **Pads on the palm side.** Most of the time the camera sees the back of the hand (``palm_view``:
  the chance per grasp that the hand is turned palm towards the camera). Seen from the back, the pads
  are hidden by their own fingers and the palm; only the thumb, turned across the palm, shows its pads
  in some grasps (``thumb_view``). Seen from the front, the curled fingers hide the palm's pads and the
  object, in front of the hand, hides the pads that press on it.
- **Hovers.** A finger over the object presses on it or hovers a few millimetres above it: the same
  pixels (the gap is along the camera's axis), a different touch. Per grasp and finger, ``hover`` is the
  chance that a finger over the object does not touch it; at least two fingers press, or nothing could
  be moved.
- **Independent fingers.** Each finger closes and opens on its own delay (up to ``finger_lag_s``)
  and to its own extent.
- **Lighting and motion blur.** The exposure follows a slow flicker (``flicker``, the relative
  amplitude) and the moving hand is smeared along its motion over the session's exposure time
  (``exposure_ms``).

The ground truth stays exact: contact is the drawn overlap of a pad with the object and its finger
pressing; the label masks are drawn unblurred, in the same occlusion order as the frame.

Why these defaults (assumptions from what an egocentric head camera and a sewn-on glove see, not
measured by us): a head camera looks down at the back of a reaching hand, so a turned hand is the
exception (one grasp in four); in multi-finger grasps two to four digits carry load while the others
rest near the surface, so hovers are about as frequent as contacts (0.45 a finger); finger closing
onsets spread over a few hundred milliseconds; indoor exposures are 4-16 ms, over which a hand moving
at up to 1 m/s travels several pixels.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from vtdata.labels import LABEL_BACKGROUND, LABEL_HAND, LABEL_OBJECT
from vtdata.layout import Layout
from vtdata.synth.motion import Timeline
from vtdata.synth.scene import _FINGERS, Pose, Renderer, Style, finger_flex

WORLDS = ("glove", "visible")
HOVER_PX = 3.0
"""A pad within this many pixels of the object (or over it) that does not touch it is a hover."""
_PHASES_PER_GRASP = 6  # Timeline: approach, close, turn or slide, open, retract, rest
_FINGER_NAMES = tuple(_FINGERS)


@dataclass(frozen=True)
class GloveWorld:
    """The glove world's knobs (``vtdata synth --palm-view ...``); the defaults are the module's."""

    palm_view: float = 0.25
    thumb_view: float = 0.5
    hover: float = 0.45
    finger_lag_s: float = 0.25
    exposure_ms: tuple[float, float] = (4.0, 16.0)
    flicker: float = 0.06

    def check(self) -> None:
        for name in ("palm_view", "thumb_view", "hover"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"glove world: {name} must be a probability in [0, 1], got {getattr(self, name)}")
        lo, hi = self.exposure_ms
        if not (0.0 <= lo <= hi <= 100.0) or not (0.0 <= self.finger_lag_s <= 2.0) or not 0.0 <= self.flicker <= 0.5:
            raise ValueError("glove world: expected 0 <= exposure_ms lo <= hi <= 100, finger_lag_s in [0, 2], "
                             "flicker in [0, 0.5]")

    def info(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


@dataclass(frozen=True)
class GlovePose(Pose):
    """A pose with what the glove world adds: the view, which fingers press, blur and exposure."""

    palm_view: bool = False
    thumb_view: bool = False
    press: np.ndarray | None = None  # (5,) bool, ``_FINGERS`` order: the finger presses where it overlaps
    palm_press: bool = True  # the palm and knuckle pads press where they overlap
    blur: np.ndarray | None = None  # (2,) px: the palm's displacement over the exposure
    gain: float = 1.0


class GloveTimeline:
    """The visible world's timeline with per-finger timing and per-grasp view and press states."""

    def __init__(self, base: Timeline, world: GloveWorld, rng: np.random.Generator, seed: int):
        self.base, self.world, self.seed = base, world, seed
        n = len(base.phases) // _PHASES_PER_GRASP + 1
        self.lag = rng.uniform(0, world.finger_lag_s, 5)
        self.extent = rng.uniform(0.8, 1.15, (n, 5))
        self.palm_view = rng.random(n) < world.palm_view
        self.thumb_view = rng.random(n) < world.thumb_view
        press = rng.random((n, 5)) >= world.hover
        for row in press:  # at least two fingers carry the object
            if row.sum() < 2:
                row[rng.choice(5, 2 - int(row.sum()), replace=False, p=(~row) / (~row).sum())] = True
        self.press = press
        self.palm_press = rng.random(n) >= world.hover
        self.exposure_s = rng.uniform(*world.exposure_ms) / 1000
        self.flicker_hz, self.flicker_phase = rng.uniform(0.2, 1.5), rng.uniform(0, 2 * np.pi)

    def grasp(self, t: float) -> int:
        i = min(int(np.searchsorted(self.base._ends, t, side="right")), len(self.base.phases) - 1)
        return i // _PHASES_PER_GRASP

    def pose(self, t: float) -> GlovePose:
        p = self.base.pose(t)
        g = self.grasp(t)
        flex = np.array([finger_flex(self.base.pose(max(t - lag, 0.0)))[i] for i, lag in enumerate(self.lag)])
        flex = np.clip(flex * self.extent[g], 0.0, 1.0)
        before = self.base.pose(max(t - self.exposure_s, 0.0))
        noise = np.random.default_rng([self.seed, int(round(t * 1e6))]).normal(0, self.world.flicker / 3)
        gain = 1 + self.world.flicker * np.sin(2 * np.pi * self.flicker_hz * t + self.flicker_phase) + noise
        return GlovePose(p.palm, p.theta, flex, p.obj, p.psi, p.bend, palm_view=bool(self.palm_view[g]),
                         thumb_view=bool(self.thumb_view[g]), press=self.press[g], palm_press=bool(self.palm_press[g]),
                         blur=p.palm - before.palm, gain=float(gain))


class GloveRenderer(Renderer):
    """Draws the glove world: hidden pads, occlusion by hand and object, blur; touch needs a press."""

    def __init__(self, style: Style, layout: Layout | None = None):
        super().__init__(style, layout)
        self._pad_finger = np.array([_FINGER_NAMES.index(s.finger) if s.segment in ("distal", "middle", "proximal")
                                     else -1 for s in self.hand.layout.sensors])

    def _pads_drawn(self, pose: GlovePose) -> np.ndarray:
        """Which pads face the camera: all in a palm view, the thumb's in some back views."""
        if pose.palm_view:
            return np.ones(len(self._pad_finger), bool)
        if pose.thumb_view:
            return self._pad_finger == _FINGER_NAMES.index("th")
        return np.zeros(len(self._pad_finger), bool)

    def _draw(self, img: np.ndarray, pose: GlovePose, skin, pad_colour, obj, marker: bool) -> None:
        """The scene in occlusion order; ``pad_colour(k)`` colours pad k. In a palm view the hand is drawn
        first (palm, its pads, fingers, their pads: each covers what came before) and the object in front
        of it; in a back view the object first and the hand over it."""
        drawn = self._pads_drawn(pose)
        centres = self.hand.pads(pose)

        def hand():
            self._draw_palm(img, pose, skin)
            for k in np.flatnonzero(drawn & (self._pad_finger < 0)):
                self._draw_pad(img, centres[k], pad_colour(k))
            self._draw_finger_lines(img, pose, skin)
            for k in np.flatnonzero(drawn & (self._pad_finger >= 0)):
                self._draw_pad(img, centres[k], pad_colour(k))

        def thing():
            self._draw_object(img, pose, obj)
            if marker:
                self._draw_marker(img, pose)

        for layer in (hand, thing) if pose.palm_view else (thing, hand):
            layer()

    def frame(self, pose: GlovePose) -> tuple[np.ndarray, np.ndarray]:
        """(BGR image, label mask); the image smeared along the hand's motion and scaled by the exposure."""
        st = self.style
        fg = np.zeros((st.height, st.width, 3), np.uint8)
        labels = np.zeros((st.height, st.width), np.uint8)
        self._draw(fg, pose, st.skin, lambda k: st.pad, st.object_color, True)
        self._draw(labels, pose, LABEL_HAND, lambda k: LABEL_HAND, LABEL_OBJECT, False)
        shaded = cv2.multiply(fg, np.repeat(st.gain, 3, axis=2), scale=1 / 255).astype(np.float32)
        alpha = (labels != LABEL_BACKGROUND).astype(np.float32)
        kernel = _blur_kernel(pose.blur)
        if kernel is not None:  # foreground colour is zero outside the hand and object: premultiplied
            shaded, alpha = cv2.filter2D(shaded, -1, kernel), cv2.filter2D(alpha, -1, kernel)
        img = st.background.astype(np.float32) * (1 - alpha[..., None]) + shaded
        return np.clip(np.round(img * pose.gain), 0, 255).astype(np.uint8), labels

    def pressing(self, pose: GlovePose) -> np.ndarray:
        """(n_sensors,) bool: the pad's finger (or, for the palm and knuckle pads, the palm) presses."""
        return np.where(self._pad_finger >= 0, pose.press[np.maximum(self._pad_finger, 0)], pose.palm_press)

    def touch(self, pose: GlovePose) -> tuple[np.ndarray, np.ndarray]:
        contact, depth = super().touch(pose)
        contact &= self.pressing(pose)
        return contact, np.where(contact, depth, 0.0)

    def pads_visible(self, pose: GlovePose) -> np.ndarray:
        """(n_sensors,) bool: some pixel of the pad's disc shows in the frame (for tests and analysis)."""
        st = self.style
        ids = np.zeros((st.height, st.width), np.uint8)  # each drawn pad in a value of its own (index + 1)
        self._draw(ids, pose, 0, lambda k: int(k) + 1, 0, False)
        return np.isin(np.arange(1, len(self._pad_finger) + 1), ids)


def _blur_kernel(shift: np.ndarray | None) -> np.ndarray | None:
    """A normalised line kernel along ``shift`` (px), or None when the smear is under a pixel."""
    if shift is None or float(np.hypot(*shift)) < 1.0:
        return None
    n = int(np.ceil(np.abs(shift).max())) * 2 + 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    cv2.line(k, (c, c), (int(round(c + shift[0])), int(round(c + shift[1]))), 1.0, 1, cv2.LINE_AA)
    return k / k.sum()
