"""``vtpolicy``: MuJoCo Shadow Hand tasks, PPO experts, evaluation; ``vtpolicy.load(RUN)`` reads any policy;
``vtpolicy.Runtime`` deploys one on raw sensor messages."""

from __future__ import annotations

from typing import Any

__all__ = ["Runtime", "load"]


def __getattr__(name: str) -> Any:  # lazy: importing vtpolicy must not import torch
    if name == "load":
        from vtpolicy.policy import load

        return load
    if name == "Runtime":
        from vtpolicy.runtime import Runtime

        return Runtime
    raise AttributeError(f"module 'vtpolicy' has no attribute {name!r}")
