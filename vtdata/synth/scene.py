"""Drawn egocentric scenes of a hand with 20 visible pads manipulating an object (OpenCV).

The generator knows the geometry, so touch is exact: a pad reads contact precisely when its drawn
disc overlaps the drawn object. Hand and object masks come from the same drawing calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vtdata.labels import LABEL_BACKGROUND, LABEL_HAND, LABEL_OBJECT
from vtdata.layout import Layout, load_layout

SHIFT = 4  # fixed-point bits for sub-pixel drawing
ONE = 1 << SHIFT

# finger geometry in palm units (x right, y down; palm centre at the origin; thumb on the left)
_FINGERS = {  # base (x, y), base angle (deg, 0 = up, + = clockwise), segment lengths (proximal, middle, distal)
    "lf": ((46, -44), 14, (34, 22, 20)),
    "rf": ((17, -52), 5, (40, 27, 23)),
    "mf": ((-10, -54), -2, (43, 29, 24)),
    "ff": ((-37, -50), -10, (40, 27, 23)),
    "th": ((-55, 8), -52, (34, 27, 25)),
}
_PAD_AT = {"proximal": (0, 0.5), "middle": (1, 0.5), "distal": (2, 0.62)}
_QMAX = np.deg2rad([48.0, 70.0, 55.0])


@dataclass(frozen=True)
class Style:
    """Per-session look: background, colours, lighting, sizes, object shape."""

    width: int
    height: int
    background: np.ndarray  # HxWx3 uint8, lighting baked in
    gain: np.ndarray  # HxWx1 uint8 lighting gain map (255 = 1.0)
    skin: tuple[int, int, int]
    pad: tuple[int, int, int]
    object_color: tuple[int, int, int]
    marker: tuple[int, int, int]
    scale: float
    object_shape: str
    object_size: float
    object_aspect: float


@dataclass(frozen=True)
class Pose:
    """Hand (palm centre, angle, flexion in [0, 1]) and object (centre, angle) in image pixels.

    ``flex`` is one number for the whole hand, or five (fingers in ``_FINGERS`` order) when the
    fingers close each on its own time (the glove world)."""

    palm: np.ndarray
    theta: float
    flex: float | np.ndarray
    obj: np.ndarray
    psi: float
    bend: np.ndarray  # per finger +1 / -1: which way it curls (towards the object)


def finger_flex(pose: Pose) -> np.ndarray:
    """The five fingers' flexion (``_FINGERS`` order), from one number or five."""
    return np.broadcast_to(np.asarray(pose.flex, float), (len(_FINGERS),))


