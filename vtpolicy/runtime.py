"""``vtpolicy.Runtime``: a policy fed by raw sensor messages, with the training-time preprocessing.

A robot publishes a camera frame (JPEG, PNG or raw pixels), raw tactile values and joint states; a policy
takes an observation dict. The runtime turns the first into the second with the code that made the
training data, never a copy of it:

- pictures: :class:`vtdata.images.ImageFitter` (decode, centre crop, resize to the encoder's side), then RGB
  as the store's reader gives them; ``jpeg_quality`` puts the fitted picture through the store's JPEG
  (``vtdata.images.jpeg_bytes`` / ``decode_rgb``) for a policy whose encoder saw stored frames;
- touch: the layout's :class:`vtdata.ingest.options.Binarizer` (calibration law, thresholds, a session's
  ``tactile_threshold_n``) and ingest's window-max since the previous step
  (:func:`vtdata.ingest.align.tactile_per_frame`);
- joints: reordered by name to the order the policy was trained on (``schemas/hand_joints.json``: the sim
  hand's MuJoCo names, or the Shadow Hand's published ones), positions then velocities as ``proprio``.

:meth:`Runtime.step` at a time ``now`` gives a :class:`Command`: the policy's joint targets (clipped to its
action range, optionally smoothed), or -- when the picture, the touch or the joints are missing or older
than ``tolerance_s`` -- a hold command (the last targets sent, or None before the first) with the reason.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vtdata.contract import load_json
from vtdata.tasks import task_names


def hand_joints() -> list[dict]:
    """The hand's joints in the policies' order, each ``{"sim": MuJoCo name, "shadow": published name}``."""
    return load_json("hand_joints.json")["joints"]


@dataclass
class Command:
    """What :meth:`Runtime.step` decided: ``targets`` (None: nothing to send yet), whether it ``held`` the
    last targets and ``why``, and the step's compute time (the picture's decode happens in
    :meth:`Runtime.image`, when it arrives: ``vtpolicy replay`` times both)."""

    targets: np.ndarray | None
    held: bool = False
    why: str | None = None
    latency_s: float = 0.0


class Runtime:
    """A policy (a policy directory or run, or a loaded :class:`vtpolicy.policy.Policy`) for ``task``, fed
    by :meth:`image`, :meth:`tactile` and :meth:`joints` messages stamped in ns on one clock.

    ``joint_names``: the policy's joint order (default: ``schemas/hand_joints.json``, the sim hand's); a
    joint message naming them in another order, or by the Shadow Hand's published names, is reordered,
    one lacking a name is refused. ``layout`` (default
    glove20), ``threshold`` / ``calibration`` (as ``vtdata ingest --threshold`` / ``--calibration``) and
    ``tactile_threshold_n`` binarise the raw tactile as ingest does. ``smoothing`` in [0, 1): the share of
    the previous targets kept (exponential smoothing; 0: none)."""

    def __init__(self, policy, task: str, joint_names: Sequence[str] | None = None, *, layout: str = "glove20",
                 threshold: Sequence[float] | None = None, calibration: str | None = None,
                 tactile_threshold_n: float | None = None, crop: str = "center", jpeg_quality: int | None = None,
                 tolerance_s: float = 0.2, smoothing: float = 0.0, device: str = "cpu"):
        from vtdata.images import ImageFitter
        from vtdata.ingest.options import Binarizer, IngestOptions
        from vtdata.layout import load_layout
        from vtpolicy.policy import Policy, load

        self.policy = policy if isinstance(policy, Policy) else load(Path(policy), device=device)
        if task not in task_names():
            raise ValueError(f"task {task!r}: expected one of {', '.join(task_names())}")
        if self.policy.tasks and task not in self.policy.tasks and len(self.policy.tasks) == 1:
            raise ValueError(f"{self.policy.name} is an expert of {self.policy.tasks[0]}, not of {task}")
        if not 0 <= smoothing < 1:
            raise ValueError(f"smoothing {smoothing}: expected a share in [0, 1)")
        self.task_id = task_names().index(task)
        self.joint_names = list(joint_names) if joint_names is not None else [j["sim"] for j in hand_joints()]
        aliases = {j["sim"]: j["shadow"] for j in hand_joints()}
        self._aliases = {n: aliases.get(n) for n in self.joint_names}
        self.tolerance_ns = int(tolerance_s * 1e9)
        self.smoothing, self.jpeg_quality = float(smoothing), jpeg_quality
        size = self.policy.image_size
        self.needs = {"image": size > 0, "tactile": self.policy.obs_type in ("vt", "t"), "joints": True}
        if self.policy.obs_type == "state":
            raise ValueError(f"{self.policy.name} is a state policy: it needs the simulator's privileged state, "
                             "which no robot publishes; deploy a vt, v or t policy")
        self.fitter = ImageFitter(size, crop) if size else None
        self.layout = load_layout(layout)
        opts = IngestOptions(threshold=tuple(threshold) if threshold else None, calibration=calibration)
        info = {} if tactile_threshold_n is None else {"tactile_threshold_n": float(tactile_threshold_n)}
        self.binarize = Binarizer(self.layout, opts).for_session(info)
        self._image: tuple[int, np.ndarray] | None = None
        self._tac_t: list[int] = []
        self._tac_v: list[np.ndarray] = []
        self._joints: tuple[int, np.ndarray] | None = None
        self._last_step: int | None = None
        self.last: np.ndarray | None = None

    # -- messages ------------------------------------------------------------------------------------
    def image(self, stamp_ns: int, data: bytes, fmt: str = "jpeg", height: int | None = None,
              width: int | None = None, encoding: str | None = None) -> None:
        """A camera frame: compressed (``fmt`` jpeg or png, or a CompressedImage's free-text ``format`` such
        as ``bgr8; jpeg compressed bgr8``, read as ingest reads it) or raw (``fmt`` raw with its height,
        width and ROS encoding); decoded and fitted now (one frame held: the latest)."""
        import cv2

        from vtdata.images import decode_rgb, jpeg_bytes
        from vtdata.readers.payload import image_format
        from vtdata.readers.records import Image

        if self.fitter is None:
            return
        if fmt != "raw":
            fmt = image_format(fmt, bytes(data[:8]))
        fitted = self.fitter(Image(fmt, bytes(data), height, width, encoding))  # BGR, the encoder's side
        if fitted is None:
            raise ValueError(f"camera frame at {stamp_ns}: cannot be decoded as {fmt} (or exceeds the size bounds)")
        if self.jpeg_quality:
            rgb = decode_rgb(jpeg_bytes(fitted, self.jpeg_quality), "camera frame")  # as the store holds it
        else:
            rgb = cv2.cvtColor(fitted, cv2.COLOR_BGR2RGB)
        self._image = (int(stamp_ns), rgb)

    def tactile(self, stamp_ns: int, raw: np.ndarray) -> None:
        """One raw tactile sample (one value per sensor of the layout, in its order)."""
        raw = np.asarray(raw, np.float32).reshape(-1)
        if len(raw) != len(self.layout):
            raise ValueError(f"tactile sample at {stamp_ns}: {len(raw)} values; layout {self.layout.id} has "
                             f"{len(self.layout)} sensors")
        self._tac_t.append(int(stamp_ns))
        self._tac_v.append(raw)

    def joints(self, stamp_ns: int, names: Sequence[str], position, velocity=None) -> None:
        """A joint state: positions (and velocities) by name, reordered to the policy's joint order."""
        index = {n: i for i, n in enumerate(names)}
        for n, alias in self._aliases.items():  # the Shadow Hand's published name of a sim joint
            if n not in index and alias in index:
                index[n] = index[alias]
        missing = [n for n in self.joint_names if n not in index]
        if missing:
            raise ValueError(f"joint state at {stamp_ns}: no {missing[0]!r} (and {len(missing) - 1} more) among "
                             f"{len(names)} names; the policy needs {', '.join(self.joint_names[:3])}, ...")
        order = [index[n] for n in self.joint_names]
        pos = np.asarray(position, np.float64)[order]
        vel = np.zeros_like(pos) if velocity is None or len(velocity) == 0 else np.asarray(velocity, np.float64)[order]
        self._joints = (int(stamp_ns), np.concatenate([pos, vel]).astype(np.float32))

    # -- the policy -------------------------------------------------------------------------------------
    def observation(self, now_ns: int) -> tuple[dict | None, str | None]:
        """The observation at ``now_ns`` (None and why, when an input is missing or stale)."""
        from vtdata.ingest.align import tactile_per_frame

        obs: dict = {"task_id": np.int64(self.task_id)}
        if self._joints is None or now_ns - self._joints[0] > self.tolerance_ns:
            return None, self._stale("joints", None if self._joints is None else self._joints[0], now_ns)
        obs["proprio"] = self._joints[1]
        if self.needs["image"]:
            if self._image is None or now_ns - self._image[0] > self.tolerance_ns:
                return None, self._stale("camera", None if self._image is None else self._image[0], now_ns)
            obs["image"] = self._image[1]
        if self.needs["tactile"]:
            frames = np.array([self._last_step if self._last_step is not None else -(1 << 62), now_ns], np.int64)
            t = np.asarray(self._tac_t, np.int64)
            v = np.stack(self._tac_v) if self._tac_v else np.zeros((0, len(self.layout)), np.float32)
            if len(t) > 1 and (np.diff(t) < 0).any():  # samples that came out of stamp order: the window sorts them
                order = np.argsort(t, kind="stable")
                t, v = t[order], v[order]
            raw, valid = tactile_per_frame(frames, t, v, "window-max", self.tolerance_ns)  # ingest's window
            if not valid[1]:
                return None, self._stale("tactile", int(t[-1]) if len(t) else None, now_ns)
            obs["tactile"] = self.binarize(raw[1:2])[0].astype(np.int8)
        return obs, None

    def _stale(self, what: str, stamp: int | None, now_ns: int) -> str:
        if stamp is None:
            return f"no {what} message yet"
        return f"{what} is {(now_ns - stamp) / 1e6:.0f} ms old (tolerance {self.tolerance_ns / 1e6:.0f} ms)"

    def step(self, now_ns: int) -> Command:
        """The command at ``now_ns``: the policy's targets, or a hold (the last targets) and why."""
        t0 = time.perf_counter()
        obs, why = self.observation(int(now_ns))
        if obs is None:
            return Command(self.last, held=True, why=why, latency_s=time.perf_counter() - t0)
        targets = np.asarray(self.policy.act(obs), np.float32)
        if self.smoothing and self.last is not None:
            targets = self.smoothing * self.last + (1 - self.smoothing) * targets
        low, high = self.policy.config["action"]["low"], self.policy.config["action"]["high"]
        targets = np.clip(targets, low, high).astype(np.float32)  # the actuators' range, normalised
        self.last = targets
        self._last_step = int(now_ns)
        keep = np.asarray(self._tac_t, np.int64) > now_ns - 2 * self.tolerance_ns  # older samples: no window needs them
        self._tac_t = [t for t, k in zip(self._tac_t, keep) if k]
        self._tac_v = [v for v, k in zip(self._tac_v, keep) if k]
        return Command(targets, latency_s=time.perf_counter() - t0)
