"""Where model files live: our scenes in the repository's ``assets/`` and the Shadow Hand in gymnasium-robotics.

The Shadow Hand is never copied into the repository; it is read from the installed package at run time,
located with importlib (without importing gymnasium_robotics, whose import prints deprecation notices).
"""

from __future__ import annotations

import functools
import importlib.util
import os
from pathlib import Path

_ENV = "VTDEX_ASSETS"


@functools.cache
def assets_dir() -> Path:
    """The repository's ``assets/`` folder (``$VTDEX_ASSETS`` overrides it)."""
    if os.environ.get(_ENV):
        return Path(os.environ[_ENV])
    return Path(__file__).resolve().parents[2] / "assets"


def asset_path(*parts: str) -> Path:
    """A file under ``assets/``; raises a clear error when it is missing."""
    path = assets_dir().joinpath(*parts)
    if not path.exists():
        raise FileNotFoundError(f"asset {path} does not exist (set ${_ENV} to the assets folder)")
    return path


@functools.cache
def shadow_hand_dir() -> Path:
    """The Shadow Hand MJCF folder shipped inside the installed gymnasium-robotics package."""
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or spec.origin is None:
        raise ModuleNotFoundError("gymnasium-robotics is not installed; it provides the Shadow Hand model")
    path = Path(spec.origin).parent / "envs" / "assets" / "hand"
    if not (path / "robot.xml").exists():
        raise FileNotFoundError(f"no Shadow Hand model in {path}; is this gymnasium-robotics >= 1.3?")
    return path
