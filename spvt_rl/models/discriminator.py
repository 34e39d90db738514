"""Training-only networks of the cGAN: the conditional discriminator and the latent encoder.

Neither is ever verified, so they may use any op. Both share one convolutional trunk layout:
stride-2 4x4 convolutions (channels doubling from `channels`, capped) until the shorter image
side is at most 4 pixels (at least one), then a flattening to a feature vector: 8x16 -> 4x8 in
one layer, 64x64 -> 4x4 in four. Small images get few, cheap layers on purpose: on a CPU the
convolution backward passes dominate a cGAN step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn
from torch.nn.utils.parametrizations import spectral_norm

from spvt_rl.models.checkpoint import register_architecture


def _conv_trunk(
    image_shape: Sequence[int],
    channels: int,
    max_channels: int,
    wrap: Callable[[nn.Module], nn.Module],
) -> tuple[nn.Sequential, int]:
    """Conv stack for `image_shape` and the width of its flattened output."""
    width, h, w = (int(x) for x in image_shape)
    layers: list[nn.Module] = []
    nxt = channels
    while min(h, w) > 4 or not layers:
        layers += [wrap(nn.Conv2d(width, nxt, 4, stride=2, padding=1)), nn.LeakyReLU(0.2)]
        width, h, w = nxt, h // 2, w // 2
        nxt = min(width * 2, max_channels)
    layers.append(nn.Flatten())
    return nn.Sequential(*layers), width * h * w


def _identity(module: nn.Module) -> nn.Module:
    return module


class _ConditionedTrunk(nn.Module):
    """What both networks share: the image shape, the conv trunk (`self.trunk`, flattened width
    `self.trunk_width`) and the condition's constant scale (a buffer, default 1)."""

    def __init__(
        self,
        image_shape: Sequence[int],
        condition_dim: int,
        channels: int,
        max_channels: int,
        condition_scale: Sequence[float] | None,
        wrap: Callable[[nn.Module], nn.Module],
    ) -> None:
        super().__init__()
        self.image_shape = tuple(int(x) for x in image_shape)
        self.trunk, self.trunk_width = _conv_trunk(self.image_shape, channels, max_channels, wrap)
        scale = (
            torch.ones(condition_dim) if condition_scale is None else torch.tensor(condition_scale)
        )
        self.register_buffer("condition_scale", scale.float())


class ConditionalDiscriminator(_ConditionedTrunk):
    """Projection discriminator D(x, c) = w . phi(x) + <V c, phi(x)> with spectral norm on every layer.

    phi is the conv trunk followed by a spectrally normalised Linear + LeakyReLU; the condition
    (multiplied by the generator's `condition_scale`, i.e. normalised) enters through the
    projection term (Miyato & Koyama 2018), which suits continuous conditions. Returns logits [B].
    """

    def __init__(
        self,
        image_shape: Sequence[int],
        condition_dim: int,
        channels: int = 16,
        max_channels: int = 256,
        hidden: int = 256,
        condition_scale: Sequence[float] | None = None,
    ) -> None:
        super().__init__(
            image_shape, condition_dim, channels, max_channels, condition_scale, spectral_norm
        )
        width = self.trunk_width
        self.features = nn.Sequential(spectral_norm(nn.Linear(width, hidden)), nn.LeakyReLU(0.2))
        self.head = spectral_norm(nn.Linear(hidden, 1))
        self.project = spectral_norm(nn.Linear(int(condition_dim), hidden, bias=False))

    def forward(self, image: Tensor, condition: Tensor) -> Tensor:
        h = self.features(self.trunk(image))
        c = self.project(condition * self.condition_scale)
        return (self.head(h) + (h * c).sum(dim=1, keepdim=True)).squeeze(1)


class LatentEncoder(_ConditionedTrunk):
    """E(image, condition) -> z inside the latent box [-bound, bound]^latent_dim (tanh-scaled).

    Used by the cGAN's reconstruction term: `g(s, E(o, s))` must reproduce the real image o,
    which trains g so that every real image has a latent in the box that explains it
    (Assumption 1's inf over z). It also warm-starts the latent inversion.
    """

    def __init__(
        self,
        image_shape: Sequence[int],
        condition_dim: int,
        latent_dim: int,
        latent_bound: float,
        channels: int = 16,
        max_channels: int = 256,
        hidden: int = 256,
        condition_scale: Sequence[float] | None = None,
    ) -> None:
        super().__init__(
            image_shape, condition_dim, channels, max_channels, condition_scale, _identity
        )
        self.latent_bound = float(latent_bound)
        self.head = nn.Sequential(
            nn.Linear(self.trunk_width + int(condition_dim), hidden),
            nn.LeakyReLU(0.2),
            nn.Linear(hidden, int(latent_dim)),
            nn.Tanh(),
        )

    def forward(self, image: Tensor, condition: Tensor) -> Tensor:
        h = torch.cat([self.trunk(image), condition * self.condition_scale], dim=1)
        return self.head(h) * self.latent_bound


def init_orthogonal_(module: nn.Module) -> nn.Module:
    """Orthogonal weights and zero biases for every Linear/Conv layer (the paper's cGAN init).

    Spectrally normalised layers are initialised through their original weight.
    """
    for sub in module.modules():
        if isinstance(sub, nn.Linear | nn.Conv2d | nn.ConvTranspose2d):
            parametrized = getattr(sub, "parametrizations", None)
            weight = (
                parametrized.weight.original
                if parametrized is not None and "weight" in parametrized
                else sub.weight
            )
            with torch.no_grad():
                nn.init.orthogonal_(weight)
                if sub.bias is not None:
                    sub.bias.zero_()
    return module


def _register() -> None:
    register_architecture("projection_discriminator", ConditionalDiscriminator)
    register_architecture("latent_encoder", LatentEncoder)


_register()
