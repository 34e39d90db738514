"""The controller's complete input space as a "generator": g(z, c) = z shaped as an image.

With the latent box [-1, 1]^(C H W), bounds of controller(g(z, c)) over that box are bounds of
the controller over *every* image it could receive. VSRL (`trainer=vsrl`) verifies over this
region, since it has no model of which images a state produces.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn


class WholeInputImage(nn.Module):
    """`forward(z, condition) -> z` unflattened to [B, *image_shape] (the condition is unused;
    z must be [B, C H W], which the bound pass's input boxes are)."""

    def __init__(self, image_shape: Sequence[int]) -> None:
        super().__init__()
        self.image_shape = tuple(int(s) for s in image_shape)
        self.latent_dim = 1
        for s in self.image_shape:
            self.latent_dim *= s

        self.unflatten = nn.Unflatten(1, self.image_shape)

    def forward(self, z: Tensor, condition: Tensor) -> Tensor:  # traced by the bounds: no checks
        return self.unflatten(z)
