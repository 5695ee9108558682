"""The options every task environment accepts (:class:`EnvConfig`), validated once when an env is built."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from vtpolicy.envs.objects import Split
from vtpolicy.envs.randomization import RandomizationConfig, check_lighting


@dataclass
class EnvConfig:
    """Per-environment options (every task accepts the same ones)."""

    image_size: int = 128
    """Side of the square egocentric RGB image; 0 disables the camera (state/touch-only experts)."""
    render_size: int = 224
    """Side of ``render()`` / ``render_camera()`` images when the camera is not in the observation."""
    action_mode: Literal["absolute", "relative"] = "absolute"
    """``absolute``: [-1, 1] maps linearly onto each actuator's control range. ``relative``: the action
    moves the current target by up to ``relative_step`` of the range per step."""
    relative_step: float = 0.05
    max_joint_speed: float | None = None
    """Speed limit (rad/s) of every actuator's position target: each control step moves a target by at most
    this × the control period, so the hand follows a command no faster than a real one's motors
    (:data:`vtpolicy.envs.hand.SHADOW_JOINT_SPEED` is the Shadow Hand's). None: the target jumps to the
    action at once (the behaviour of every result before 2026-12-22)."""
    tactile_threshold: float | None = None
    """Binary contact = force above this (N); None takes the layout's simulation default (0.01 N). 0.0 is
    0.0 (any force at all)."""
    object: str | None = None
    """Object variant by name; None takes the first object of ``split``."""
    split: Split = "train"
    episode_steps: int | None = None
    """Episode length in control steps (None: the task's length in ``schemas/tasks.json``, 600 for every task)."""
    terminate_on_success: bool = True
    reset_noise: float = 0.02
    """Uniform noise (rad) on the initial hand joint positions."""
    control_hz: float = 60.0
    physics_timestep: float = 0.002
    """Nominal physics step; adjusted down so that an integer number of substeps makes one control step."""
    record_substeps: bool = False
    """Keep the touch forces of every physics substep (``last_substep_forces``), for 200 Hz recordings."""
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    lighting: dict | None = None
    """Deterministic lighting (for lighting sweeps in evaluation), applied after any randomisation:
    ``azimuth`` and ``elevation`` (degrees) give the direction *from which* every directional scene light
    shines (azimuth from world +x towards +y, elevation above the horizontal; a key left out keeps each
    light's nominal value), ``intensity`` multiplies the nominal diffuse colour of every scene light and
    the nominal headlight (ambient, diffuse, specular). None: nominal (or randomised) lights."""

    @classmethod
    def build(cls, config: EnvConfig | dict | None = None, **overrides: Any) -> EnvConfig:
        """A config from a config, a dict or defaults, with keyword overrides (unknown keys raise)."""
        base = dataclasses.asdict(config) if isinstance(config, cls) else dict(config or {})
        base.update(overrides)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(base) - known
        if unknown:
            raise TypeError(f"unknown environment options: {', '.join(sorted(unknown))}")
        base["randomization"] = RandomizationConfig.from_any(base.get("randomization"))
        base["lighting"] = check_lighting(base.get("lighting"))
        cfg = cls(**base)
        if cfg.action_mode not in ("absolute", "relative"):
            raise ValueError(f"action_mode must be 'absolute' or 'relative', got {cfg.action_mode!r}")
        if cfg.image_size < 0:
            raise ValueError("image_size must be >= 0")
        if cfg.max_joint_speed is not None and not cfg.max_joint_speed > 0:
            raise ValueError(f"max_joint_speed must be a positive speed in rad/s or None, got {cfg.max_joint_speed!r}")
        return cfg
