"""Controllers that cannot see the generator's nuisance directions (latent-invariant first layer).

With an `AdditiveLatentGenerator`, g(z, s) = tanh(MLP(s)) + W z: the latent z (the perceptual
environment omega: light, haze, texture) moves the image only inside the column span of W. A
controller whose first linear layer W1 satisfies W1 W = 0 is then *exactly* invariant to z on
generated images, and CROWN proves it: the action bound at a point state has width zero (up to
rounding), so the certificate depends on the controller's steering and on the state box alone.

`LatentProjection` holds Q = I - W W^+ (the orthogonal projector onto the complement of span(W))
and keeps a controller's first layer in that subspace (`project_`). Training under the
constraint is projected gradient descent: project once at the start and after every optimiser
step. On true images the controller still sees everything outside span(W).

`LatentWidthPenalty` is the soft version: the exact width of the first layer's pre-activations
over the latent box (at a point state), 2 b sum_j |(W1 W)_ij|, averaged over units, as a loss
term. Its weight moves a controller between plain imitation (0) and the projection (large).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from spvt_rl.models.generator import AdditiveLatentGenerator


def first_linear(controller: nn.Module) -> nn.Linear:
    """The first `nn.Linear` of `controller` (the layer that reads the flattened image)."""
    for sub in controller.modules():
        if isinstance(sub, nn.Linear):
            return sub
    raise ValueError(f"{type(controller).__name__} has no nn.Linear layer to project")


class LatentProjection:
    """Projector onto the orthogonal complement of an additive generator's latent directions."""

    def __init__(self, generator: nn.Module) -> None:
        if not isinstance(generator, AdditiveLatentGenerator):
            raise ValueError(
                "latent projection needs an additive generator (generator=additive), got "
                f"{type(generator).__name__}: only there does z move the image along fixed "
                "directions"
            )
        w = generator.latent.weight.detach().to(torch.float64)  # [pixels, latent]
        eye = torch.eye(w.shape[0], dtype=torch.float64)
        self.directions = w
        self.projector = eye - w @ torch.linalg.pinv(w)

    def project_(self, controller: nn.Module) -> nn.Module:
        """Replace the first layer's weight W1 by W1 Q in place (W1 W becomes ~0)."""
        layer = first_linear(controller)
        if layer.in_features != self.projector.shape[0]:
            raise ValueError(
                f"controller's first layer reads {layer.in_features} inputs, the generator "
                f"draws {self.projector.shape[0]} pixels"
            )
        with torch.no_grad():
            q = self.projector.to(device=layer.weight.device)
            layer.weight.copy_((layer.weight.to(torch.float64) @ q).to(layer.weight.dtype))
        return controller

    def leakage(self, controller: nn.Module) -> float:
        """||W1 W||_F: how much of the latent still reaches the first layer (0 = invariant)."""
        w1 = first_linear(controller).weight.detach().to(torch.float64).cpu()
        return float((w1 @ self.directions).norm())


class LatentWidthPenalty:
    """weight x mean width of the first layer's pre-activations over the latent box.

    For g(z, s) = MLP(s) + W z and |z_j| <= b, unit i of the controller's first layer moves by
    exactly 2 b sum_j |(W1 W)_ij| over the box at a fixed state: the bound width that CROWN
    starts from. Differentiable in W1, so imitation can trade it against the MSE.
    """

    def __init__(self, generator: nn.Module, latent_bound: float, weight: float) -> None:
        if weight < 0:
            raise ValueError(f"latent width weight must be >= 0, got {weight}")
        self.directions = LatentProjection(generator).directions.to(torch.float32)
        self.latent_bound = float(latent_bound)
        self.weight = float(weight)

    def width(self, controller: nn.Module) -> Tensor:
        """Mean first-layer pre-activation width over the latent box (differentiable)."""
        layer = first_linear(controller)
        if layer.in_features != self.directions.shape[0]:
            raise ValueError(
                f"controller's first layer reads {layer.in_features} inputs, the generator "
                f"draws {self.directions.shape[0]} pixels"
            )
        w = self.directions.to(device=layer.weight.device, dtype=layer.weight.dtype)
        return 2.0 * self.latent_bound * (layer.weight @ w).abs().sum(dim=1).mean()

    def __call__(self, controller: nn.Module) -> Tensor:
        return self.weight * self.width(controller)
