"""The perception-control composition that verification bounds in one pass."""

from __future__ import annotations

from torch import Tensor, nn


class PerceptionController(nn.Module):
    """controller(generator(z, condition)): a two-input module for `compute_bounds`."""

    def __init__(self, generator: nn.Module, controller: nn.Module) -> None:
        super().__init__()
        self.generator = generator
        self.controller = controller

    def forward(self, z: Tensor, condition: Tensor) -> Tensor:
        return self.controller(self.generator(z, condition))
