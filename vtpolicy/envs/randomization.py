"""Domain randomisation and lighting: what changes between episodes, by how much, and the draws themselves.

Everything is drawn at reset from the environment's own seeded generator (a stream separate from the
physics' initial-state draws, so switching randomisation on or off never changes the physics of a
seeded episode). Visual items touch only the model's visual fields; noise items touch only
observations; nothing here changes masses, sizes, friction or the dynamics. The deterministic lighting
override of evaluation's sweeps (``EnvConfig.lighting``) is applied here too, after the draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import mujoco
import numpy as np

from vtpolicy.envs.scene import quat_mul


@dataclass
class RandomizationConfig:
    """Switches and ranges for domain randomisation; ``enabled`` is the master switch."""

    enabled: bool = False
    object_color: bool = True
    """Object material colour, uniform in RGB [0.1, 1]."""
    object_texture: bool = True
    """Object material texture, one of the scene's ``obj_tex*`` textures."""
    light: bool = True
    """Every scene light: direction (tilted about a random axis by up to ``light_tilt`` rad) and diffuse
    intensity (× a factor drawn per light from ``light_intensity``); the headlight (``model.vis.headlight``
    ambient, diffuse and specular) × one more factor from ``light_intensity``. A deterministic override
    for sweeps is ``EnvConfig.lighting``, applied after these draws."""
    light_tilt: float = 0.35
    light_intensity: tuple[float, float] = (0.6, 1.4)
    camera_pos_jitter: float = 0.01
    """Uniform camera position offset per axis (m)."""
    camera_rot_jitter: float = 0.03
    """Camera rotation about a random axis, up to this angle (rad)."""
    joint_pos_noise: float = 0.005
    """Gaussian noise (rad) on observed joint positions, every step."""
    joint_vel_noise: float = 0.05
    """Gaussian noise (rad/s) on observed joint velocities, every step."""
    tactile_threshold: tuple[float, float] | None = (0.005, 0.05)
    """Contact force threshold (N) drawn per episode; None keeps the configured threshold."""

    @classmethod
    def from_any(cls, value: RandomizationConfig | dict | bool | None) -> RandomizationConfig:
        """Accept a config, a dict of fields (e.g. from JSON), a bool (all defaults on/off) or None."""
        if isinstance(value, cls):
            return value
        if value is None or value is False:
            return cls()
        if value is True:
            return cls(enabled=True)
        known = {f.name for f in fields(cls)}
        unknown = set(value) - known
        if unknown:
            raise TypeError(f"unknown randomisation options: {', '.join(sorted(unknown))}")
        return cls(**value)


LIGHTING_KEYS = ("azimuth", "elevation", "intensity")
"""Keys of :attr:`~vtpolicy.envs.config.EnvConfig.lighting`."""


def check_lighting(value: dict | None) -> dict | None:
    """A validated copy of a lighting override (unknown keys and bad values raise, naming them)."""
    if value is None:
        return None
    if not isinstance(value, dict):
        raise TypeError(f"lighting must be a dict with keys {', '.join(LIGHTING_KEYS)} (or None), got {value!r}")
    unknown = set(value) - set(LIGHTING_KEYS)
    if unknown:
        raise ValueError(f"unknown lighting keys: {', '.join(sorted(map(str, unknown)))}; "
                         f"known: {', '.join(LIGHTING_KEYS)} (degrees, degrees, multiplier)")
    out = {}
    for key, v in value.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"lighting[{key!r}] must be a finite number, got {v!r}")
        out[key] = float(v)
    if not -90.0 <= out.get("elevation", 0.0) <= 90.0:
        raise ValueError(f"lighting['elevation'] must be within [-90, 90] degrees, got {out['elevation']}")
    if out.get("intensity", 1.0) < 0.0:
        raise ValueError(f"lighting['intensity'] must be >= 0, got {out['intensity']}")
    return out


NOMINAL = ("mat_rgba", "mat_texid", "light_dir", "light_pos", "light_diffuse", "cam_pos", "cam_quat")
"""The model's visual fields that randomisation and lighting change (restored at every reset)."""
HEADLIGHT = ("ambient", "diffuse", "specular")
"""The headlight's colours (``model.vis.headlight``): restored at every reset, scaled by light randomisation."""


@dataclass(frozen=True)
class EpisodeDraw:
    """What one reset drew for the observations (the visual draws are written into the model)."""

    joint_pos_noise: float = 0.0
    joint_vel_noise: float = 0.0
    tactile_threshold: float | None = None
    """None: the configured threshold."""


