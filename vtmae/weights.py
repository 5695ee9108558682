"""Safetensors files from outside (checkpoints, policies, PPO resume state), read without trusting them.

One home for the checks that every loader of weights needs: the header's names and shapes compared with
the model the accompanying JSON describes (built on the ``meta`` device, so nothing is allocated) before
any tensor is read, a damaged or foreign file (a pickle, a header length of 2^62) refused in one line,
and non-finite values refused after reading. Each loader passes its own error class, so that its command
reports the problem in its own terms.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch


def header_shapes(path: Path, error: type[Exception]) -> dict[str, tuple[int, ...]]:
    """``{name: shape}`` from the safetensors header of ``path``, nothing else read."""
    from safetensors import safe_open

    if not Path(path).is_file():
        raise error(f"{path} is missing")
    try:
        with safe_open(str(path), "pt") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}  # noqa: SIM118 (safe_open is no dict)
    except Exception as e:  # noqa: BLE001 (safetensors raises its own error types for a damaged header)
        why = (str(e).splitlines() or [type(e).__name__])[0][:160]
        raise error(f"{path}: not a readable safetensors file ({why})") from None


def check_shapes(path: Path, expected: dict[str, tuple], error: type[Exception], what: str,
                 optional: Callable[[str], bool] = lambda name: False) -> None:
    """The header of ``path`` holds exactly ``expected``'s names (those ``optional`` allows may be absent)
    with their shapes; ``what`` names the model they must fit (e.g. "the model in config.json")."""
    found = header_shapes(path, error)
    if missing := sorted(k for k in expected if k not in found and not optional(k)):
        raise error(f"{path}: {len(missing)} tensor(s) of {what} missing, e.g. {missing[0]}")
    if extra := sorted(set(found) - set(expected)):
        raise error(f"{path}: {len(extra)} tensor(s) that {what} lacks, e.g. {extra[0]}")
    for k in sorted(found):
        if found[k] != tuple(expected[k]):
            raise error(f"{path}: {k} has shape {list(found[k])}, {what} needs {list(expected[k])}")


def meta_shapes(build: Callable[[], torch.nn.Module]) -> dict[str, tuple[int, ...]]:
    """The state-dict shapes of the module ``build`` makes, built on the meta device (no memory)."""
    with torch.device("meta"):
        return {k: tuple(v.shape) for k, v in build().state_dict().items()}


def load_checked(path: Path, expected: dict[str, tuple], error: type[Exception], what: str,
                 optional: Callable[[str], bool] = lambda name: False) -> dict[str, torch.Tensor]:
    """The tensors of ``path`` once :func:`check_shapes` passed; every floating value finite."""
    from safetensors.torch import load_file

    check_shapes(path, expected, error, what, optional)
    tensors = load_file(str(path))
    for k, v in tensors.items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise error(f"{path}: {k} holds NaN or infinite values")
    return tensors