def _rot(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


def random_style(rng: np.random.Generator, width: int, height: int) -> Style:
    """A new look: textured background, light direction and intensity, skin/pad/object colours."""
    base = rng.integers(40, 215, size=3)
    bg = np.empty((height, width, 3), np.float32)
    bg[:] = base
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    kind = rng.integers(3)
    if kind == 0:  # stripes
        period, ang = rng.uniform(18, 60), rng.uniform(0, np.pi)
        bg += (20 * np.sign(np.sin((xx * np.cos(ang) + yy * np.sin(ang)) / period * 2 * np.pi)))[..., None]
    elif kind == 1:  # checker
        cell = int(rng.integers(20, 60))
        bg += (18 * (((xx // cell) + (yy // cell)) % 2 * 2 - 1))[..., None]
    else:  # blobs
        noise = rng.normal(0, 1, (height // 16 + 1, width // 16 + 1)).astype(np.float32)
        bg += 30 * cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)[..., None]
    light_dir = rng.uniform(0, 2 * np.pi)
    intensity = rng.uniform(0.65, 1.15)
    ramp = (xx - width / 2) * np.cos(light_dir) + (yy - height / 2) * np.sin(light_dir)
    gain = np.clip(intensity * (1 + 0.35 * ramp / max(width, height)), 0.3, 1.0)
    bg = np.clip(bg * gain[..., None], 0, 255).astype(np.uint8)
    skin = tuple(int(v) for v in rng.integers([150, 110, 90], [235, 190, 170]))[::-1]  # BGR
    pad = tuple(int(v) for v in rng.integers(0, 256, 3))
    obj = tuple(int(v) for v in rng.integers(0, 256, 3))
    marker = tuple(int(255 - v) for v in obj)
    return Style(
        width=width, height=height, background=bg, gain=(gain[..., None] * 255).astype(np.uint8),
        skin=skin, pad=pad, object_color=obj, marker=marker,
        scale=float(rng.uniform(0.85, 1.15) * min(width, height) / 300),
        object_shape=str(rng.choice(["circle", "ellipse", "square", "hexagon", "triangle", "capsule"])),
        object_size=float(rng.uniform(38, 66)), object_aspect=float(rng.uniform(0.6, 1.0)),
    )


def object_outline(style: Style) -> np.ndarray:
    """Object polygon in object coordinates (pixels, centred), shape and size from the style."""
    r = style.object_size * style.scale
    t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    shape = style.object_shape
    if shape in ("circle", "ellipse"):
        ay = 1.0 if shape == "circle" else style.object_aspect
        pts = np.stack([r * np.cos(t), ay * r * np.sin(t)], 1)
    elif shape in ("square", "hexagon", "triangle"):
        n = {"square": 4, "hexagon": 6, "triangle": 3}[shape]
        a = np.linspace(0, 2 * np.pi, n, endpoint=False) + np.pi / n
        pts = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    else:  # capsule: a rounded bar, like a lever handle
        half = np.where(np.cos(t) >= 0, 1.0, -1.0) * r * 0.6
        pts = np.stack([half + 0.45 * r * np.cos(t), 0.45 * r * np.sin(t)], 1)
    return pts


class HandModel:
    """Forward kinematics of the drawn hand: finger chains and the 20 pad discs of a layout."""

    def __init__(self, style: Style, layout: Layout | None = None):
        self.layout = layout or load_layout()
        self.s = style.scale
        self.pad_radius = 7.5 * self.s
        self.finger_width = 15 * self.s

    def chains(self, pose: Pose) -> dict[str, np.ndarray]:
        """Joint points (4 x 2: base, after proximal, after middle, tip) per finger in image pixels."""
        rot = _rot(pose.theta)
        out = {}
        flex = finger_flex(pose)
        for i, (name, (base, ang0, lengths)) in enumerate(_FINGERS.items()):
            a = np.deg2rad(ang0)
            p = np.array(base, float) * self.s
            pts = [p]
            for j, length in enumerate(lengths):
                a = a + pose.bend[i] * flex[i] * _QMAX[j]
                p = p + length * self.s * np.array([np.sin(a), -np.cos(a)])
                pts.append(p)
            out[name] = np.asarray(pts) @ rot.T + pose.palm
        return out

    def pads(self, pose: Pose) -> np.ndarray:
        """Pad centres (n_sensors x 2) in layout order."""
        chains = self.chains(pose)
        rot = _rot(pose.theta)
        centres = np.zeros((len(self.layout), 2))
        for sensor in self.layout.sensors:
            if sensor.segment in _PAD_AT:
                seg, frac = _PAD_AT[sensor.segment]
                pts = chains[sensor.finger]
                centres[sensor.index] = pts[seg] + frac * (pts[seg + 1] - pts[seg])
            elif sensor.segment == "knuckle":
                base = np.array(_FINGERS[sensor.finger][0], float) * self.s + np.array([0, 10 * self.s])
                centres[sensor.index] = base @ rot.T + pose.palm
            else:  # palm
                centres[sensor.index] = np.array([0, -8 * self.s]) @ rot.T + pose.palm
        return centres

    def palm_outline(self, pose: Pose) -> np.ndarray:
        t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
        local = np.stack([62 * np.cos(t), 56 * np.sin(t) * np.where(np.sin(t) > 0, 1.15, 1.0)], 1) * self.s
        return local @ _rot(pose.theta).T + pose.palm


def _fixed(pts: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(pts) * ONE).astype(np.int32)


def object_polygon(style: Style, pose: Pose) -> np.ndarray:
    return object_outline(style) @ _rot(pose.psi).T + pose.obj


class Renderer:
    """Draws frames and masks; decides touch with the very same rasterisation."""

    def __init__(self, style: Style, layout: Layout | None = None):
        self.style = style
        self.hand = HandModel(style, layout)
        self._outline = object_outline(style)

    # -- drawing primitives shared by the frame, the masks and the touch test --------------------
    def _draw_object(self, img: np.ndarray, pose: Pose, color, offset=(0, 0)) -> None:
        poly = _fixed(object_polygon(self.style, pose) - np.asarray(offset))
        cv2.fillPoly(img, [poly], color, cv2.LINE_8, SHIFT)

    def _draw_pad(self, img: np.ndarray, centre: np.ndarray, color, offset=(0, 0)) -> None:
        c = _fixed(np.asarray(centre) - np.asarray(offset))
        cv2.circle(img, (int(c[0]), int(c[1])), int(round(self.hand.pad_radius * ONE)), color, -1, cv2.LINE_8, SHIFT)

    def _draw_palm(self, img: np.ndarray, pose: Pose, skin) -> None:
        cv2.fillPoly(img, [_fixed(self.hand.palm_outline(pose))], skin, cv2.LINE_8, SHIFT)

    def _draw_finger_lines(self, img: np.ndarray, pose: Pose, skin) -> None:
        width = max(1, int(round(self.hand.finger_width)))
        for pts in self.hand.chains(pose).values():
            fx = _fixed(pts)
            for a, b in zip(fx[:-1], fx[1:]):
                cv2.line(img, tuple(map(int, a)), tuple(map(int, b)), skin, width, cv2.LINE_8, SHIFT)

    def _draw_fingers(self, img: np.ndarray, pose: Pose, skin, pad) -> None:
        """Fingers, then all 20 pads on top (pads are never hidden, as on a glove seen from above)."""
        self._draw_finger_lines(img, pose, skin)
        for c in self.hand.pads(pose):
            self._draw_pad(img, c, pad)

    def _draw_marker(self, img: np.ndarray, pose: Pose) -> None:
        """The object's orientation mark: a line from its centre and a dot (a handle's pointer)."""
        st = self.style
        centre = pose.obj.astype(int)
        tip = pose.obj + 0.8 * st.object_size * st.scale * np.array([np.cos(pose.psi), np.sin(pose.psi)])
        cv2.line(img, tuple(centre), tuple(tip.astype(int)), st.marker, max(2, int(4 * st.scale)), cv2.LINE_8)
        cv2.circle(img, tuple(centre), max(2, int(5 * st.scale)), st.marker, -1, cv2.LINE_8)

    # -- outputs ------------------------------------------------------------------------------------
    def frame(self, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """(BGR image, label mask 0 background / 1 hand / 2 object).

        Drawing order: palm, object, fingers and pads; the object stays visible in the hand, and
        every pad is visible where it touches it.
        """
        st = self.style
        hand = np.zeros((st.height, st.width, 3), np.uint8)
        labels = np.zeros((st.height, st.width), np.uint8)
        self._draw_palm(hand, pose, st.skin)
        self._draw_palm(labels, pose, LABEL_HAND)
        self._draw_object(hand, pose, st.object_color)
        self._draw_object(labels, pose, LABEL_OBJECT)
        self._draw_marker(hand, pose)
        self._draw_fingers(hand, pose, st.skin, st.pad)
        self._draw_fingers(labels, pose, LABEL_HAND, LABEL_HAND)
        shaded = cv2.multiply(hand, np.repeat(st.gain, 3, axis=2), scale=1 / 255)
        img = st.background.copy()
        np.copyto(img, shaded, where=(labels != LABEL_BACKGROUND)[..., None])
        return img, labels

    def pad_masks(self, pose: Pose) -> np.ndarray:
        """(n_sensors, H, W) bool: each pad's drawn disc (for tests and analysis)."""
        st = self.style
        out = np.zeros((len(self.hand.layout), st.height, st.width), np.uint8)
        for k, c in enumerate(self.hand.pads(pose)):
            self._draw_pad(out[k], c, 1)
        return out.astype(bool)

    def object_mask(self, pose: Pose) -> np.ndarray:
        st = self.style
        out = np.zeros((st.height, st.width), np.uint8)
        self._draw_object(out, pose, 1)
        return out.astype(bool)

    def pads_visible(self, pose: Pose) -> np.ndarray:
        """(n_sensors,) bool: which pads the frame draws (here every one, on top of everything)."""
        return np.ones(len(self.hand.layout), bool)

    def proximity(self, pose: Pose) -> np.ndarray:
        """(n_sensors,) px: how far each pad's disc reaches into the object (negative: its gap to it)."""
        poly = object_polygon(self.style, pose).astype(np.float32)
        centres = self.hand.pads(pose)
        return np.array([cv2.pointPolygonTest(poly, (float(x), float(y)), True) for x, y in centres]) + self.hand.pad_radius

    def touch(self, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """(contact bool[n], depth px[n]): a pad touches when its disc overlaps the object's pixels.

        Clear cases are decided from the signed distance; near the rim both shapes are rasterised in
        a small window at an integer offset, which gives the same pixels as the full frame.
        """
        r = self.hand.pad_radius
        centres = self.hand.pads(pose)
        depth = self.proximity(pose)
        x, y = centres[:, 0], centres[:, 1]
        margin = r + 3
        near_border = (x < margin) | (y < margin) | (x > self.style.width - margin) | (y > self.style.height - margin)
        unsure = (np.abs(depth) <= 2.0) | near_border
        contact = (depth > 2.0) & ~unsure
        if unsure.any():
            contact[unsure] = self._overlap_full_canvas(pose, centres[unsure], r)
        return contact, np.where(contact, np.maximum(depth, 0.0), 0.0)

    def _overlap_full_canvas(self, pose: Pose, centres: np.ndarray, r: float) -> np.ndarray:
        """Rasterise on a canvas of the frame's size (OpenCV clips differently in a sub-window)."""
        st = self.style
        obj = np.zeros((st.height, st.width), np.uint8)
        self._draw_object(obj, pose, 1)
        pad = np.zeros_like(obj)
        out = np.zeros(len(centres), bool)
        half = int(np.ceil(r)) + 2
        for k, c in enumerate(centres):
            x0, y0 = max(int(c[0]) - half, 0), max(int(c[1]) - half, 0)
            x1, y1 = min(int(c[0]) + half + 1, st.width), min(int(c[1]) + half + 1, st.height)
            if x1 <= x0 or y1 <= y0:
                continue
            self._draw_pad(pad, c, 1)
            out[k] = bool(np.any(pad[y0:y1, x0:x1] & obj[y0:y1, x0:x1]))
            pad[y0:y1, x0:x1] = 0
        return out