class SceneRandomizer:
    """One environment's randomisation and lighting: keeps the model's nominal visuals and, at every reset,
    restores them, draws the episode's randomisation into them, then applies the lighting override."""

    def __init__(self, model: mujoco.MjModel, *, object_mat: int, object_textures: np.ndarray,
                 scene_lights: np.ndarray, camera: int) -> None:
        self.model = model
        self.object_mat, self.object_textures = object_mat, object_textures
        self.scene_lights, self.camera = scene_lights, camera
        self.nominal = {k: getattr(model, k).copy() for k in NOMINAL}
        head = model.vis.headlight
        self.nominal_headlight = {k: getattr(head, k).copy() for k in HEADLIGHT}

    def reset(self, cfg: RandomizationConfig, lighting: dict | None, rng: np.random.Generator) -> EpisodeDraw:
        """Restore the nominal visuals (the model keeps values across resets), then draw this episode's
        randomisation (see RandomizationConfig), then apply the deterministic lighting override."""
        m = self.model
        for key, value in self.nominal.items():
            getattr(m, key)[:] = value
        head = m.vis.headlight
        for key, value in self.nominal_headlight.items():
            getattr(head, key)[:] = value
        draw = self._draw(cfg, rng) if cfg.enabled else EpisodeDraw()
        if lighting is not None:
            self.apply_lighting(lighting)
        return draw

    def apply_lighting(self, lighting: dict) -> None:
        """Set the scene lights' direction and every light's intensity (see ``EnvConfig.lighting``)."""
        m, head = self.model, self.model.vis.headlight
        scale = lighting.get("intensity", 1.0)
        for i in self.scene_lights:
            if m.light_type[i] == mujoco.mjtLightType.mjLIGHT_DIRECTIONAL:
                d = self.nominal["light_dir"][i]
                d = d / np.linalg.norm(d)  # pointing away from the light: its direction *from* is -d
                az = math.radians(lighting["azimuth"]) if "azimuth" in lighting else math.atan2(-d[1], -d[0])
                el = math.radians(lighting["elevation"]) if "elevation" in lighting else math.asin(-d[2])
                m.light_dir[i] = (-math.cos(el) * math.cos(az), -math.cos(el) * math.sin(az), -math.sin(el))
            m.light_diffuse[i] = self.nominal["light_diffuse"][i] * scale
        for key, value in self.nominal_headlight.items():
            getattr(head, key)[:] = value * scale

    def _draw(self, cfg: RandomizationConfig, rng: np.random.Generator) -> EpisodeDraw:
        m = self.model
        if cfg.object_color:
            m.mat_rgba[self.object_mat, :3] = rng.uniform(0.1, 1.0, 3)
        if cfg.object_texture and len(self.object_textures):
            m.mat_texid[self.object_mat, mujoco.mjtTextureRole.mjTEXROLE_RGB] = rng.choice(self.object_textures)
        if cfg.light and len(self.scene_lights):
            for i in self.scene_lights:
                axis = rng.normal(size=3)
                q = np.zeros(4)
                mujoco.mju_axisAngle2Quat(q, axis / np.linalg.norm(axis), rng.uniform(0, cfg.light_tilt))
                out = np.zeros(3)
                mujoco.mju_rotVecQuat(out, self.nominal["light_dir"][i], q)
                m.light_dir[i] = out
                m.light_diffuse[i] *= rng.uniform(*cfg.light_intensity)
        if cfg.light:  # the headlight lights the scene too (with no scene light, it is all the light there is)
            head = m.vis.headlight
            scale = rng.uniform(*cfg.light_intensity)
            for key, value in self.nominal_headlight.items():
                getattr(head, key)[:] = value * scale
        if cfg.camera_pos_jitter or cfg.camera_rot_jitter:
            c = self.camera
            m.cam_pos[c] = self.nominal["cam_pos"][c] + rng.uniform(-1, 1, 3) * cfg.camera_pos_jitter
            axis = rng.normal(size=3)
            q = np.zeros(4)
            mujoco.mju_axisAngle2Quat(q, axis / np.linalg.norm(axis), rng.uniform(0, cfg.camera_rot_jitter))
            m.cam_quat[c] = quat_mul(self.nominal["cam_quat"][c], q)
        threshold = None if cfg.tactile_threshold is None else float(rng.uniform(*cfg.tactile_threshold))
        return EpisodeDraw(cfg.joint_pos_noise, cfg.joint_vel_noise, threshold)
