"""The policy network every vtpolicy policy is: an MLP from observation features to 20 joint targets.

Experts (PPO actors) and the unified student share this one module, so that the policy-run format
(``vtpolicy.policy``) stores the same keys for both and loading never needs the training library.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}

PRESETS: dict[str, tuple[int, ...]] = {
    "small": (256, 256),
    "paper": (1024, 1024, 512),
}
"""Hidden sizes by name: ``small`` is the CPU default, ``paper`` the unified policy's 1024-1024-512."""


class MLP(nn.Module):
    """``Linear -> activation`` for each hidden size, then a linear head (``net.{0,2,..}``, ``head``)."""

    def __init__(self, in_dim: int, hidden: Sequence[int], out_dim: int, activation: str = "tanh"):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation {activation!r}: expected one of {', '.join(ACTIVATIONS)}")
        layers: list[nn.Module] = []
        last = in_dim
        for h in hidden:
            layers += [nn.Linear(last, int(h)), ACTIVATIONS[activation]()]
            last = int(h)
        self.net = nn.Sequential(*layers)
        self.head = nn.Linear(last, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.net(x))


def parse_hidden(text: str | Sequence[int]) -> tuple[int, ...]:
    """``"paper"``, ``"small"`` or ``"256,256"`` -> hidden sizes."""
    if not isinstance(text, str):
        return tuple(int(h) for h in text)
    if text in PRESETS:
        return PRESETS[text]
    try:
        sizes = tuple(int(h) for h in text.split(","))
    except ValueError:
        raise ValueError(f"hidden sizes {text!r}: expected a preset ({', '.join(PRESETS)}) "
                         "or comma-separated integers") from None
    if not sizes or min(sizes) <= 0:
        raise ValueError(f"hidden sizes {text!r}: expected positive integers")
    return sizes
