"""Domain randomisation: what changes between episodes, and by how much.

Everything is drawn at reset from the environment's own seeded generator (a stream separate from the
physics' initial-state draws, so switching randomisation on or off never changes the physics of a
seeded episode). Visual items touch only the model's visual fields; noise items touch only
observations; nothing here changes masses, sizes, friction or the dynamics.
"""

from __future__ import annotations

from dataclasses import dataclass, fields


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
