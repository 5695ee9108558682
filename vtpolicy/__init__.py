"""``vtpolicy``: MuJoCo Shadow Hand tasks, PPO experts, evaluation; ``vtpolicy.load(RUN)`` reads any policy."""

from __future__ import annotations

from typing import Any

__all__ = ["load"]


def __getattr__(name: str) -> Any:  # lazy: importing vtpolicy must not import torch
    if name == "load":
        from vtpolicy.policy import load

        return load
    raise AttributeError(f"module 'vtpolicy' has no attribute {name!r}")
